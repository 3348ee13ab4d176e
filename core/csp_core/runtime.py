"""The one bundle runtime: load a bundle, look up instructions, build feeds, run the stages.

``csp-eval``, the export parity checks, the server's engine and library users all run a
policy through :class:`BundleRuntime`, so they accept the same instructions, feed the
graphs the same way and decode chunks with the same inverse DCT. What differs between them
lives on top: the server's engine adds batching and scheduling, ``csp-eval`` a sim loop.

Tensor compute sits behind :class:`ComputeBackend`: the local onnxruntime backend
(:mod:`csp_core.onnx_backend`) today, a remote engine such as Triton as another backend,
never as a second runtime. A backend states what it is once (:class:`BackendInfo`: the
providers it loaded, GPU or not, its batch limits) and how it is now (:meth:`health`), so
nothing above it probes for optional methods. The runtime itself imports neither
onnxruntime nor torch.

The stage sequence is written once, here (:meth:`BundleRuntime.compute`): the fused graph
in one call, or low -> (coarse chunk to a callback, which says whether the high stage is
still wanted) -> high -> decode. The server's engine batches and schedules around it.

Stages (the paper's two trunks):

* ``low``: observation + language -> ``coeff_low`` ``(B, split, S)`` and ``gripper``
  ``(B, K, G)``; decoding with the high band at its mean gives the *coarse* chunk;
* ``high``: the same inputs + ``coeff_low`` -> ``coeff_high`` ``(B, K - split, S)``;
* ``fused``: both stages, de-normalization and the inverse DCT in one graph -> ``actions``.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from csp_core.bundle import BundleError, Manifest, load_language_table, load_text_encoder, read_manifest
from csp_core.contract import InstructionTable, ObservationField, PolicySpec
from csp_core.spectral import idct, merge_coefficients

__all__ = [
    "GRAPH_INPUTS",
    "GRAPH_OUTPUTS",
    "BackendHealth",
    "BackendInfo",
    "BatchScope",
    "BundleRuntime",
    "ChunkDecoder",
    "ComputeBackend",
    "StageOutputs",
]

#: Output names each graph role must have (inputs are ``obs.<key>`` + ``lang``, and the
#: high stage also takes ``coeff_low``).
GRAPH_OUTPUTS: dict[str, tuple[str, ...]] = {
    "fused": ("actions",),
    "fused_int8": ("actions",),
    "low": ("coeff_low",),  # + "gripper" when the policy has gripper dims
    "high": ("coeff_high",),
}
GRAPH_INPUTS: dict[str, tuple[str, ...]] = {"high": ("coeff_low",)}


GPU_PROVIDERS = frozenset({"CUDAExecutionProvider", "TensorrtExecutionProvider"})


@dataclass(frozen=True)
class BackendInfo:
    """What a backend is, stated once when it has opened (the engine reads it at load).

    ``providers``: graph role (or ``"remote"``) -> the execution providers it actually loaded,
    in order (``session.get_providers()``, never the requested list: an image that cannot
    load CUDA runs on CPU and says so). ``gpu``: every graph runs on a GPU. ``max_batch``:
    the largest batch its models take (None: no limit of its own). ``max_inflight``: batches
    it may compute at once (more than 1 for a remote backend, whose round trips overlap).
    """

    providers: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    gpu: bool = False
    max_batch: int | None = None
    max_inflight: int = 1

    @staticmethod
    def of_sessions(providers: Mapping[str, Sequence[str]]) -> BackendInfo:
        """Local sessions: GPU when every graph loaded CUDA or TensorRT."""
        provs = {role: tuple(p) for role, p in providers.items()}
        gpu = bool(provs) and all(GPU_PROVIDERS & set(p) for p in provs.values())
        return BackendInfo(provs, gpu)

    @property
    def provider_list(self) -> list[str]:
        """Every provider loaded, first-seen order (``/v1/spec``, the log line, the gauge)."""
        out: list[str] = []
        for provs in self.providers.values():
            out += [p for p in provs if p not in out]
        return out


@dataclass(frozen=True)
class BackendHealth:
    """Whether the backend can compute now; ``reason`` says why not, ``hosts`` is a remote
    backend's per-host state (``/readyz``)."""

    ok: bool = True
    reason: str = ""
    hosts: tuple[Mapping[str, Any], ...] = ()


class BatchScope(Protocol):
    """What :meth:`ComputeBackend.batch_context` yields: after the batch's stages, the
    version of the model that computed them (None: the bundle's own)."""

    model_version: str | None


#: A backend that can compute (the default health; one value, not one per request).
HEALTHY = BackendHealth()


@dataclass
class _LocalScope:
    model_version: str | None = None


class ComputeBackend(Protocol):
    """Runs a bundle's graphs by role. Implementations: local onnxruntime, Triton.

    ``roles``, ``io``, ``run`` and ``close`` are required; ``info``, ``health`` and
    ``batch_context`` have the defaults of a local backend that states nothing (subclass this
    protocol to inherit them).
    """

    def roles(self) -> Collection[str]:
        """The graph roles this backend can run ("fused", "low", "high", ...)."""
        ...

    def io(self, role: str) -> tuple[list[str], list[str]]:
        """``(input names, output names)`` of one graph."""
        ...

    def run(self, role: str, outputs: Sequence[str], feeds: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        """Run one graph on batched feeds; returns ``outputs`` in order."""
        ...

    def close(self) -> None: ...

    def info(self) -> BackendInfo:
        """What this backend is (once open); the engine reads it once, at load."""
        return BackendInfo()

    def health(self) -> BackendHealth:
        """Whether it can compute now (a remote backend: at least one host is up)."""
        return HEALTHY

    def batch_context(
        self, first: float | None = None, last: float | None = None
    ) -> contextlib.AbstractContextManager[BatchScope]:
        """One batch's stages on this thread: ``first``/``last`` are its earliest and latest
        deadlines (``time.monotonic()``; None: none), for a remote backend's call timeouts
        and to keep one chunk's stages on one model version."""
        return contextlib.nullcontext(_LocalScope())


BackendFactory = Callable[[Path, Manifest, Sequence[str]], ComputeBackend]


@dataclass
class StageOutputs:
    """What one run produced: physical ``actions`` ``(B, K, A)``, normalized coefficients,
    and the graphs' own time in milliseconds (both stages for a staged run)."""

    actions: np.ndarray
    coeff_low: np.ndarray | None = None
    coeff_high: np.ndarray | None = None
    infer_ms: float = 0.0


#: ``on_coarse(actions, coeff_low, low_ms) -> still wanted``: the coarse chunk of a staged run;
#: False skips the high stage (every request of the batch is gone).
CoarseCallback = Callable[[np.ndarray, np.ndarray, float], bool]
#: ``timer(role, seconds)``: each graph call's time ("fused", "low", "high").
StageTimer = Callable[[str, float], None]


class ChunkDecoder:
    """Normalized stage outputs -> physical chunks: the one decoder of a manifest's chunks.

    Normalization as float32 arrays once (decoding runs on every chunk). ``coeff_high=None``
    gives the *coarse* chunk: high band zero in normalized space is its training mean, so the
    coarse chunk is the low-stage motion plus the mean fine correction, not an arbitrary zero.
    """

    def __init__(self, manifest: Manifest) -> None:
        norm = manifest.normalization
        self.chunk = manifest.chunk
        self.action_dim = manifest.action_dim
        self._spectral = list(manifest.spectral_dims)
        self._gripper = manifest.gripper_dims
        self._coeff_mean = np.asarray(norm.get("coeff_mean", 0.0), dtype=np.float32)
        self._coeff_std = np.asarray(norm.get("coeff_std", 1.0), dtype=np.float32)
        self._grip_mean = np.asarray(norm.get("gripper_mean", 0.0), dtype=np.float32)
        self._grip_std = np.asarray(norm.get("gripper_std", 1.0), dtype=np.float32)

    def decode(self, coeff_low: np.ndarray, coeff_high: np.ndarray | None, gripper: np.ndarray) -> np.ndarray:
        """``(B, split, S)`` low, ``(B, K - split, S)`` high or None, ``(B, K, G)`` gripper ->
        ``(B, K, A)`` float32."""
        k = self.chunk
        coeffs = merge_coefficients(coeff_low, coeff_high, k) * self._coeff_std + self._coeff_mean
        out = np.empty((coeffs.shape[0], k, self.action_dim), dtype=np.float32)
        out[..., self._spectral] = idct(coeffs.astype(np.float32, copy=False))
        if self._gripper:
            out[..., self._gripper] = gripper * self._grip_std + self._grip_mean
        return out


def _onnxruntime_factory(threads: int) -> BackendFactory:
    def make(root: Path, manifest: Manifest, roles: Sequence[str]) -> ComputeBackend:
        from csp_core.onnx_backend import OnnxRuntimeBackend

        return OnnxRuntimeBackend(root, manifest, roles, intra_op_threads=threads)

    return make


class BundleRuntime:
    """A loaded bundle. ``runtime(obs, instruction)`` gives a physical action chunk.

    ``graph`` is the default path of :meth:`infer`: ``"fused"``, ``"stages"`` (low then
    high, decoded here) or ``"fused_int8"``; ``None`` opens every graph the bundle has among
    fused/low/high (what a server wants: fused for plain requests, stages for coarse-first).
    ``backend`` builds the compute backend; by default local onnxruntime with ``threads``
    intra-op threads (or ``CSP_ORT_THREADS``; 0 lets onnxruntime choose). ``lazy=True``
    reads and checks the bundle but opens the backend only at :meth:`open`.
    """

    def __init__(
        self,
        bundle_dir: str | os.PathLike[str],
        graph: str | None = None,
        *,
        threads: int | None = None,
        backend: BackendFactory | None = None,
        lazy: bool = False,
    ) -> None:
        self.root = Path(bundle_dir)
        self.manifest: Manifest = read_manifest(self.root)
        m = self.manifest
        n = threads if threads is not None else int(os.environ.get("CSP_ORT_THREADS", "0"))
        # free-text bundles: known instructions stay table rows, other text goes to the encoder
        self.text_encoder = load_text_encoder(self.root, m, threads=n)
        self.instructions = InstructionTable(
            m.instructions, load_language_table(self.root, m), encoder=self.text_encoder
        )
        if graph is None:
            roles = [r for r in ("fused", "low", "high") if r in m.graphs]
            if "fused" not in roles and not m.has_stages:
                raise BundleError(f"{self.root}: bundle has neither a fused graph nor low+high stages")
            self.graph = "fused" if "fused" in roles else "stages"
        else:
            if graph not in ("fused", "stages", "fused_int8"):
                raise ValueError(f"graph must be fused, stages or fused_int8, got {graph!r}")
            roles = ["low", "high"] if graph == "stages" else [graph]
            missing = [r for r in roles if r not in m.graphs]
            if missing:
                have = ", ".join(sorted(m.graphs))
                raise BundleError(f"{self.root}: bundle has no {'/'.join(missing)} graph (has: {have})")
            self.graph = graph
        self._roles_wanted = roles
        self.fields: list[ObservationField] = list(m.observation)
        self.feed_names = [f"obs.{f.key}" for f in self.fields]
        self._factory = backend or _onnxruntime_factory(n)
        self.backend: ComputeBackend | None = None
        self.roles: frozenset[str] = frozenset()
        self.has_stages = m.has_stages and {"low", "high"} <= set(roles)
        self.has_fused = "fused" in roles
        self.decoder = ChunkDecoder(m)
        if not lazy:
            self.open()

    def open(self) -> None:
        """Create the backend and check its graphs' I/O (blocking: sessions compile here).

        Separate from construction so a server can read and validate the manifest before
        binding ports, then load the model while its health endpoints already answer.
        """
        if self.backend is not None:
            return
        if self.text_encoder is not None:
            self.text_encoder.open()
        backend = self._factory(self.root, self.manifest, self._roles_wanted)
        self.roles = frozenset(backend.roles())
        self.backend = backend
        self._check_io()

    # -- description ----------------------------------------------------------------------
    @property
    def chunk(self) -> int:
        return self.manifest.chunk

    @property
    def action_dim(self) -> int:
        return self.manifest.action_dim

    def spec(self, max_batch: int = 0) -> PolicySpec:
        """The spec a server announces; coarse chunks only when the stage graphs are open."""
        return replace(
            self.manifest.spec(max_batch),
            coarse_available=self.has_stages,
            free_text=self.instructions.free_text,
        )

    def _check_io(self) -> None:
        assert self.backend is not None
        base = {*self.feed_names, "lang"}
        for role in self.roles:
            ins, outs = self.backend.io(role)
            need_in = base | set(GRAPH_INPUTS.get(role, ()))
            need_out = set(GRAPH_OUTPUTS.get(role, ()))
            if not need_in <= set(ins) or not need_out <= set(outs):
                raise BundleError(
                    f"{self.root}: graph {role!r} has inputs {sorted(ins)} / outputs {sorted(outs)}; "
                    f"expected {sorted(need_in)} / {sorted(need_out)}"
                )
        self._low_outputs = (
            ["coeff_low", "gripper"] if "gripper" in self._io_outputs("low") else ["coeff_low"]
        )
        self._fused_outputs = {
            role: [o for o in self.backend.io(role)[1] if o in ("actions", "coeff_low", "coeff_high")]
            for role in self.roles
            if role.startswith("fused")
        }

    # -- inputs ---------------------------------------------------------------------------
    def embed(self, instruction: str | Sequence[str | None] | None, batch: int) -> np.ndarray:
        """``(B, D)`` language rows; raises :class:`csp_core.contract.InstructionError`."""
        return self.instructions.embed_batch(instruction, batch)

    def stack(self, observations: Sequence[Mapping[str, np.ndarray]], langs: Sequence[np.ndarray]) -> dict:
        """Feeds for a batch of already-validated observations (one dict each) and embeddings."""
        if len(observations) == 1:
            obs = observations[0]
            feeds = {name: obs[f.key][None] for name, f in zip(self.feed_names, self.fields, strict=True)}
            feeds["lang"] = langs[0][None]
            return feeds
        feeds = {
            name: np.stack([o[f.key] for o in observations])
            for name, f in zip(self.feed_names, self.fields, strict=True)
        }
        feeds["lang"] = np.stack(langs)
        return feeds

    def feeds(
        self, obs: Mapping[str, Any], instruction: str | Sequence[str | None] | None = None
    ) -> tuple[dict[str, np.ndarray], bool]:
        """Feeds from raw observations (batched or one), with checks; returns ``(feeds, batched)``."""
        feeds: dict[str, np.ndarray] = {}
        batched: bool | None = None
        for f, name in zip(self.fields, self.feed_names, strict=True):
            if f.key not in obs:
                keys = [o.key for o in self.fields]
                raise ValueError(f"observation is missing key {f.key!r} (bundle expects: {keys})")
            x = np.asarray(obs[f.key], dtype=f.np_dtype)
            if batched is None:
                batched = x.ndim == len(f.shape) + 1
            if not batched:
                x = x[None]
            if tuple(x.shape[1:]) != f.shape:
                raise ValueError(f"observation {f.key!r} has shape {x.shape[1:]}, bundle expects {f.shape}")
            feeds[name] = np.ascontiguousarray(x)
        b = next(iter(feeds.values())).shape[0] if feeds else 1
        feeds["lang"] = np.ascontiguousarray(self.embed(instruction, b))
        return feeds, bool(batched)

    def example_feeds(self, batch: int) -> dict[str, np.ndarray]:
        """Zero observations and the first instruction: warm-up and smoke tests."""
        feeds = {
            name: np.zeros((batch, *f.shape), dtype=f.np_dtype)
            for name, f in zip(self.feed_names, self.fields, strict=True)
        }
        feeds["lang"] = np.repeat(self.instructions.table[:1], batch, axis=0)
        return feeds

    # -- stages ---------------------------------------------------------------------------
    def run_fused(self, feeds: Mapping[str, np.ndarray], role: str = "fused") -> StageOutputs:
        backend = self._backend  # first: a closed runtime says so, whatever the role
        names = self._fused_outputs[role]
        named = dict(zip(names, backend.run(role, names, feeds), strict=True))
        return StageOutputs(named["actions"], named.get("coeff_low"), named.get("coeff_high"))

    def run_low(self, feeds: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """``(coeff_low, gripper)`` of the low stage."""
        outs = self._backend.run("low", self._low_outputs, feeds)
        if len(outs) == 2:
            return outs[0], outs[1]
        return outs[0], np.zeros((outs[0].shape[0], self.manifest.chunk, 0), np.float32)

    def run_high(self, feeds: dict[str, np.ndarray], coeff_low: np.ndarray) -> np.ndarray:
        """``coeff_high`` given the low stage's prediction (the paper's stop-gradient input)."""
        feeds["coeff_low"] = coeff_low
        (coeff_high,) = self._backend.run("high", ("coeff_high",), feeds)
        return coeff_high

    def decode(self, coeff_low: np.ndarray, coeff_high: np.ndarray | None, gripper: np.ndarray) -> np.ndarray:
        """Normalized stage outputs -> physical chunk(s) ``(B, K, A)`` (:class:`ChunkDecoder`)."""
        return self.decoder.decode(coeff_low, coeff_high, gripper)

    def run_stages(self, feeds: dict[str, np.ndarray]) -> StageOutputs:
        out = self.compute(feeds, stages=True)
        assert out is not None  # no callback: never skipped
        return out

    def compute(
        self,
        feeds: dict[str, np.ndarray],
        *,
        stages: bool,
        on_coarse: CoarseCallback | None = None,
        timer: StageTimer | None = None,
    ) -> StageOutputs | None:
        """The stage sequence on batched feeds: the fused graph in one call, or (``stages``)
        low -> ``on_coarse`` -> high -> decode; None when ``on_coarse`` said the rest is not
        wanted. ``timer`` gets each graph call's seconds; ``infer_ms`` is their sum."""
        if not stages:
            t0 = time.perf_counter()
            out = self.run_fused(feeds)
            dt = time.perf_counter() - t0
            if timer is not None:
                timer("fused", dt)
            out.infer_ms = dt * 1000.0
            return out
        t0 = time.perf_counter()
        coeff_low, gripper = self.run_low(feeds)
        low_s = time.perf_counter() - t0
        if timer is not None:
            timer("low", low_s)
        if on_coarse is not None and not on_coarse(
            self.decode(coeff_low, None, gripper), coeff_low, low_s * 1000.0
        ):
            return None
        t2 = time.perf_counter()
        coeff_high = self.run_high(feeds, coeff_low)
        high_s = time.perf_counter() - t2
        if timer is not None:
            timer("high", high_s)
        actions = self.decode(coeff_low, coeff_high, gripper)
        return StageOutputs(actions, coeff_low, coeff_high, (low_s + high_s) * 1000.0)

    # -- convenience ----------------------------------------------------------------------
    def infer(
        self,
        obs: Mapping[str, Any],
        instruction: str | Sequence[str | None] | None = None,
        graph: str | None = None,
    ) -> StageOutputs:
        """Actions (and coefficients where the path has them), batched like ``obs``."""
        feeds, batched = self.feeds(obs, instruction)
        path = graph or self.graph
        out = self.run_stages(feeds) if path == "stages" else self.run_fused(feeds, path)
        if batched:
            return out
        return StageOutputs(
            out.actions[0],
            None if out.coeff_low is None else out.coeff_low[0],
            None if out.coeff_high is None else out.coeff_high[0],
        )

    def __call__(
        self, obs: Mapping[str, Any], instruction: str | Sequence[str | None] | None = None
    ) -> np.ndarray:
        """The physical action chunk(s): ``(K, A)``, or ``(B, K, A)`` for batched inputs."""
        return self.infer(obs, instruction).actions

    def coarse(
        self, obs: Mapping[str, Any], instruction: str | Sequence[str | None] | None = None
    ) -> np.ndarray:
        """The coarse chunk from the low stage alone (high band at its training mean)."""
        if "low" not in self.roles:
            raise BundleError(f"{self.root}: coarse chunks need the stage graphs (graph='stages')")
        feeds, batched = self.feeds(obs, instruction)
        coeff_low, gripper = self.run_low(feeds)
        out = self.decode(coeff_low, None, gripper)
        return out if batched else out[0]

    def _io_outputs(self, role: str) -> list[str]:
        return self.backend.io(role)[1] if self.backend is not None and role in self.roles else []

    @property
    def _backend(self) -> ComputeBackend:
        if self.backend is None:
            raise RuntimeError("the runtime's backend is not open yet (call open())")
        return self.backend

    def close(self) -> None:
        if self.text_encoder is not None:
            self.text_encoder.close()
        if self.backend is not None:
            self.backend.close()
            self.backend = None
