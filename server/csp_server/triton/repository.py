"""A Triton model repository from a CSP bundle (``csp-triton repo``).

Layout (``NAME`` defaults to ``csp``; one directory per model, one sub-directory per version)::

    REPO/NAME_low/config.pbtxt      NAME_low/V/model.onnx     (or model.py + low.onnx: python kind)
    REPO/NAME_high/config.pbtxt     NAME_high/V/...
    REPO/NAME_fused/config.pbtxt    NAME_fused/V/...          (when the bundle has a fused graph)
    REPO/NAME_stages/config.pbtxt   NAME_stages/V/            (ensemble: low's outputs into high)

Two kinds:

* ``onnxruntime``: the bundle's graphs unchanged as ``platform: "onnxruntime_onnx"`` models,
  for NVIDIA's Triton container (ONNX Runtime backend; ``--tensorrt`` adds TensorRT as the
  GPU execution accelerator);
* ``python``: a Python-backend model (:mod:`csp_server.triton.python_model`) that runs the
  graph with onnxruntime in the backend's stub process (CUDA provider on GPU instances), for
  Triton builds without the ONNX Runtime backend, such as the ``tritonserver`` in the
  ``nvidia-pytriton`` wheel. The stub embeds the system's Python; ``--execution-env`` sets the
  model's ``EXECUTION_ENV_PATH`` to a virtualenv with onnxruntime and ``numpy<2``
  (``csp-triton stub-env`` makes one): with numpy 2 that stub fails every response ("output
  tensor shape does not match size").

Every model gets dynamic batching, instance groups (``--instances``, ``--gpus``),
version policy "latest 1", and the bundle's manifest in its ``parameters``: ``csp_manifest``
(JSON), ``csp_model_version``, ``csp_role`` and ``csp_fingerprint``, a hash of what the gateway
relies on (observation spec, language table, chunk layout, normalization).
``--queue-timeouts`` adds a queue policy that honours each request's timeout (the gateway
sends its remaining deadline), so Triton drops queued work nobody waits for any more. It is
off by default: with it, the ``tritonserver`` 2.51 of the nvidia-pytriton wheel stalled
about one request in 40 for exactly 500 ms (measured, python backend, CPU: ~100 stalls in
4000 sequential calls, none without the policy); compare triton-inference-server/server
issue 8870 on queue policies in the dynamic batcher. Measure before turning it on. The gateway
refuses a host whose models have another fingerprint than its own bundle: it decodes and
embeds with its bundle, so mixing would give wrong actions, not an error.

The ensemble's steps name version ``V`` explicitly, and all models of one repository
version share ``V``: a chunk through the ensemble never mixes versions, and the gateway pins
the high stage to the version the low stage answered with.

Configs are built as tritonclient's ``inference.ModelConfig`` protobuf and written in text
format, so they parse exactly as Triton parses them.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import py_compile
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.bundle import BundleError, Manifest, load_language_table, read_manifest
from csp_core.cli import CliError, UsageError
from csp_server.triton import DEFAULT_NAME, model_name

__all__ = [
    "RepoOptions",
    "config_text",
    "decode_fingerprint",
    "graph_io",
    "parse_config",
    "write_repository",
]

KINDS = ("onnxruntime", "python")

# onnxruntime's type strings -> Triton's data types
_ORT_TO_TRITON = {
    "tensor(float)": "TYPE_FP32",
    "tensor(float16)": "TYPE_FP16",
    "tensor(double)": "TYPE_FP64",
    "tensor(uint8)": "TYPE_UINT8",
    "tensor(int8)": "TYPE_INT8",
    "tensor(int32)": "TYPE_INT32",
    "tensor(int64)": "TYPE_INT64",
    "tensor(bool)": "TYPE_BOOL",
}

_PYTHON_MODEL = Path(__file__).with_name("python_model.py")


@dataclass
class RepoOptions:
    """What ``csp-triton repo`` takes; every field is one of its flags."""

    kind: str = "onnxruntime"
    name: str = DEFAULT_NAME
    instances: int = 1  # instances per device (per listed GPU, or on the CPU)
    gpus: list[int] | None = None  # None: KIND_AUTO (GPU when present); []: KIND_CPU; ids: KIND_GPU
    max_batch: int = 16
    max_queue_delay_us: int = 100
    tensorrt: bool = False
    tensorrt_precision: str = "fp16"
    version: int | None = None  # None: 1 for a new repository, the next free version otherwise
    threads: int = 0  # intra-op threads per instance (0: the backend's default)
    execution_env: str | None = None  # python kind: EXECUTION_ENV_PATH (a virtualenv or conda-pack)
    providers: str = "auto"  # python kind: auto (CUDA on GPU instances), cpu, cuda, tensorrt
    queue_timeouts: bool = False  # a queue policy honouring the requests' timeouts (see above)

    def validate(self) -> None:
        if self.kind not in KINDS:
            raise UsageError(f"--kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if not self.name or not all(c.isalnum() or c in "_-" for c in self.name):
            raise UsageError(f"--name must be letters, digits, '_' or '-', got {self.name!r}")
        if self.instances < 1:
            raise UsageError("--instances must be >= 1")
        if self.max_batch < 1:
            raise UsageError("--max-batch must be >= 1")
        if self.max_queue_delay_us < 0:
            raise UsageError("--max-queue-delay-us must be >= 0")
        if self.version is not None and self.version < 1:
            raise UsageError("--version must be >= 1")
        if self.tensorrt_precision not in ("fp16", "fp32"):
            raise UsageError("--tensorrt-precision must be fp16 or fp32")
        if self.execution_env and self.kind != "python":
            raise UsageError("--execution-env is for the python kind")
        if self.providers not in ("auto", "cpu", "cuda", "tensorrt"):
            raise UsageError("--providers must be auto, cpu, cuda or tensorrt")


# -- what the gateway must agree on -------------------------------------------------------------
def decode_fingerprint(manifest: Manifest, language_table: np.ndarray) -> str:
    """SHA-256 (16 hex digits) of what a gateway relies on when another process computes.

    The gateway builds the feeds (observation fields, the language embedding table) and decodes
    the stage outputs (chunk, split, dims, normalization) from its own bundle; a Triton model
    with a different fingerprint would return plausible but wrong actions.
    """
    norm = manifest.normalization
    doc = {
        "observation": [[o.key, list(o.shape), o.dtype] for o in manifest.observation],
        "chunk": manifest.chunk,
        "split": manifest.split,
        "action_dim": manifest.action_dim,
        "spectral_dims": list(manifest.spectral_dims),
        "norm": {
            k: np.asarray(norm.get(k, 0.0), dtype=np.float32).round(7).tolist()
            for k in ("coeff_mean", "coeff_std", "gripper_mean", "gripper_std")
        },
        "instructions": list(manifest.instructions),
    }
    h = hashlib.sha256(json.dumps(doc, sort_keys=True).encode())
    h.update(np.ascontiguousarray(language_table, dtype=np.float32).tobytes())
    return h.hexdigest()[:16]


def graph_io(
    path: str | os.PathLike[str],
) -> tuple[list[tuple[str, str, list[int]]], list[tuple[str, str, list[int]]]]:
    """``(inputs, outputs)`` of an ONNX graph as ``(name, Triton type, dims without batch)``.

    Read with onnxruntime (the server extra has it; the ``onnx`` package is not needed).
    """
    from csp_core.onnx_sessions import open_session

    sess = open_session(path, intra_op_threads=1)  # shared pool: also fine inside a server process

    def conv(args: Any) -> list[tuple[str, str, list[int]]]:
        out = []
        for a in args:
            if a.type not in _ORT_TO_TRITON:
                raise BundleError(
                    f"{path}: tensor {a.name!r} has type {a.type}, which Triton configs here do not map"
                )
            dims = [d if isinstance(d, int) and d > 0 else -1 for d in a.shape[1:]]
            out.append((a.name, _ORT_TO_TRITON[a.type], dims))
        return out

    return conv(sess.get_inputs()), conv(sess.get_outputs())


# -- configs ------------------------------------------------------------------------------------
def _pb() -> Any:
    try:
        from tritonclient.grpc import model_config_pb2
    except (ImportError, RuntimeError) as exc:  # tritonclient raises RuntimeError without grpc
        raise CliError(
            f"writing Triton configs needs tritonclient (pip install '.[triton]'): {exc}"
        ) from None
    return model_config_pb2


def config_text(config: Any) -> str:
    from google.protobuf import text_format

    return text_format.MessageToString(config)


def parse_config(text: str) -> Any:
    """``config.pbtxt`` text -> ``inference.ModelConfig`` (raises on anything Triton would refuse)."""
    from google.protobuf import text_format

    return text_format.Parse(text, _pb().ModelConfig())


def _tensor(msg: Any, name: str, dtype: str, dims: Sequence[int]) -> None:
    pb = _pb()
    msg.name = name
    msg.data_type = pb.DataType.Value(dtype)
    msg.dims.extend(int(d) for d in dims)


def _common(cfg: Any, opts: RepoOptions, params: dict[str, str]) -> None:
    cfg.max_batch_size = opts.max_batch
    cfg.version_policy.latest.num_versions = 1
    for k, v in params.items():
        cfg.parameters[k].string_value = v


def _scheduling(cfg: Any, opts: RepoOptions) -> None:
    pb = _pb()
    db = cfg.dynamic_batching
    db.max_queue_delay_microseconds = opts.max_queue_delay_us
    if opts.queue_timeouts:
        # Each request carries the gateway's remaining deadline as Triton's timeout: a request
        # still queued past it is rejected instead of computed for nobody.
        db.default_queue_policy.timeout_action = pb.ModelQueuePolicy.REJECT
        db.default_queue_policy.allow_timeout_override = True
    group = cfg.instance_group.add()
    group.count = opts.instances
    if opts.gpus is None:
        group.kind = pb.ModelInstanceGroup.KIND_AUTO
    elif not opts.gpus:
        group.kind = pb.ModelInstanceGroup.KIND_CPU
    else:
        group.kind = pb.ModelInstanceGroup.KIND_GPU
        group.gpus.extend(opts.gpus)


def _graph_config(
    name: str,
    role: str,
    io: tuple[list, list],
    opts: RepoOptions,
    params: dict[str, str],
    graph_file: str,
) -> Any:
    pb = _pb()
    cfg = pb.ModelConfig()
    cfg.name = name
    ins, outs = io
    for n, t, d in ins:
        _tensor(cfg.input.add(), n, t, d)
    for n, t, d in outs:
        _tensor(cfg.output.add(), n, t, d)
    params = dict(params, csp_role=role)
    if opts.kind == "onnxruntime":
        cfg.platform = "onnxruntime_onnx"
        cfg.default_model_filename = "model.onnx"
        if opts.threads:
            params["intra_op_thread_count"] = str(opts.threads)
            params["inter_op_thread_count"] = "1"
        if opts.tensorrt:
            acc = cfg.optimization.execution_accelerators.gpu_execution_accelerator.add()
            acc.name = "tensorrt"
            acc.parameters["precision_mode"] = opts.tensorrt_precision.upper()
            acc.parameters["max_workspace_size_bytes"] = str(1 << 30)
    else:
        cfg.backend = "python"
        params["csp_graph"] = graph_file
        params["csp_providers"] = "tensorrt" if opts.tensorrt else opts.providers
        params["intra_op_threads"] = str(opts.threads)
        if opts.execution_env:
            params["EXECUTION_ENV_PATH"] = opts.execution_env
    _common(cfg, opts, params)
    _scheduling(cfg, opts)
    return cfg


def _ensemble_config(
    name: str,
    low: str,
    high: str,
    low_io: tuple[list, list],
    high_io: tuple[list, list],
    version: int,
    opts: RepoOptions,
    params: dict[str, str],
) -> Any:
    pb = _pb()
    cfg = pb.ModelConfig()
    cfg.name = name
    cfg.platform = "ensemble"
    low_in, low_out = low_io
    high_in, high_out = high_io
    declared = {n for n, _, _ in low_in}
    for n, t, d in low_in:
        _tensor(cfg.input.add(), n, t, d)
    for n, t, d in high_in:  # inputs of high that are not low outputs (normally none beyond low's)
        if n not in declared and n not in {o for o, _, _ in low_out}:
            _tensor(cfg.input.add(), n, t, d)
            declared.add(n)
    for n, t, d in [*low_out, *high_out]:
        _tensor(cfg.output.add(), n, t, d)
    for model, (ins, outs) in ((low, low_io), (high, high_io)):
        step = cfg.ensemble_scheduling.step.add()
        step.model_name = model
        step.model_version = version  # never "latest": one chunk, one version
        for n, _, _ in ins:
            step.input_map[n] = n
        for n, _, _ in outs:
            step.output_map[n] = n
    _common(cfg, opts, dict(params, csp_role="stages"))
    return cfg


# -- writing ------------------------------------------------------------------------------------
def _versions(model_dir: Path) -> list[int]:
    if not model_dir.is_dir():
        return []
    return sorted(int(p.name) for p in model_dir.iterdir() if p.is_dir() and p.name.isdigit())


def _copy_graph(bundle: Path, graph: str, dest: Path, as_name: str) -> None:
    """The graph file (renamed) plus external-data files that sit beside it under its stem."""
    shutil.copyfile(bundle / graph, dest / as_name)
    stem = Path(graph).name
    for extra in bundle.iterdir():
        if extra.is_file() and extra.name != stem and extra.name.startswith(stem + "."):
            shutil.copyfile(extra, dest / extra.name)  # e.g. low.onnx.data, referenced by name


def _precompile(source: Path) -> None:
    """Write ``model.py``'s bytecode now, in the version directory before it is renamed into
    place. The python backend's stub (an embedded interpreter: PYTHONDONTWRITEBYTECODE does
    not reach it) would otherwise write ``__pycache__/`` there when it loads the model, and a
    Triton polling the repository then finds the version modified and reloads every model
    once, shortly after start: statistics reset, calls failed meanwhile. A stub of another
    Python version than this one still writes its own file (and Triton reloads once)."""
    py_compile.compile(str(source), cfile=importlib.util.cache_from_source(str(source)), doraise=True)


def write_repository(
    bundle_dir: str | os.PathLike[str], out: str | os.PathLike[str], opts: RepoOptions
) -> dict[str, Any]:
    """Write (or add a version to) a model repository; returns a summary (models, version, files)."""
    opts.validate()
    bundle = Path(bundle_dir)
    try:
        manifest = read_manifest(bundle)
        table = load_language_table(bundle, manifest)
    except BundleError as exc:
        raise CliError(str(exc)) from None
    if not (manifest.has_stages or "fused" in manifest.graphs):
        raise CliError(f"{bundle}: bundle has neither low+high stages nor a fused graph")
    repo = Path(out)
    roles = [r for r in ("low", "high", "fused") if r in manifest.graphs]
    names = {r: model_name(opts.name, r) for r in (*roles, "stages")}
    existing = sorted({v for n in names.values() for v in _versions(repo / n)})
    version = opts.version or ((existing[-1] + 1) if existing else 1)
    clash = [n for n in names.values() if (repo / n / str(version)).exists()]
    if clash:
        raise CliError(
            f"{repo}: version {version} already exists for {', '.join(clash)} (pass another --version)"
        )
    fingerprint = decode_fingerprint(manifest, table)
    params = {
        "csp_manifest": json.dumps(manifest.to_json(), sort_keys=True, separators=(",", ":")),
        "csp_model_version": manifest.model_version,
        "csp_fingerprint": fingerprint,
    }
    ios = {r: graph_io(bundle / manifest.graphs[r]) for r in roles}
    configs: dict[str, Any] = {}
    for r in roles:
        graph_file = Path(manifest.graphs[r]).name
        configs[r] = _graph_config(names[r], r, ios[r], opts, params, graph_file)
    if manifest.has_stages:
        configs["stages"] = _ensemble_config(
            names["stages"], names["low"], names["high"], ios["low"], ios["high"], version, opts, params
        )
    files: list[str] = []
    # A Triton polling the repository must never see half a version: each version directory
    # is filled under a name Triton ignores (not an integer), then renamed; configs last.
    for r in configs:
        mdir = repo / names[r]
        final = mdir / str(version)
        vdir = mdir / f".{version}.tmp"
        if vdir.exists():
            shutil.rmtree(vdir)
        vdir.mkdir(parents=True)
        if r != "stages":
            graph = manifest.graphs[r]
            if opts.kind == "onnxruntime":
                _copy_graph(bundle, graph, vdir, "model.onnx")
            else:
                _copy_graph(bundle, graph, vdir, Path(graph).name)
                shutil.copyfile(_PYTHON_MODEL, vdir / "model.py")
                _precompile(vdir / "model.py")
        os.replace(vdir, final)
    for r, cfg in configs.items():
        mdir = repo / names[r]
        text = config_text(cfg)
        parse_config(text)  # what Triton will parse: fail here, not on the GPU host
        tmp = mdir / ".config.pbtxt.tmp"
        tmp.write_text(text)
        os.replace(tmp, mdir / "config.pbtxt")
        files += [str(p.relative_to(repo)) for p in sorted(mdir.rglob("*")) if p.is_file()]
    return {
        "repository": str(repo),
        "kind": opts.kind,
        "version": version,
        "models": {r: names[r] for r in configs},
        "fingerprint": fingerprint,
        "model_version": manifest.model_version,
        "files": sorted(set(files)),
    }
