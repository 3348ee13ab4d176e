"""Synthetic policy bundles built with ``onnx.helper``, for tests and benchmarks.

Why: the server must be testable (and benchmarkable) without torch and before real bundles
exist. These bundles honour exactly the graph I/O conventions of :mod:`csp_core.bundle`
(``obs.<key>``/``lang`` inputs; ``low.onnx`` -> ``coeff_low``, ``gripper``; ``high.onnx`` ->
``coeff_high``; fused ``policy.onnx`` -> ``actions``, ``coeff_low``, ``coeff_high``; dynamic
batch axis) and are written with :func:`csp_core.bundle.write_manifest`. The fused graph
contains the same de-normalization and inverse DCT as
:meth:`csp_core.runtime.BundleRuntime.decode`, so a test can check that the server's staged
path and the fused graph agree.

The network is an MLP over the concatenated low-dim observations, an optional small conv
encoder per image and the language embedding: the shape of the training configs, with
random weights. Needs the ``onnx`` package (dev/train extras), not torch. Test support: it
lives under ``tests/`` and nothing in the shipped packages imports it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.bundle import (
    LANGUAGE_DIR,
    LANGUAGE_FILE,
    TEXT_ENCODER_FILE,
    TOKENIZER_FILE,
    Manifest,
    write_manifest,
)
from csp_core.contract import ObservationField
from csp_core.spectral import dct_basis

__all__ = ["FixtureConfig", "build_bundle", "sample_inputs"]


@dataclass
class FixtureConfig:
    chunk: int = 16
    split: int = 4
    action_dim: int = 7
    state: dict[str, tuple[int, ...]] = field(
        default_factory=lambda: {"robot0_eef_pos": (3,), "robot0_eef_quat": (4,), "robot0_gripper_qpos": (2,)}
    )
    images: dict[str, tuple[int, int]] = field(default_factory=dict)  # key -> (H, W)
    instructions: tuple[str, ...] = ("press the C key", "press the G key")
    lang_dim: int = 32
    hidden: int = 64
    layers: int = 2
    control_hz: float = 20.0
    model_version: str = "fixture-1"
    seed: int = 0
    graphs: tuple[str, ...] = ("fused", "low", "high")  # which graph files to write
    free_text: bool = False  # ship a tiny sentence encoder (tests/support/text_encoders.py)
    max_tokens: int = 16


def build_bundle(out: str | Path, cfg: FixtureConfig | None = None) -> Manifest:
    """Write a complete bundle (manifest, graphs, language table) to ``out``; returns its manifest."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    cfg = cfg or FixtureConfig()
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(cfg.seed)
    k, split, a_dim = cfg.chunk, cfg.split, cfg.action_dim
    spectral = list(range(a_dim - 1))
    s_dim, g_dim = len(spectral), 1
    coeff_mean = rng.normal(0, 0.05, size=(k, s_dim)).astype(np.float32)
    coeff_std = rng.uniform(0.05, 0.3, size=(k, s_dim)).astype(np.float32)
    grip_mean = np.zeros(g_dim, np.float32)
    grip_std = np.ones(g_dim, np.float32)
    lang = rng.normal(size=(len(cfg.instructions), cfg.lang_dim)).astype(np.float32)
    np.save(root / LANGUAGE_FILE, lang, allow_pickle=False)

    def weight(
        name: str, shape: tuple[int, ...], inits: list[onnx.TensorProto], scale: float | None = None
    ) -> str:
        fan_in = int(np.prod(shape[1:])) if len(shape) == 4 else shape[0]
        w = rng.normal(0, scale if scale is not None else 1.0 / np.sqrt(fan_in), size=shape).astype(
            np.float32
        )
        inits.append(numpy_helper.from_array(w, name))
        return name

    def const(name: str, value: np.ndarray, inits: list[onnx.TensorProto]) -> str:
        inits.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    def inputs_and_features(prefix: str, nodes: list, inits: list) -> tuple[list, list[str], int]:
        """Graph inputs for observation + language, and the feature tensors they become."""
        graph_inputs, feats, width = [], [], 0
        for key, shape in cfg.state.items():
            name = f"obs.{key}"
            graph_inputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, ["B", *shape]))
            flat = f"{prefix}.flat.{key}"
            nodes.append(helper.make_node("Flatten", [name], [flat], axis=1))
            feats.append(flat)
            width += int(np.prod(shape))
        for key, (h, w) in cfg.images.items():
            name = f"obs.{key}"
            graph_inputs.append(helper.make_tensor_value_info(name, TensorProto.UINT8, ["B", h, w, 3]))
            p = f"{prefix}.img.{key}"
            nodes += [
                helper.make_node("Cast", [name], [f"{p}.f"], to=TensorProto.FLOAT),
                helper.make_node("Transpose", [f"{p}.f"], [f"{p}.t"], perm=[0, 3, 1, 2]),
                helper.make_node(
                    "Mul", [f"{p}.t", const(f"{p}.scale", np.float32(1 / 255.0), inits)], [f"{p}.n"]
                ),
                helper.make_node(
                    "Conv", [f"{p}.n", weight(f"{p}.w1", (16, 3, 8, 8), inits)], [f"{p}.c1"], strides=[4, 4]
                ),
                helper.make_node("Relu", [f"{p}.c1"], [f"{p}.r1"]),
                helper.make_node(
                    "Conv", [f"{p}.r1", weight(f"{p}.w2", (32, 16, 4, 4), inits)], [f"{p}.c2"], strides=[2, 2]
                ),
                helper.make_node("Relu", [f"{p}.c2"], [f"{p}.r2"]),
                helper.make_node("GlobalAveragePool", [f"{p}.r2"], [f"{p}.gap"]),
                helper.make_node("Flatten", [f"{p}.gap"], [f"{p}.feat"], axis=1),
            ]
            feats.append(f"{p}.feat")
            width += 32
        graph_inputs.append(helper.make_tensor_value_info("lang", TensorProto.FLOAT, ["B", cfg.lang_dim]))
        feats.append("lang")
        width += cfg.lang_dim
        return graph_inputs, feats, width

    def trunk(prefix: str, feats: list[str], width: int, nodes: list, inits: list) -> str:
        nodes.append(helper.make_node("Concat", feats, [f"{prefix}.x"], axis=1))
        x, d = f"{prefix}.x", width
        for i in range(cfg.layers):
            w = weight(f"{prefix}.w{i}", (d, cfg.hidden), inits)
            b = const(f"{prefix}.b{i}", np.zeros(cfg.hidden, np.float32), inits)
            nodes += [
                helper.make_node("MatMul", [x, w], [f"{prefix}.m{i}"]),
                helper.make_node("Add", [f"{prefix}.m{i}", b], [f"{prefix}.a{i}"]),
                helper.make_node("Relu", [f"{prefix}.a{i}"], [f"{prefix}.h{i}"]),
            ]
            x, d = f"{prefix}.h{i}", cfg.hidden
        return x

    def head(prefix: str, x: str, rows: int, cols: int, out: str, nodes: list, inits: list) -> None:
        w = weight(f"{prefix}.w", (cfg.hidden, rows * cols), inits, scale=0.5 / np.sqrt(cfg.hidden))
        shape = const(f"{prefix}.shape", np.array([-1, rows, cols], np.int64), inits)
        nodes += [
            helper.make_node("MatMul", [x, w], [f"{prefix}.m"]),
            helper.make_node("Reshape", [f"{prefix}.m", shape], [out]),
        ]

    def low_part(nodes: list, inits: list) -> list:
        graph_inputs, feats, width = inputs_and_features("low", nodes, inits)
        h = trunk("low", feats, width, nodes, inits)
        head("low.coeff", h, split, s_dim, "coeff_low", nodes, inits)
        head("low.grip", h, k, g_dim, "gripper", nodes, inits)
        return graph_inputs

    def high_part(nodes: list, inits: list, declare_inputs: bool) -> list:
        graph_inputs, feats, width = inputs_and_features("high", nodes, inits)
        if not declare_inputs:  # fused graph: inputs already declared by the low part
            graph_inputs = []
        flat_shape = const("high.cl.shape", np.array([-1, split * s_dim], np.int64), inits)
        nodes.append(helper.make_node("Reshape", ["coeff_low", flat_shape], ["high.cl.flat"]))
        h = trunk("high", [*feats, "high.cl.flat"], width + split * s_dim, nodes, inits)
        head("high.coeff", h, k - split, s_dim, "coeff_high", nodes, inits)
        return graph_inputs

    def out_info(name: str, dims: list) -> onnx.ValueInfoProto:
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, dims)

    def save(nodes: list, inits: list, inputs: list, outputs: list, name: str) -> None:
        graph = helper.make_graph(nodes, name, inputs, outputs, inits)
        model = helper.make_model(
            graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="csp-fixture"
        )
        model.ir_version = 8
        onnx.checker.check_model(model)
        onnx.save(model, str(root / f"{name}.onnx"))

    graphs: dict[str, str] = {}
    # Each graph is built from a fresh rng state so low/high/fused share identical weights.
    state0 = rng.bit_generator.state
    if "low" in cfg.graphs:
        rng.bit_generator.state = state0
        nodes, inits = [], []
        ins = low_part(nodes, inits)
        save(
            nodes,
            inits,
            ins,
            [out_info("coeff_low", ["B", split, s_dim]), out_info("gripper", ["B", k, g_dim])],
            "low",
        )
        graphs["low"] = "low.onnx"
    if "high" in cfg.graphs:
        rng.bit_generator.state = state0
        nodes, inits = [], []
        low_part([], [])  # advance the rng exactly as the low graph did
        ins = high_part(nodes, inits, declare_inputs=True)
        ins.append(out_info("coeff_low", ["B", split, s_dim]))
        save(nodes, inits, ins, [out_info("coeff_high", ["B", k - split, s_dim])], "high")
        graphs["high"] = "high.onnx"
    if "fused" in cfg.graphs:
        rng.bit_generator.state = state0
        nodes, inits = [], []
        ins = low_part(nodes, inits)
        high_part(nodes, inits, declare_inputs=False)
        idct_t = dct_basis(k, np.float32).T.copy()  # time <- frequency
        nodes += [
            helper.make_node("Concat", ["coeff_low", "coeff_high"], ["dec.c"], axis=1),
            helper.make_node("Mul", ["dec.c", const("dec.std", coeff_std, inits)], ["dec.cs"]),
            helper.make_node("Add", ["dec.cs", const("dec.mean", coeff_mean, inits)], ["dec.cm"]),
            helper.make_node("MatMul", [const("dec.idct", idct_t, inits), "dec.cm"], ["dec.t"]),
            helper.make_node("Mul", ["gripper", const("dec.gstd", grip_std, inits)], ["dec.gs"]),
            helper.make_node("Add", ["dec.gs", const("dec.gmean", grip_mean, inits)], ["dec.g"]),
            helper.make_node("Concat", ["dec.t", "dec.g"], ["actions"], axis=2),
        ]
        save(
            nodes,
            inits,
            ins,
            [
                out_info("actions", ["B", k, a_dim]),
                out_info("coeff_low", ["B", split, s_dim]),
                out_info("coeff_high", ["B", k - split, s_dim]),
            ],
            "policy",
        )
        graphs["fused"] = "policy.onnx"

    observation = [ObservationField(key, tuple(shape), "float32") for key, shape in cfg.state.items()]
    observation += [ObservationField(key, (h, w, 3), "uint8") for key, (h, w) in cfg.images.items()]
    manifest = Manifest(
        method="csp",
        chunk=k,
        split=split,
        action_dim=a_dim,
        spectral_dims=spectral,
        control_hz=cfg.control_hz,
        observation=observation,
        normalization={
            "coeff_mean": coeff_mean.tolist(),
            "coeff_std": coeff_std.tolist(),
            "gripper_mean": grip_mean.tolist(),
            "gripper_std": grip_std.tolist(),
        },
        language={
            "encoder": "table",
            "dim": cfg.lang_dim,
            "instructions": list(cfg.instructions),
            "file": LANGUAGE_FILE,
        },
        graphs=graphs,
        model_version=cfg.model_version,
        extra={"fixture": True, "action_names": [*(f"a{i}" for i in spectral), "gripper"]},
    )
    if cfg.free_text:
        from support.text_encoders import build_text_encoder

        words = [w for text in cfg.instructions for w in text.split()]
        build_text_encoder(root / LANGUAGE_DIR, cfg.lang_dim, words, seed=cfg.seed, max_tokens=cfg.max_tokens)
        manifest.language.update(
            free_text=True,
            encoder_file=f"{LANGUAGE_DIR}/{TEXT_ENCODER_FILE}",
            tokenizer_file=f"{LANGUAGE_DIR}/{TOKENIZER_FILE}",
            max_tokens=cfg.max_tokens,
        )
    write_manifest(root, manifest)
    return manifest


def sample_inputs(manifest: Manifest, seed: int = 0) -> tuple[dict[str, Any], dict[str, Any]]:
    """Random (state, images) that satisfy ``manifest``'s observation spec."""
    rng = np.random.default_rng(seed)
    state = {
        o.key: rng.normal(size=o.shape).astype(np.float32) for o in manifest.observation if not o.is_image
    }
    images = {
        o.key: rng.integers(0, 255, size=o.shape, dtype=np.uint8) for o in manifest.observation if o.is_image
    }
    return state, images
