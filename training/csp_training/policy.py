"""The policy module for every method: normalisation, language, stages, decoding, loss.

Normalisation statistics and the language table are buffers (or, for the learned
fallback, an embedding) of the module, so weights, statistics and the exported graphs
can never disagree. The inverse DCT used inside the fused graph is a fixed basis buffer
built from :func:`csp_core.spectral.dct_basis` (the torch twin the training side needs);
training targets themselves come from the numpy DCT in :mod:`csp_training.normalization`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from csp_core.contract import ObservationField
from csp_core.spectral import dct_basis
from csp_training.config import TrainConfig
from csp_training.language import LEARNED
from csp_training.methods import MethodSpec, get_method
from csp_training.model import Stage
from csp_training.normalization import Normalization

__all__ = ["Policy", "PolicyMeta", "dct_basis_torch"]


def dct_basis_torch(k: int) -> torch.Tensor:
    """The shared orthonormal DCT-II matrix as a float32 tensor (rows are frequencies)."""
    return torch.from_numpy(np.array(dct_basis(k, np.float32)))


@dataclass
class PolicyMeta:
    """What the module's shape depends on (besides the config); stored in checkpoints."""

    method: str
    chunk: int
    split: int | None
    action_dim: int
    spectral_dims: list[int]
    obs_keys: list[ObservationField]
    instructions: list[str]
    lang_encoder: str
    lang_dim: int
    second_stage_lang: bool
    control_hz: float = 20.0

    @property
    def gripper_dims(self) -> list[int]:
        return [d for d in range(self.action_dim) if d not in set(self.spectral_dims)]

    @property
    def state_keys(self) -> list[ObservationField]:
        return [o for o in self.obs_keys if not o.is_image]

    @property
    def image_keys(self) -> list[ObservationField]:
        return [o for o in self.obs_keys if o.is_image]

    @property
    def state_dim(self) -> int:
        return sum(o.size for o in self.state_keys)

    @property
    def spec(self) -> MethodSpec:
        return get_method(self.method)

    def to_json(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "chunk": self.chunk,
            "split": self.split,
            "action_dim": self.action_dim,
            "spectral_dims": list(self.spectral_dims),
            "obs_keys": [o.to_json() for o in self.obs_keys],
            "instructions": list(self.instructions),
            "lang_encoder": self.lang_encoder,
            "lang_dim": self.lang_dim,
            "second_stage_lang": self.second_stage_lang,
            "control_hz": self.control_hz,
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> PolicyMeta:
        return PolicyMeta(
            method=str(d["method"]),
            chunk=int(d["chunk"]),
            split=None if d["split"] is None else int(d["split"]),
            action_dim=int(d["action_dim"]),
            spectral_dims=[int(x) for x in d["spectral_dims"]],
            obs_keys=[ObservationField.from_json(o) for o in d["obs_keys"]],
            instructions=[str(x) for x in d["instructions"]],
            lang_encoder=str(d["lang_encoder"]),
            lang_dim=int(d["lang_dim"]),
            second_stage_lang=bool(d["second_stage_lang"]),
            control_hz=float(d.get("control_hz", 20.0)),
        )

    def validate(self) -> None:
        spec = self.spec
        k, a = self.chunk, self.action_dim
        if k < 2:
            raise ValueError(f"chunk length must be >= 2, got {k}")
        if any(not 0 <= d < a for d in self.spectral_dims) or len(set(self.spectral_dims)) != len(
            self.spectral_dims
        ):
            raise ValueError(f"spectral dims {self.spectral_dims} invalid for {a}-D actions")
        if spec.spectral:
            if not self.spectral_dims:
                raise ValueError(f"method {self.method!r} needs at least one spectral dim")
            if self.split is None or not 0 < self.split < k:
                raise ValueError(f"split must satisfy 0 < split < K={k}, got {self.split}")


def _buf(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float32))


class Policy(nn.Module):
    """All methods behind one interface.

    ``forward(state, images, lang)`` returns the *normalised* predictions
    (``coeff_low``, ``coeff_high``, ``gripper`` for spectral methods, ``time`` for
    ``time_chunk``); :meth:`to_actions` turns them into physical ``(B, K, A)`` actions.
    """

    def __init__(
        self,
        meta: PolicyMeta,
        cfg: TrainConfig,
        norm: Normalization,
        lang_table: np.ndarray | None = None,
    ) -> None:
        super().__init__()
        meta.validate()
        self.meta, self.cfg = meta, cfg
        spec = self.spec = meta.spec
        k, s, g = meta.chunk, len(meta.spectral_dims), len(meta.gripper_dims)
        self.register_buffer("state_mean", _buf(norm.state_mean))
        self.register_buffer("state_std", _buf(norm.state_std))
        self.register_buffer("action_mean", _buf(norm.action_mean))
        self.register_buffer("action_std", _buf(norm.action_std))
        self.register_buffer("coeff_mean", _buf(norm.coeff_mean).reshape(k, s))
        self.register_buffer("coeff_std", _buf(norm.coeff_std).reshape(k, s))
        self.register_buffer("gripper_mean", _buf(norm.gripper_mean))
        self.register_buffer("gripper_std", _buf(norm.gripper_std))
        self.register_buffer("idct_basis", dct_basis_torch(k).T.contiguous())  # a = F^T c
        order = list(meta.spectral_dims) + meta.gripper_dims
        self.register_buffer("action_order", torch.tensor([order.index(d) for d in range(meta.action_dim)]))
        n_lang = len(meta.instructions)
        if meta.lang_encoder == LEARNED:
            self.lang_embed: nn.Embedding | None = nn.Embedding(n_lang, meta.lang_dim)
            nn.init.normal_(self.lang_embed.weight, std=1.0)
            self.register_buffer("lang_fixed", torch.zeros(0, meta.lang_dim))
        else:
            if lang_table is None or lang_table.shape != (n_lang, meta.lang_dim):
                raise ValueError(f"a frozen language encoder needs an ({n_lang}, {meta.lang_dim}) table")
            self.lang_embed = None
            self.register_buffer("lang_fixed", _buf(lang_table))

        common = dict(
            hidden=cfg.hidden,
            layers=cfg.layers,
            heads=cfg.heads,
            block_size=cfg.block_size,
            dropout=cfg.dropout,
            state_dim=meta.state_dim,
            n_images=len(meta.image_keys),
            cnn_channels=cfg.cnn_channels,
            image_encoder_kind=cfg.image_encoder,
            keypoints=cfg.keypoints,
            image_tokens=cfg.image_tokens,
        )
        ld = meta.lang_dim
        grip = (k, g) if g else None
        if not spec.spectral:
            self.first = Stage(
                **common,
                lang_dim=ld,
                n_cond=0,
                cond_dim=0,
                rows=k,
                row_dim=meta.action_dim,
                gripper_out=None,
                name="time",
            )
            self.second: Stage | None = None
        elif not spec.two_stage:
            self.first = Stage(
                **common, lang_dim=ld, n_cond=0, cond_dim=0, rows=k, row_dim=s, gripper_out=grip, name="all"
            )
            self.second = None
        else:
            assert meta.split is not None
            n_low, n_high = meta.split, k - meta.split
            first_rows, second_rows = (n_low, n_high) if spec.first_band == "low" else (n_high, n_low)
            self.first = Stage(
                **common,
                lang_dim=ld if spec.lang_first else None,
                n_cond=0,
                cond_dim=0,
                rows=first_rows,
                row_dim=s,
                gripper_out=grip if spec.first_band == "low" else None,
                name=spec.first_band,
            )
            self.second = Stage(
                **common,
                lang_dim=ld if meta.second_stage_lang else None,
                n_cond=first_rows if spec.conditioned else 0,
                cond_dim=s,
                rows=second_rows,
                row_dim=s,
                gripper_out=grip if spec.first_band == "high" else None,
                name="high" if spec.first_band == "low" else "low",
            )

    # -- inputs ---------------------------------------------------------------------------
    def language(self, lang_id: torch.Tensor) -> torch.Tensor:
        """Instruction ids ``(B,)`` -> language vectors ``(B, D)``."""
        if self.lang_embed is not None:
            return self.lang_embed(lang_id)
        return self.lang_fixed[lang_id]

    def language_table(self) -> np.ndarray:
        """The ``(L, D)`` table of the known instructions, as shipped in a bundle."""
        w = self.lang_embed.weight if self.lang_embed is not None else self.lang_fixed
        return w.detach().cpu().numpy().astype(np.float32)

    def normalize_state(self, state: torch.Tensor) -> torch.Tensor:
        return (state - self.state_mean) / self.state_std

    # -- stages ---------------------------------------------------------------------------
    def first_stage(
        self, state_n: torch.Tensor, images: list[torch.Tensor], lang: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        return self.first(state_n, images, lang)

    def second_stage(
        self, state_n: torch.Tensor, images: list[torch.Tensor], lang: torch.Tensor, first_rows: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        assert self.second is not None
        # sg(.): the second trunk's loss must not shape anything the first trunk uses, neither
        # its prediction nor a learned language embedding the two trunks share
        cond = first_rows.detach() if self.spec.conditioned else None
        if self.spec.lang_first:
            lang = lang.detach()
        return self.second(state_n, images, lang, cond)

    def forward(
        self, state: torch.Tensor, images: list[torch.Tensor], lang: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        s = self.normalize_state(state)
        spec = self.spec
        first, grip = self.first_stage(s, images, lang)
        if not spec.spectral:
            return {"time": first}
        if not spec.two_stage:
            split = self.meta.split
            out = {"coeff_low": first[:, :split], "coeff_high": first[:, split:]}
        else:
            second, grip2 = self.second_stage(s, images, lang, first)
            grip = grip if grip is not None else grip2
            low, high = (first, second) if spec.first_band == "low" else (second, first)
            out = {"coeff_low": low, "coeff_high": high}
        if grip is not None:
            out["gripper"] = grip
        return out

    # -- decoding -------------------------------------------------------------------------
    def to_actions(self, out: dict[str, torch.Tensor]) -> torch.Tensor:
        """Normalised predictions -> physical action chunk ``(B, K, A)`` (de-norm + iDCT)."""
        if "time" in out:
            return out["time"] * self.action_std + self.action_mean
        coeffs = torch.cat([out["coeff_low"], out["coeff_high"]], dim=1) * self.coeff_std + self.coeff_mean
        parts = [torch.matmul(self.idct_basis, coeffs)]
        if "gripper" in out:
            parts.append(out["gripper"] * self.gripper_std + self.gripper_mean)
        return torch.index_select(torch.cat(parts, dim=-1), -1, self.action_order)

    # -- loss -----------------------------------------------------------------------------
    def loss(
        self, out: dict[str, torch.Tensor], targets: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Weighted MSE on the low band, the high band and the gripper.

        Band terms are summed over their coefficients and divided by K, so with all weights
        at 1 the total is the per-element MSE over the whole chunk, i.e. (by Parseval) the
        time-domain MSE in normalised units: the paper's loss up to a constant.
        """
        cfg = self.cfg
        if "time" in out:
            t = ((out["time"] - targets["time"]) ** 2).mean()
            return t, {"time": t.detach()}
        k = self.meta.chunk
        split = out["coeff_low"].shape[1]
        tgt = targets["coeff"]
        low = ((out["coeff_low"] - tgt[:, :split]) ** 2).sum(dim=1).mean() / k
        high = ((out["coeff_high"] - tgt[:, split:]) ** 2).sum(dim=1).mean() / k
        total = cfg.w_low * low + cfg.w_high * high
        parts = {"low": low.detach(), "high": high.detach()}
        if "gripper" in out:
            grip = ((out["gripper"] - targets["gripper"]) ** 2).mean()
            total = total + cfg.w_gripper * grip
            parts["gripper"] = grip.detach()
        return total, parts

    def stage_parameters(self, which: str) -> list[nn.Parameter]:
        """Parameters of the trunk that predicts band ``which`` ("low"/"high")."""
        if not self.spec.two_stage:
            raise ValueError(f"method {self.meta.method!r} has one trunk")
        first = self.spec.first_band == which
        mod = self.first if first else self.second
        assert mod is not None
        return list(mod.parameters())
