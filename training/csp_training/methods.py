"""CSP, its baselines and the paper's counterfactuals, as one table of structural flags.

Every method shares the encoders, trunk, data and trainer; they differ only in what is
predicted (spectral coefficients or time-domain actions), how many trunks there are, and
what each trunk is conditioned on:

============== ========= ===================== ===========================
method         domain    first trunk           second trunk
============== ========= ===================== ===========================
csp            DCT       c_low  | o, l         c_high | o, l*, sg(c_low)
no_lang_coarse DCT       c_low  | o            c_high | o, l, sg(c_low)
no_coarse_fine DCT       c_low  | o, l         c_high | o
reverse_order  DCT       c_high | o, l         c_low  | o, sg(c_high)  (l with second_stage_lang)
no_hierarchy   DCT       all K coefficients | o, l (one trunk)
time_chunk     time      the K x A chunk | o, l (one trunk)
============== ========= ===================== ===========================

``l*``: language in the second trunk is a flag (config ``second_stage_lang``), default on
for csp; the other defaults follow the paper's counterfactual table. The gripper (the
non-DCT dims) stays in the time domain and is predicted by the trunk that predicts c_low.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["METHODS", "MethodSpec", "get_method"]


@dataclass(frozen=True)
class MethodSpec:
    name: str
    spectral: bool  # predicts DCT coefficients of the spectral dims
    two_stage: bool
    first_band: str  # "low" or "high": which band the first trunk predicts (two-stage only)
    lang_first: bool
    conditioned: bool  # second trunk reads sg(first trunk's prediction)
    second_lang_default: bool
    stage_graphs: bool  # exports low.onnx -> high.onnx (the bundle's stage contract)
    doc: str


METHODS: dict[str, MethodSpec] = {
    m.name: m
    for m in (
        MethodSpec("csp", True, True, "low", True, True, True, True, "causal spectral policy (ours)"),
        MethodSpec(
            "no_hierarchy", True, False, "low", True, False, False, False, "one trunk, all coefficients"
        ),
        MethodSpec(
            "time_chunk", False, False, "low", True, False, False, False, "one trunk, time-domain chunk"
        ),
        MethodSpec(
            "no_lang_coarse", True, True, "low", False, True, True, True, "no language in the coarse trunk"
        ),
        MethodSpec("no_coarse_fine", True, True, "low", True, False, False, True, "fine trunk ignores c_low"),
        MethodSpec("reverse_order", True, True, "high", True, True, False, False, "c_high first, then c_low"),
    )
}


def get_method(name: str) -> MethodSpec:
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r} (choose from {', '.join(METHODS)})") from None
