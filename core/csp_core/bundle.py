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
  Stage coefficients are in the *normalized* coefficient space; :meth:`Manifest.decode`
  turns them into physical actions with the one inverse DCT in :mod:`csp_core.spectral`.

Non-spectral methods (``time_chunk``) have only the fused graph.
Reading a bundle never unpickles anything: JSON and ``.npy`` with ``allow_pickle=False``.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.contract import ObservationField, PolicySpec
from csp_core.spectral import idct, merge_coefficients

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
LANGUAGE_FILE = "language.npy"
#: Where csp-export puts a sentence encoder (``language/encoder.onnx``, ``language/tokenizer.json``).
LANGUAGE_DIR = "language"
TEXT_ENCODER_FILE = "encoder.onnx"
TOKENIZER_FILE = "tokenizer.json"
#: The manifest ``language`` fields that a free-text bundle must have.
FREE_TEXT_FIELDS = ("encoder_file", "tokenizer_file", "max_tokens")

__all__ = [
    "FREE_TEXT_FIELDS",
    "LANGUAGE_DIR",
    "SCHEMA_VERSION",
    "TEXT_ENCODER_FILE",
    "TOKENIZER_FILE",
    "BundleError",
    "Manifest",
    "load_language_table",
    "load_text_encoder",
    "read_manifest",
    "write_manifest",
]


class BundleError(ValueError):
    """A bundle directory is missing, incomplete or from an incompatible version."""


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
        return [d for d in range(self.action_dim) if d not in set(self.spectral_dims)]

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
                ObservationField(k, tuple(int(x) for x in obs["shapes"][k]), str(obs["dtypes"][k]))
                for k in obs["keys"]
            ]
            m = Manifest(
                method=str(d["method"]),
                chunk=int(d["chunk"]),
                split=None if d.get("split") is None else int(d["split"]),
                action_dim=int(d["action_dim"]),
                spectral_dims=[int(x) for x in d["spectral_dims"]],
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
        if self.chunk < 1:
            raise BundleError(f"{where}: chunk must be >= 1")
        if self.split is not None and not 0 < self.split < self.chunk:
            raise BundleError(f"{where}: split {self.split} not in (0, chunk={self.chunk})")
        if any(not 0 <= d < self.action_dim for d in self.spectral_dims):
            raise BundleError(
                f"{where}: spectral_dims {self.spectral_dims} out of range for action_dim {self.action_dim}"
            )
        if not self.graphs:
            raise BundleError(f"{where}: no graphs listed")
        if self.free_text:
            for key in FREE_TEXT_FIELDS:
                if key not in self.language:
                    raise BundleError(f"{where}: language.free_text is set but language.{key} is missing")
            for key in ("encoder_file", "tokenizer_file"):
                name = self.language[key]
                if (
                    not isinstance(name, str)
                    or not name
                    or Path(name).is_absolute()
                    or ".." in Path(name).parts
                ):
                    raise BundleError(
                        f"{where}: language.{key} must be a path inside the bundle, got {name!r}"
                    )
            n = self.language["max_tokens"]
            if isinstance(n, bool) or not isinstance(n, int) or n < 1:
                raise BundleError(f"{where}: language.max_tokens must be an integer >= 1, got {n!r}")

    # -- decoding -------------------------------------------------------------------------
    def decode(self, coeff_low: np.ndarray, coeff_high: np.ndarray | None, gripper: np.ndarray) -> np.ndarray:
        """Normalized stage outputs -> physical action chunk(s) ``(B, K, A)``.

        ``coeff_high=None`` gives the *coarse* chunk: high band zero in normalized space is
        its training mean, so the coarse chunk is the low-stage motion plus the mean fine
        correction, not an arbitrary zero.
        """
        n = self.normalization
        mean = np.asarray(n["coeff_mean"], dtype=np.float32)
        std = np.asarray(n["coeff_std"], dtype=np.float32)
        coeffs = merge_coefficients(coeff_low, coeff_high, self.chunk)
        coeffs = coeffs * std + mean
        b = coeffs.shape[0]
        out = np.empty((b, self.chunk, self.action_dim), dtype=np.float32)
        out[..., self.spectral_dims] = idct(coeffs.astype(np.float32))
        g = self.gripper_dims
        if g:
            gm = np.asarray(n["gripper_mean"], dtype=np.float32)
            gs = np.asarray(n["gripper_std"], dtype=np.float32)
            out[..., g] = gripper * gs + gm
        return out


def read_manifest(bundle_dir: str | os.PathLike[str]) -> Manifest:
    """Read and validate ``<bundle>/manifest.json``; checks the graph files exist."""
    root = Path(bundle_dir)
    path = root / MANIFEST
    if not root.is_dir():
        raise BundleError(f"{root}: not a bundle directory")
    if not path.exists():
        raise BundleError(f"{root}: no {MANIFEST} (is this a bundle written by csp-export?)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BundleError(f"{path}: invalid JSON ({exc})") from None
    m = Manifest.from_json(data, str(path))
    for role, name in m.graphs.items():
        if not (root / name).is_file():
            raise BundleError(f"{root}: graph {role!r} file {name!r} is missing")
    if m.free_text:
        for key in ("encoder_file", "tokenizer_file"):
            if not (root / m.language[key]).is_file():
                raise BundleError(f"{root}: language.{key} {m.language[key]!r} is missing")
    return m


def load_language_table(bundle_dir: str | os.PathLike[str], manifest: Manifest) -> np.ndarray:
    """The ``(L, D)`` instruction embeddings, row-aligned with ``manifest.instructions``."""
    path = Path(bundle_dir) / manifest.language.get("file", LANGUAGE_FILE)
    if not path.exists():
        raise BundleError(f"{path}: language table missing")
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

    root = Path(bundle_dir)
    lang = manifest.language
    return TextEncoder(
        root / lang["encoder_file"],
        root / lang["tokenizer_file"],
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
