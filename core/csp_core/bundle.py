"""Policy bundles (docs/interfaces.md §4): what ``csp-export`` writes and ``csp-server`` loads.

A bundle is a directory::

    manifest.json      this module's :class:`Manifest`
    low.onnx           stage graph: observation + language -> low coefficients (+ gripper)
    high.onnx          stage graph: observation + language + low coefficients -> high coefficients
    policy.onnx        fused graph: both stages + de-normalization + inverse DCT -> actions
    language.npy       (L, D) float32 embeddings of the known instructions, row i = instructions[i]
    language/          optional, bundles of a frozen sentence encoder: encoder.onnx + tokenizer.json,
                       named by the manifest's language section (free_text, encoder_file,
                       tokenizer_file, max_tokens); then any instruction text can be embedded

Graph I/O names are fixed here so the exporter and the server agree without importing each
other (the server has no torch):

* inputs ``obs.<key>`` (float32 ``(B, *shape)`` for low-dim keys, uint8 ``(B, H, W, 3)`` for
  images), ``lang`` float32 ``(B, D)``; the high stage also takes ``coeff_low``.
* outputs: low stage ``coeff_low`` ``(B, split, S)`` and ``gripper`` ``(B, K, G)``; high stage
  ``coeff_high`` ``(B, K - split, S)``; fused graph ``actions`` ``(B, K, A)`` in physical
  units, plus ``coeff_low``/``coeff_high`` so a server can also send coefficients.
  Stage coefficients are in the *normalized* coefficient space; :class:`csp_core.runtime.ChunkDecoder`
  turns them into physical actions with the one inverse DCT in :mod:`csp_core.spectral`.

Non-spectral methods (``time_chunk``) have only the fused graph.
Reading a bundle never unpickles anything: JSON and ``.npy`` with ``allow_pickle=False``.

A bundle is untrusted input too. Every file a manifest names (``graphs``, ``language.file``,
the encoder and tokenizer) is resolved by :func:`csp_core.safe_paths.resolve_inside` and
refused if it leaves the bundle (``..``, an absolute path, a symlink out). Sizes are bounded
before anything is allocated from them: ``manifest.json`` at :data:`MAX_MANIFEST_BYTES`,
``action_dim``, ``chunk``, observation shapes and language sizes at the ``MAX_*`` limits
below, and the language table's ``.npy`` header is checked against the manifest before its
rows are read.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.contract import ObservationField, PolicySpec
from csp_core.safe_paths import UnsafePathError, check_relative, resolve_inside

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
LANGUAGE_FILE = "language.npy"
#: Where csp-export puts a sentence encoder (``language/encoder.onnx``, ``language/tokenizer.json``).
LANGUAGE_DIR = "language"
TEXT_ENCODER_FILE = "encoder.onnx"
TOKENIZER_FILE = "tokenizer.json"
#: The manifest ``language`` fields that a free-text bundle must have.
FREE_TEXT_FIELDS = ("encoder_file", "tokenizer_file", "max_tokens")
#: Bounds on what a manifest may declare, far above any real policy (7-30 action dims,
#: chunks of 8-64, 224x224 cameras) and far below what would exhaust memory: a manifest
#: with action_dim 10**9 is refused before a list of 10**9 gripper dims is built.
MAX_MANIFEST_BYTES = 16 * 1024**2
MAX_ACTION_DIM = 1024
MAX_CHUNK = 4096
MAX_OBS_FIELDS = 256
MAX_OBS_ELEMENTS = 1 << 26  # per field: a 4096 x 4096 x 3 camera fits
MAX_LANGUAGE_DIM = 1 << 16
MAX_INSTRUCTIONS = 1 << 20
MAX_TOKENS = 1 << 16

__all__ = [
    "FREE_TEXT_FIELDS",
    "LANGUAGE_DIR",
    "SCHEMA_VERSION",
    "TEXT_ENCODER_FILE",
    "TOKENIZER_FILE",
    "BundleError",
    "Manifest",
    "bundle_path",
    "check_graph_shapes",
    "load_language_table",
    "load_text_encoder",
    "read_manifest",
    "write_manifest",
]


class BundleError(ValueError):
    """A bundle directory is missing, incomplete or from an incompatible version."""


def _name_inside(name: object, where: str, field_name: str) -> str:
    """A file name from the manifest, lexically inside the bundle (no ``..``, not absolute)."""
    try:
        return check_relative(name, f"{where}: {field_name} must be a path inside the bundle")
    except UnsafePathError as exc:
        raise BundleError(str(exc)) from None


def bundle_path(bundle_dir: str | os.PathLike[str], name: object, field_name: str) -> Path:
    """``bundle_dir / name`` for a file the manifest names, refused if it leaves the bundle
    (``..``, absolute, or a symlink whose target is outside); ``field_name`` is the
    manifest field (``graphs.fused``) the error names."""
    try:
        return resolve_inside(
            bundle_dir, name, f"{bundle_dir}: {field_name} must be a path inside the bundle"
        )
    except UnsafePathError as exc:
        raise BundleError(str(exc)) from None


def _json_int(value: object, field_name: str) -> int:
    """A manifest integer as written: ``int()`` would take 7.5 as 7 and ``true`` as 1."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{field_name} must be an integer, got {value!r}"[:300])
    return value


def _bounded_int(value: object, lo: int, hi: int, where: str, field_name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise BundleError(f"{where}: {field_name} must be an integer >= {lo} and <= {hi}, got {value!r}")
    return value


@dataclass
class Manifest:
    """The bundle's self-description. Field names are the contract; see the module doc."""

    method: str
    chunk: int
    split: int | None  # None for methods without a coefficient split (time_chunk)
    action_dim: int
    spectral_dims: list[int]
    control_hz: float
    observation: list[ObservationField]
    normalization: dict[str, Any]  # coeff_mean/coeff_std (K, S); gripper_mean/gripper_std (G,); obs stats
    language: dict[str, Any]  # encoder, dim, instructions (list[str]), file[, free_text fields]
    graphs: dict[str, str]  # role ("fused", "low", "high") -> file name
    model_version: str = "0"
    schema_version: int = SCHEMA_VERSION
    extra: dict[str, Any] = field(default_factory=dict)

    # -- derived --------------------------------------------------------------------------
    @property
    def gripper_dims(self) -> list[int]:
        spectral = set(self.spectral_dims)
        return [d for d in range(self.action_dim) if d not in spectral]

    @property
    def instructions(self) -> list[str]:
        return list(self.language.get("instructions", []))

    @property
    def free_text(self) -> bool:
        """The bundle ships its sentence encoder: instructions outside the list are embedded."""
        return bool(self.language.get("free_text", False))

    @property
    def has_stages(self) -> bool:
        """Stage graphs present: a coarse chunk can be computed before the final one."""
        return "low" in self.graphs and "high" in self.graphs and self.split is not None

    def spec(self, max_batch: int = 0) -> PolicySpec:
        """The policy as a server announces it (``GetSpec``)."""
        names = self.extra.get("action_names") or self.extra.get("action_layout") or []
        return PolicySpec(
            chunk=self.chunk,
            control_hz=self.control_hz,
            action_dim=self.action_dim,
            split=self.split or 0,
            spectral_dims=tuple(self.spectral_dims),
            gripper_dims=tuple(self.gripper_dims),
            observation=tuple(self.observation),
            instructions=tuple(self.instructions),
            method=self.method,
            model_version=self.model_version,
            coarse_available=self.has_stages,
            max_batch=max_batch,
            free_text=self.free_text,
            action_names=tuple(str(n) for n in names) if isinstance(names, list) else (),
        )

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["observation"] = {
            "keys": [o.key for o in self.observation],
            "shapes": {o.key: list(o.shape) for o in self.observation},
            "dtypes": {o.key: o.dtype for o in self.observation},
        }
        return d

    @staticmethod
    def from_json(d: dict[str, Any], where: str = "manifest") -> Manifest:
        try:
            version = int(d["schema_version"])
            if version != SCHEMA_VERSION:
                raise BundleError(
                    f"{where}: schema_version {version} is not supported (this build reads {SCHEMA_VERSION})"
                )
            obs = d["observation"]
            specs = [
                ObservationField(
                    k,
                    tuple(_json_int(x, f"observation.shapes.{k}") for x in obs["shapes"][k]),
                    str(obs["dtypes"][k]),
                )
                for k in obs["keys"]
            ]
            m = Manifest(
                method=str(d["method"]),
                chunk=_json_int(d["chunk"], "chunk"),
                split=None if d.get("split") is None else _json_int(d["split"], "split"),
                action_dim=_json_int(d["action_dim"], "action_dim"),
                spectral_dims=[_json_int(x, "spectral_dims") for x in d["spectral_dims"]],
                control_hz=float(d["control_hz"]),
                observation=specs,
                normalization=dict(d["normalization"]),
                language=dict(d["language"]),
                graphs={str(k): str(v) for k, v in d["graphs"].items()},
                model_version=str(d.get("model_version", "0")),
                schema_version=version,
                extra=dict(d.get("extra", {})),
            )
        except KeyError as exc:
            raise BundleError(f"{where}: missing field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            if isinstance(exc, BundleError):
                raise
            raise BundleError(f"{where}: malformed field ({exc})") from None
        m.validate(where)
        return m

    def validate(self, where: str = "manifest") -> None:
        """Consistency and bounds; runs on every manifest read, before anything is sized by it."""
        if self.chunk < 1:
            raise BundleError(f"{where}: chunk must be >= 1")
        _bounded_int(self.chunk, 1, MAX_CHUNK, where, "chunk")
        _bounded_int(self.action_dim, 1, MAX_ACTION_DIM, where, "action_dim")
        if self.split is not None and not 0 < self.split < self.chunk:
            raise BundleError(f"{where}: split {self.split} not in (0, chunk={self.chunk})")
        if len(self.spectral_dims) > self.action_dim or any(
            not 0 <= d < self.action_dim for d in self.spectral_dims
        ):
            raise BundleError(
                f"{where}: spectral_dims {self.spectral_dims[:16]} out of range"
                f" for action_dim {self.action_dim}"
            )
        if len(set(self.spectral_dims)) != len(self.spectral_dims):
            raise BundleError(f"{where}: spectral_dims {self.spectral_dims} repeat a dimension")
        if not math.isfinite(self.control_hz) or self.control_hz <= 0:
            raise BundleError(f"{where}: control_hz must be a finite number > 0, got {self.control_hz}")
        if len(self.observation) > MAX_OBS_FIELDS:
            raise BundleError(
                f"{where}: {len(self.observation)} observation fields, at most {MAX_OBS_FIELDS}"
            )
        for o in self.observation:
            if any(d < 1 for d in o.shape) or math.prod(o.shape) > MAX_OBS_ELEMENTS:
                raise BundleError(
                    f"{where}: observation {o.key!r} has shape {list(o.shape)[:8]}; every dim must be >= 1"
                    f" and at most {MAX_OBS_ELEMENTS} elements in all"
                )
        if not self.graphs:
            raise BundleError(f"{where}: no graphs listed")
        for role, name in self.graphs.items():
            _name_inside(name, where, f"graphs.{role}")
        _name_inside(self.language.get("file", LANGUAGE_FILE), where, "language.file")
        if "dim" in self.language:
            _bounded_int(self.language["dim"], 1, MAX_LANGUAGE_DIM, where, "language.dim")
        if len(self.instructions) > MAX_INSTRUCTIONS:
            raise BundleError(f"{where}: {len(self.instructions)} instructions, at most {MAX_INSTRUCTIONS}")
        if self.free_text:
            for key in FREE_TEXT_FIELDS:
                if key not in self.language:
                    raise BundleError(f"{where}: language.free_text is set but language.{key} is missing")
            for key in ("encoder_file", "tokenizer_file"):
                _name_inside(self.language[key], where, f"language.{key}")
            _bounded_int(self.language["max_tokens"], 1, MAX_TOKENS, where, "language.max_tokens")

    # -- decoding -------------------------------------------------------------------------


def read_manifest(bundle_dir: str | os.PathLike[str]) -> Manifest:
    """Read and validate ``<bundle>/manifest.json``; checks the files it names exist, inside."""
    root = Path(bundle_dir)
    if not root.is_dir():
        raise BundleError(f"{root}: not a bundle directory")
    path = bundle_path(root, MANIFEST, MANIFEST)
    if not path.exists():
        raise BundleError(f"{root}: no {MANIFEST} (is this a bundle written by csp-export?)")
    size = path.stat().st_size
    if size > MAX_MANIFEST_BYTES:
        raise BundleError(f"{path}: {size} bytes, a manifest is at most {MAX_MANIFEST_BYTES}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BundleError(f"{path}: invalid JSON ({exc})") from None
    except RecursionError:
        raise BundleError(f"{path}: nested too deeply to be a manifest") from None
    if not isinstance(data, dict):
        raise BundleError(f"{path}: must be a JSON object")
    m = Manifest.from_json(data, str(path))
    for role, name in m.graphs.items():
        if not bundle_path(root, name, f"graphs.{role}").is_file():
            raise BundleError(f"{root}: graph {role!r} file {name!r} is missing")
    if m.free_text:
        for key in ("encoder_file", "tokenizer_file"):
            if not bundle_path(root, m.language[key], f"language.{key}").is_file():
                raise BundleError(f"{root}: language.{key} {m.language[key]!r} is missing")
    return m


def check_graph_shapes(
    manifest: Manifest,
    role: str,
    declared: Mapping[str, Sequence[int | str | None]],
    where: str = "bundle",
) -> None:
    """The dimensions a graph fixes must be the manifest's (names and layouts: module doc).

    ``declared`` maps a graph input or output name to its declared shape, as onnxruntime
    reports it (``NodeArg.shape``: ints for fixed dims, strings or None for symbolic ones).
    The batch dim and symbolic dims are not compared; a fixed dim that differs, or a rank
    that differs, is a :class:`BundleError`: a manifest that claims ``action_dim`` 1024
    for a graph that returns 7 is refused at load, not at the first decode.
    """
    k, s = manifest.chunk, len(manifest.spectral_dims)
    want: dict[str, tuple[int | None, ...]] = {f"obs.{o.key}": (None, *o.shape) for o in manifest.observation}
    if "dim" in manifest.language:
        want["lang"] = (None, int(manifest.language["dim"]))
    if role.startswith("fused"):
        want["actions"] = (None, k, manifest.action_dim)
    if manifest.split is not None:
        want["coeff_low"] = (None, manifest.split, s)
        want["coeff_high"] = (None, k - manifest.split, s)
    want["gripper"] = (None, k, len(manifest.gripper_dims))
    for name, shape in declared.items():
        expect = want.get(name)
        if expect is None:
            continue
        dims = list(shape)
        bad = len(dims) != len(expect) or any(
            e is not None and isinstance(d, int) and not isinstance(d, bool) and d != e
            for d, e in zip(dims, expect, strict=False)
        )
        if bad:
            shown = ["B" if e is None else e for e in expect]
            raise BundleError(
                f"{where}: graph {role!r} declares {name} as {dims[:8]}, the manifest says {shown}"
            )


def _npy_header(path: Path) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype from an ``.npy`` header, before any row is read."""
    with open(path, "rb") as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise ValueError(f"npy format version {version} is not read here (1.0 and 2.0 are)")
    return tuple(shape), dtype


def load_language_table(bundle_dir: str | os.PathLike[str], manifest: Manifest) -> np.ndarray:
    """The ``(L, D)`` instruction embeddings, row-aligned with ``manifest.instructions``.

    The header is checked first (2-D, ``L`` rows, ``D`` within bounds), so a 100-byte
    file declaring 10**12 floats is an error, not a read.
    """
    path = bundle_path(bundle_dir, manifest.language.get("file", LANGUAGE_FILE), "language.file")
    if not path.exists():
        raise BundleError(f"{path}: language table missing")
    want = len(manifest.instructions)
    try:
        shape, dtype = _npy_header(path)
    except (ValueError, OSError, EOFError, SyntaxError) as exc:
        raise BundleError(f"{path}: not a readable language table ({exc})") from None
    if dtype.hasobject:  # pickled Python objects: never loaded
        raise BundleError(
            f"{path}: not a readable language table (object arrays need allow_pickle, which is off)"
        )
    if len(shape) != 2 or shape[0] != want or not 1 <= shape[1] <= MAX_LANGUAGE_DIM:
        raise BundleError(
            f"{path}: expected ({want}, D) embeddings, got {shape} (D at most {MAX_LANGUAGE_DIM})"
        )
    if dtype.kind != "f":
        raise BundleError(f"{path}: expected a float array of embeddings")
    try:
        table = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:  # not an .npy, truncated, or pickled objects
        raise BundleError(f"{path}: not a readable language table ({exc})") from None
    if not isinstance(table, np.ndarray) or table.dtype.kind != "f":
        raise BundleError(f"{path}: expected a float array of embeddings")
    if table.ndim != 2 or table.shape[0] != len(manifest.instructions):
        raise BundleError(f"{path}: expected ({len(manifest.instructions)}, D) embeddings, got {table.shape}")
    return table.astype(np.float32, copy=False)


def load_text_encoder(
    bundle_dir: str | os.PathLike[str], manifest: Manifest, *, threads: int = 0, cache_size: int = 1024
) -> Any:
    """The bundle's :class:`csp_core.text_encoder.TextEncoder`, or ``None`` without ``free_text``.

    Reads the tokenizer now (needs the ``tokenizers`` package); the onnxruntime session
    opens at the encoder's ``open()`` or first use. Bad files are a :class:`BundleError`.
    """
    if not manifest.free_text:
        return None
    from csp_core.text_encoder import TextEncoder

    lang = manifest.language
    return TextEncoder(
        bundle_path(bundle_dir, lang["encoder_file"], "language.encoder_file"),
        bundle_path(bundle_dir, lang["tokenizer_file"], "language.tokenizer_file"),
        max_tokens=int(lang["max_tokens"]),
        dim=int(lang["dim"]) if "dim" in lang else None,
        cache_size=cache_size,
        threads=threads,
    )


def write_manifest(bundle_dir: str | os.PathLike[str], manifest: Manifest) -> Path:
    """Write ``manifest.json`` atomically (temp file, then rename)."""
    manifest.validate()
    root = Path(bundle_dir)
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".{MANIFEST}.tmp"
    tmp.write_text(json.dumps(manifest.to_json(), indent=2))
    os.replace(tmp, root / MANIFEST)
    return root / MANIFEST
