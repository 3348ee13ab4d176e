"""The local compute backend: a bundle's graphs in onnxruntime sessions of this process.

Sessions are opened through :mod:`csp_core.onnx_sessions` (one policy for thread pools);
execution providers are resolved here once, so the server's ``--providers`` and a library
user mean the same thing by ``auto``.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from csp_core.bundle import Manifest, check_graph_shapes
from csp_core.onnx_sessions import open_session
from csp_core.runtime import BackendInfo, ComputeBackend

__all__ = ["OnnxRuntimeBackend", "resolve_providers"]

log = logging.getLogger("csp_core.onnx_backend")

_PROVIDERS = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
}


def resolve_providers(spec: str, available: Sequence[str]) -> list[str]:
    """``"auto"`` -> TensorRT, CUDA, CPU in that order of what this onnxruntime build has."""
    if spec.strip().lower() == "auto":
        wanted = ["tensorrt", "cuda", "cpu"]
        return [_PROVIDERS[w] for w in wanted if _PROVIDERS[w] in available] or ["CPUExecutionProvider"]
    out = []
    for part in spec.split(","):
        p = part.strip().lower()
        if not p:
            continue
        if p not in _PROVIDERS:
            raise ValueError(f"unknown execution provider {part!r} (cpu, cuda, tensorrt or auto)")
        if _PROVIDERS[p] not in available:
            raise ValueError(
                f"execution provider {p!r} is not available in this onnxruntime build ({list(available)})"
            )
        out.append(_PROVIDERS[p])
    if "CPUExecutionProvider" not in out:
        out.append("CPUExecutionProvider")  # the fallback for ops an accelerator lacks
    return out


class OnnxRuntimeBackend(ComputeBackend):
    """One onnxruntime session per graph role; ``run`` is a direct ``session.run``.

    Always healthy, one batch at a time, no batch limit of its own (the protocol's defaults);
    its :meth:`info` names the providers each session actually loaded.
    """

    def __init__(
        self,
        root: Path,
        manifest: Manifest,
        roles: Sequence[str],
        *,
        providers: str = "cpu",
        intra_op_threads: int = 0,
        inter_op_threads: int = 1,
        shared_pool: bool = True,
    ) -> None:
        self.providers = resolve_providers(providers, ort.get_available_providers())
        if self.providers[0] != "CPUExecutionProvider" and hasattr(ort, "preload_dlls"):
            # onnxruntime-gpu[cuda,cudnn] ships the CUDA/cuDNN libraries as pip packages; this
            # makes them loadable without a CUDA base image (a no-op when the system has them).
            with contextlib.suppress(Exception):
                ort.preload_dlls()
        self._sessions: dict[str, Any] = {
            role: open_session(
                root / manifest.graphs[role],
                providers=self.providers,
                intra_op_threads=intra_op_threads,
                inter_op_threads=inter_op_threads,
                shared_pool=shared_pool,
            )
            for role in roles
        }
        self._io = {
            role: ([i.name for i in s.get_inputs()], [o.name for o in s.get_outputs()])
            for role, s in self._sessions.items()
        }
        # A manifest that claims other sizes than its graphs fix (an action_dim of 1024 for a
        # graph that returns 7) is refused here, at load, not at the first decode.
        for role, sess in self._sessions.items():
            declared = {a.name: a.shape for a in (*sess.get_inputs(), *sess.get_outputs())}
            check_graph_shapes(manifest, role, declared, where=str(root))
        self._info = BackendInfo.of_sessions({role: s.get_providers() for role, s in self._sessions.items()})

    def info(self) -> BackendInfo:
        return self._info

    def roles(self) -> Collection[str]:
        return self._sessions.keys()

    def io(self, role: str) -> tuple[list[str], list[str]]:
        return self._io[role]

    def run(self, role: str, outputs: Sequence[str], feeds: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        ins = self._io[role][0]
        return self._sessions[role].run(list(outputs), {k: feeds[k] for k in ins})

    def close(self) -> None:
        self._sessions.clear()
