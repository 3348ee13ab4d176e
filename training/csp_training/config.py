"""Training configuration: named presets (``tiny``, ``small``, ``paper``, ...) or a JSON file.

``table_cpu_vision`` and ``paper_vision`` are the camera configs (CPU-sized and paper-sized):
spatial-softmax encoders, random-shift augmentation, loader workers.

A config is a flat JSON object of model and optimisation hyperparameters. Presets live in
``configs/<name>.json`` next to this module so that a GPU host and this CPU read the same
numbers; ``--config path/to/file.json`` starts from ``small`` and overrides what the file
names, so a user's file only has to say what differs. Unknown keys are an error (a typo
silently ignored would train the wrong model).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
PRESETS = ("tiny", "small", "paper", "table_cpu", "table_cpu_vision", "paper_vision")

__all__ = ["CONFIG_DIR", "PRESETS", "ConfigError", "TrainConfig", "load_config"]


class ConfigError(ValueError):
    """A config file is missing, malformed or names unknown keys."""


@dataclass
class TrainConfig:
    """Everything that shapes the model and the optimisation, stored in every checkpoint."""

    name: str = "small"
    # model
    hidden: int = 128
    layers: int = 2  # per stage
    heads: int = 4
    block_size: int = 80  # positional capacity of each trunk (tokens)
    dropout: float = 0.0
    lang_dim: int = 32  # width of the learned per-instruction embedding (fallback encoder)
    cnn_channels: list[int] = field(default_factory=lambda: [16, 32, 64])
    # cameras (csp_training.model): encoder kind, its keypoints and tokens per camera; a
    # checkpoint written before these keys existed used "gap" (csp_training.checkpoint)
    image_encoder: str = "spatial_softmax"
    keypoints: int = 32
    image_tokens: int = 1
    # training-time augmentation: DrQ random shift by up to this many pixels (0 = off); never
    # in validation, evaluation or an exported graph
    aug_shift: int = 0
    # data loading (csp_training.data.step_loader): worker processes that gather and augment
    # image batches (0 = in the training process), batches each worker prepares ahead
    loader_workers: int = 1
    prefetch: int = 4
    # optimisation
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    steps: int = 3000
    grad_clip: float = 1.0
    # loss weights (low band, high band, gripper); the paper's loss has all three at 1
    w_low: float = 1.0
    w_high: float = 1.0
    w_gripper: float = 1.0
    # "dim": one scale per action dim shared by all frequencies (loss stays proportional to
    # time-domain MSE, as in the paper's Parseval argument); "coeff": one per coefficient
    coeff_norm: str = "dim"
    # language in the second trunk; None = the method's default (on for csp, see methods.py)
    second_stage_lang: bool | None = None
    # bookkeeping
    val_fraction: float = 0.1
    val_every: int = 500
    log_every: int = 50
    checkpoint_every: int = 1000

    def validate(self) -> None:
        if self.hidden % self.heads:
            raise ConfigError(
                f"config {self.name!r}: hidden {self.hidden} is not divisible by heads {self.heads}"
            )
        for key in ("hidden", "layers", "heads", "block_size", "batch_size", "steps", "lang_dim"):
            if getattr(self, key) < 1:
                raise ConfigError(f"config {self.name!r}: {key} must be >= 1")
        if self.image_encoder not in ("spatial_softmax", "gap"):
            raise ConfigError(
                f"config {self.name!r}: image_encoder must be 'spatial_softmax' or 'gap',"
                f" got {self.image_encoder!r}"
            )
        for key in ("keypoints", "image_tokens", "prefetch"):
            if getattr(self, key) < 1:
                raise ConfigError(f"config {self.name!r}: {key} must be >= 1")
        for key in ("aug_shift", "loader_workers"):
            if getattr(self, key) < 0:
                raise ConfigError(f"config {self.name!r}: {key} must be >= 0")
        if self.coeff_norm not in ("dim", "coeff"):
            raise ConfigError(
                f"config {self.name!r}: coeff_norm must be 'dim' or 'coeff', got {self.coeff_norm!r}"
            )
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"config {self.name!r}: val_fraction must be in [0, 1)")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"config {self.name!r}: dropout must be in [0, 1)")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_json(d: dict[str, Any], where: str = "config") -> TrainConfig:
        known = {f.name for f in fields(TrainConfig)}
        unknown = sorted(k for k in d if k not in known and not k.startswith("_"))
        if unknown:
            raise ConfigError(f"{where}: unknown config key(s) {', '.join(unknown)}")
        cfg = TrainConfig(**{k: v for k, v in d.items() if k in known})
        cfg.cnn_channels = [int(c) for c in cfg.cnn_channels]
        cfg.validate()
        return cfg


def _read(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: invalid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config must be a JSON object")
    return data


def load_config(name_or_path: str, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """A preset by name or a JSON file (layered over ``small``), then ``overrides``."""
    if name_or_path in PRESETS:
        data = _read(CONFIG_DIR / f"{name_or_path}.json")
        data["name"] = name_or_path
        where = name_or_path
    else:
        path = Path(name_or_path)
        if not path.exists():
            raise ConfigError(f"{path}: no such config file (presets: {', '.join(PRESETS)})")
        data = {**_read(CONFIG_DIR / "small.json"), **_read(path)}
        data.setdefault("name", path.stem)
        where = str(path)
    data.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return TrainConfig.from_json(data, where)
