"""Checkpoints: everything export and resume need, with no pickle anywhere.

A checkpoint is a directory::

    checkpoint.json      format/version, method meta, config, normalisation, language,
                         step, seed, data provenance, last losses (written last: the commit)
    model.safetensors    the policy's state dict (weights and statistics buffers)
    optimizer.safetensors AdamW moments + the torch RNG state, for an exact ``--resume``

``checkpoint.json`` is replaced atomically after the tensors are in place, so a run killed
mid-save leaves the previous checkpoint readable.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from csp_training.config import ConfigError, TrainConfig
from csp_training.normalization import Normalization
from csp_training.policy import Policy, PolicyMeta

FORMAT = "csp-checkpoint"
VERSION = 1
META_FILE = "checkpoint.json"
WEIGHTS_FILE = "model.safetensors"
OPTIM_FILE = "optimizer.safetensors"

__all__ = [
    "VERSION",
    "Checkpoint",
    "CheckpointError",
    "checkpoint_dir",
    "load_policy",
    "load_training_state",
    "read_checkpoint",
    "save_checkpoint",
]


class CheckpointError(ValueError):
    """A checkpoint is missing, incomplete, or from another version or method."""


@dataclass
class Checkpoint:
    path: Path
    meta: PolicyMeta
    cfg: TrainConfig
    norm: Normalization
    step: int
    seed: int
    info: dict[str, Any] = field(default_factory=dict)


def checkpoint_dir(path: str | os.PathLike[str]) -> Path:
    """Accept the directory or its ``checkpoint.json``."""
    p = Path(path)
    return p.parent if p.name == META_FILE else p


def _atomic_save(tensors: dict[str, torch.Tensor], path: Path) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp))
    os.replace(tmp, path)


def save_checkpoint(
    out: str | os.PathLike[str],
    policy: Policy,
    optimizer: torch.optim.Optimizer | None,
    *,
    step: int,
    seed: int,
    norm: Normalization,
    info: dict[str, Any],
) -> Path:
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    _atomic_save(dict(policy.state_dict()), root / WEIGHTS_FILE)
    groups: list[dict[str, Any]] = []
    if optimizer is not None:
        sd = optimizer.state_dict()
        tensors: dict[str, torch.Tensor] = {"__rng__": torch.get_rng_state()}
        for idx, state in sd["state"].items():
            for name, value in state.items():
                tensors[f"state.{idx}.{name}"] = torch.as_tensor(value)
        groups = sd["param_groups"]
        _atomic_save(tensors, root / OPTIM_FILE)
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "meta": policy.meta.to_json(),
        "config": policy.cfg.to_json(),
        "normalization": norm.to_json(),
        "step": step,
        "seed": seed,
        "optimizer_param_groups": groups,
        "info": info,
    }
    tmp = root / f".{META_FILE}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, root / META_FILE)
    return root


def read_checkpoint(path: str | os.PathLike[str]) -> Checkpoint:
    """Read and check ``checkpoint.json`` (no tensors)."""
    root = checkpoint_dir(path)
    meta_path = root / META_FILE
    if not meta_path.exists():
        raise CheckpointError(f"{root}: no {META_FILE} (not a csp-train checkpoint)")
    try:
        doc = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{meta_path}: invalid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(f"{meta_path}: not a csp-train checkpoint (format {doc.get('format')!r})")
    if doc.get("version") != VERSION:
        raise CheckpointError(
            f"{meta_path}: checkpoint version {doc.get('version')} is not supported"
            f" (this build reads {VERSION})"
        )
    try:
        meta = PolicyMeta.from_json(doc["meta"])
        # written before the camera keys existed: those runs used the one-token "gap" encoder
        config = {"image_encoder": "gap", **doc["config"]}
        cfg = TrainConfig.from_json(config, str(meta_path))
        norm = Normalization.from_json(doc["normalization"])
        meta.validate()
    except KeyError as exc:
        raise CheckpointError(f"{meta_path}: missing field {exc.args[0]!r}") from None
    except (ConfigError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{meta_path}: malformed ({exc})") from None
    if not (root / WEIGHTS_FILE).exists():
        raise CheckpointError(f"{root}: {WEIGHTS_FILE} is missing")
    return Checkpoint(
        root, meta, cfg, norm, int(doc.get("step", 0)), int(doc.get("seed", 0)), dict(doc.get("info", {}))
    )


def load_policy(
    path: str | os.PathLike[str], *, expect_method: str | None = None
) -> tuple[Policy, Checkpoint]:
    """Rebuild the policy from a checkpoint and load its weights (strict)."""
    ck = read_checkpoint(path)
    if expect_method is not None and ck.meta.method != expect_method:
        raise CheckpointError(
            f"{ck.path}: checkpoint was trained with method {ck.meta.method!r}, not {expect_method!r}"
        )
    table = None
    if ck.meta.lang_encoder != "learned":
        table = np.zeros((len(ck.meta.instructions), ck.meta.lang_dim), np.float32)
    try:
        policy = Policy(ck.meta, ck.cfg, ck.norm, table)
    except ValueError as exc:
        raise CheckpointError(f"{ck.path}: cannot rebuild the policy ({exc})") from None
    try:
        weights = load_file(str(ck.path / WEIGHTS_FILE))
    except Exception as exc:
        raise CheckpointError(f"{ck.path / WEIGHTS_FILE}: unreadable ({exc})") from None
    own = policy.state_dict()
    missing = sorted(set(own) - set(weights))
    unexpected = sorted(set(weights) - set(own))
    bad_shape = sorted(k for k in set(own) & set(weights) if own[k].shape != weights[k].shape)
    if missing or unexpected or bad_shape:
        detail = "; ".join(
            f"{what}: {', '.join(keys[:3])}{' ...' if len(keys) > 3 else ''}"
            for what, keys in (("missing", missing), ("unexpected", unexpected), ("wrong shape", bad_shape))
            if keys
        )
        raise CheckpointError(
            f"{ck.path / WEIGHTS_FILE}: weights do not match method {ck.meta.method!r} with config"
            f" {ck.cfg.name!r} ({detail})"
        )
    policy.load_state_dict(weights, strict=True)
    return policy, ck


def load_training_state(ck: Checkpoint, optimizer: torch.optim.Optimizer) -> None:
    """Restore AdamW moments and the RNG state saved by :func:`save_checkpoint`."""
    path = ck.path / OPTIM_FILE
    if not path.exists():
        raise CheckpointError(f"{ck.path}: {OPTIM_FILE} is missing (cannot resume)")
    doc = json.loads((ck.path / META_FILE).read_text())
    tensors = load_file(str(path))
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key == "__rng__":
            continue
        _, idx, name = key.split(".", 2)
        state.setdefault(int(idx), {})[name] = value
    try:
        optimizer.load_state_dict({"state": state, "param_groups": doc["optimizer_param_groups"]})
    except (ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: optimizer state does not match the model ({exc})") from None
    if "__rng__" in tensors:
        torch.set_rng_state(tensors["__rng__"])
