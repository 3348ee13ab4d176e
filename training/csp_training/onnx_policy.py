"""Run a policy bundle with onnxruntime: numpy and onnxruntime only (no torch import).

This is the whole inference side of a bundle, small enough to copy: read the manifest and
language table with :mod:`csp_core.bundle`, open the graph sessions, turn an observation
dict + instruction into graph inputs, and return physical action chunks.

* ``graph="fused"`` runs ``policy.onnx`` (de-normalisation and inverse DCT inside);
* ``graph="stages"`` runs ``low.onnx`` then ``high.onnx`` and decodes with
  :meth:`csp_core.bundle.Manifest.decode`; :meth:`OnnxPolicy.coarse` gives the coarse chunk
  from the low stage alone (what a server can stream before the final chunk);
* ``graph="fused_int8"`` runs the dynamically quantised fused graph when exported.

All sessions of the process share one global intra-op thread pool
(:mod:`csp_core.onnx_sessions`): a process holding several bundles (or stage graphs) must
not start a pool per session and oversubscribe the cores. The pool size is fixed by the
first session opened in the process (``threads`` or ``CSP_ORT_THREADS``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from csp_core.bundle import BundleError, Manifest, load_language_table, read_manifest
from csp_core.onnx_sessions import open_session

__all__ = ["OnnxPolicy"]


class OnnxPolicy:
    """A loaded bundle. Call it with an observation dict (batched or not) and an instruction."""

    def __init__(
        self, bundle_dir: str | os.PathLike[str], graph: str = "fused", threads: int | None = None
    ) -> None:
        self.root = Path(bundle_dir)
        self.manifest: Manifest = read_manifest(self.root)
        self.language = load_language_table(self.root, self.manifest)
        self.graph = graph
        roles = ["low", "high"] if graph == "stages" else [graph]
        missing = [r for r in roles if r not in self.manifest.graphs]
        if missing:
            have = ", ".join(sorted(self.manifest.graphs))
            raise BundleError(f"{self.root}: bundle has no {'/'.join(missing)} graph (has: {have})")
        n = threads if threads is not None else int(os.environ.get("CSP_ORT_THREADS", "0"))
        self.sessions: dict[str, ort.InferenceSession] = {
            r: open_session(self.root / self.manifest.graphs[r], intra_op_threads=n) for r in roles
        }
        self._inputs = {r: [i.name for i in s.get_inputs()] for r, s in self.sessions.items()}
        self._index = {text: i for i, text in enumerate(self.manifest.instructions)}

    # -- inputs ---------------------------------------------------------------------------
    @property
    def chunk(self) -> int:
        return self.manifest.chunk

    @property
    def action_dim(self) -> int:
        return self.manifest.action_dim

    def embed(self, instruction: str | Sequence[str] | None, batch: int) -> np.ndarray:
        """``(B, D)`` language vectors; ``None`` is allowed for single-instruction bundles."""
        if instruction is None:
            if len(self.manifest.instructions) != 1:
                raise ValueError(
                    f"this bundle knows {len(self.manifest.instructions)} instructions; pass one of:"
                    f" {self.manifest.instructions}"
                )
            rows = [0] * batch
        else:
            texts = [instruction] * batch if isinstance(instruction, str) else list(instruction)
            if len(texts) != batch:
                raise ValueError(f"{len(texts)} instructions for a batch of {batch}")
            try:
                rows = [self._index[t] for t in texts]
            except KeyError as exc:
                raise ValueError(
                    f"unknown instruction {exc.args[0]!r} (bundle knows: {self.manifest.instructions})"
                ) from None
        return self.language[rows]

    def feeds(
        self, obs: Mapping[str, Any], instruction: str | Sequence[str] | None
    ) -> tuple[dict[str, np.ndarray], bool]:
        """Graph inputs from raw observations; returns ``(feeds, batched)``."""
        feeds: dict[str, np.ndarray] = {}
        batched: bool | None = None
        for spec in self.manifest.observation:
            if spec.key not in obs:
                keys = [o.key for o in self.manifest.observation]
                raise ValueError(f"observation is missing key {spec.key!r} (bundle expects: {keys})")
            x = np.asarray(obs[spec.key], dtype=np.uint8 if spec.dtype == "uint8" else np.float32)
            if batched is None:
                batched = x.ndim == len(spec.shape) + 1
            if not batched:
                x = x[None]
            if tuple(x.shape[1:]) != spec.shape:
                raise ValueError(
                    f"observation {spec.key!r} has shape {x.shape[1:]}, bundle expects {spec.shape}"
                )
            feeds[f"obs.{spec.key}"] = np.ascontiguousarray(x)
        b = next(iter(feeds.values())).shape[0]
        feeds["lang"] = np.ascontiguousarray(self.embed(instruction, b))
        return feeds, bool(batched)

    def _run(self, role: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        sess = self.sessions[role]
        outs = sess.run(None, {k: feeds[k] for k in self._inputs[role]})
        return {o.name: v for o, v in zip(sess.get_outputs(), outs, strict=True)}

    # -- inference ------------------------------------------------------------------------
    def infer(
        self, obs: Mapping[str, Any], instruction: str | Sequence[str] | None = None
    ) -> dict[str, np.ndarray]:
        """All outputs (``actions`` ``(B, K, A)`` and, for spectral bundles, coefficients)."""
        feeds, batched = self.feeds(obs, instruction)
        if self.graph == "stages":
            low = self._run("low", feeds)
            high = self._run("high", {**feeds, "coeff_low": low["coeff_low"]})
            grip = low.get("gripper", np.zeros((*low["coeff_low"].shape[:1], self.chunk, 0), np.float32))
            res = {**low, **high, "actions": self.manifest.decode(low["coeff_low"], high["coeff_high"], grip)}
        else:
            res = self._run(self.graph, feeds)
        return res if batched else {k: v[0] for k, v in res.items()}

    def __call__(self, obs: Mapping[str, Any], instruction: str | Sequence[str] | None = None) -> np.ndarray:
        """The physical action chunk(s): ``(K, A)``, or ``(B, K, A)`` for batched inputs."""
        return self.infer(obs, instruction)["actions"]

    def coarse(self, obs: Mapping[str, Any], instruction: str | Sequence[str] | None = None) -> np.ndarray:
        """The coarse chunk from the low stage alone (high band at its training mean)."""
        if "low" not in self.sessions:
            raise BundleError(f"{self.root}: coarse chunks need graph='stages'")
        feeds, batched = self.feeds(obs, instruction)
        low = self._run("low", feeds)
        grip = low.get("gripper", np.zeros((*low["coeff_low"].shape[:1], self.chunk, 0), np.float32))
        out = self.manifest.decode(low["coeff_low"], None, grip)
        return out if batched else out[0]
