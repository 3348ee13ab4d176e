"""Building blocks: GPT-style causal trunk, perception encoders, and one prediction stage.

A *stage* is one trunk reading a token sequence

    [lang]? [state]? [image_1 .. image_n] [cond_1 .. cond_m] [query_1 .. query_{R-1}]

and predicting ``R`` rows (coefficients or time steps). As in a GPT, the output at position
``p`` predicts the next item: row 0 is read at the last context token and row ``r`` at query
``r``, so a sequence of ``n_ctx + R - 1`` tokens predicts ``R`` rows and causal attention
orders the rows (row ``r`` sees rows ``< r``). For the paper configuration (block size 65)
this fits exactly: a single-trunk K=64 chunk with language and state tokens is 2 + 63 = 65
tokens, and the CSP high stage (language, state, the ``split`` predicted low rows as
condition tokens, then ``K - split - 1`` queries) is the same length.

Each stage has its own encoders so that a stop-gradient between stages really cuts every
path: nothing of the first stage is reachable from the second stage's loss.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "IMAGE_ENCODERS",
    "CNNEncoder",
    "CausalSelfAttention",
    "SpatialSoftmaxEncoder",
    "Stage",
    "Trunk",
    "image_encoder",
    "sequence_length",
]

#: ``gap``: the first encoder (global average pooling, one token; kept so its checkpoints
#: load). ``spatial_softmax``: keypoints, what a policy that must find a hole needs.
IMAGE_ENCODERS = ("spatial_softmax", "gap")


class CausalSelfAttention(nn.Module):
    def __init__(self, hidden: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(hidden, 3 * hidden)
        self.proj = nn.Linear(hidden, hidden)
        self.dropout = dropout
        self.resid_drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, c = x.shape
        q, k, v = self.qkv(x).split(c, dim=2)
        q = q.view(b, t, self.heads, c // self.heads).transpose(1, 2)
        k = k.view(b, t, self.heads, c // self.heads).transpose(1, 2)
        v = v.view(b, t, self.heads, c // self.heads).transpose(1, 2)
        y = F.scaled_dot_product_attention(
            q, k, v, is_causal=True, dropout_p=self.dropout if self.training else 0.0
        )
        y = y.transpose(1, 2).reshape(b, t, c)
        return self.resid_drop(self.proj(y))


class Block(nn.Module):
    """Pre-LayerNorm transformer block (as in nanoGPT / minGPT)."""

    def __init__(self, hidden: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(hidden)
        self.attn = CausalSelfAttention(hidden, heads, dropout)
        self.ln2 = nn.LayerNorm(hidden)
        self.mlp = nn.Sequential(
            nn.Linear(hidden, 4 * hidden), nn.GELU(), nn.Linear(4 * hidden, hidden), nn.Dropout(dropout)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class Trunk(nn.Module):
    """Learned positions + causal blocks + final LayerNorm."""

    def __init__(self, hidden: int, layers: int, heads: int, block_size: int, dropout: float) -> None:
        super().__init__()
        self.block_size = block_size
        self.pos = nn.Parameter(torch.zeros(1, block_size, hidden))
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(Block(hidden, heads, dropout) for _ in range(layers))
        self.ln = nn.LayerNorm(hidden)
        nn.init.normal_(self.pos, std=0.02)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        t = tokens.shape[1]
        x = self.drop(tokens + self.pos[:, :t])
        for blk in self.blocks:
            x = blk(x)
        return self.ln(x)


class CNNEncoder(nn.Module):
    """A small conv net: uint8 ``(B, H, W, 3)`` image -> one ``(B, 1, hidden)`` token.

    Strided convs and global average pooling keep it resolution-agnostic and cheap on a
    CPU; the uint8 -> float conversion is inside so the exported graph takes raw images.
    """

    def __init__(self, channels: list[int], hidden: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for i, c in enumerate(channels):
            layers += [
                nn.Conv2d(c_in, c, 5 if i == 0 else 3, stride=2, padding=2 if i == 0 else 1),
                nn.ReLU(),
            ]
            c_in = c
        self.convs = nn.Sequential(*layers)
        self.out = nn.Linear(c_in, hidden)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = image.permute(0, 3, 1, 2).to(torch.float32) / 255.0 - 0.5
        return self.out(self.convs(x).mean(dim=(2, 3)))[:, None]  # (B, 1, hidden): one token


class SpatialSoftmaxEncoder(nn.Module):
    """uint8 ``(B, H, W, 3)`` image -> ``tokens`` trunk tokens through spatial-softmax keypoints.

    The perception encoder of robomimic and Diffusion Policy, sized for a CPU: a conv stack
    (5x5 then 3x3 convs, GroupNorm + ReLU; the first two halve the resolution), a 1x1 conv
    to ``keypoints`` heat maps, a spatial softmax per map, and its expected ``(x, y)`` in
    [-1, 1]. Global average pooling (the ``gap`` encoder) keeps *what* is in the image and
    throws away *where*; a peg-in-hole policy needs where, to a fraction of a pixel, and the
    soft argmax gives exactly that. The keypoints then go through an MLP to ``tokens``
    tokens of width ``hidden``.

    Normalization is inside (uint8 in, ``x / 255`` centred), so the exported graph takes raw
    camera frames. Resolution-agnostic: the coordinate grid is built for the input's size.
    """

    def __init__(self, channels: list[int], hidden: int, *, keypoints: int, tokens: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for i, c in enumerate(channels):
            k, stride = (5, 2) if i == 0 else (3, 2 if i == 1 else 1)
            layers += [nn.Conv2d(c_in, c, k, stride=stride, padding=k // 2), nn.GroupNorm(_groups(c), c)]
            layers.append(nn.ReLU())
            c_in = c
        self.convs = nn.Sequential(*layers)
        self.heat = nn.Conv2d(c_in, keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.keypoints, self.tokens, self.hidden = keypoints, tokens, hidden
        self.out = nn.Sequential(
            nn.Linear(2 * keypoints, hidden), nn.GELU(), nn.Linear(hidden, tokens * hidden)
        )

    def keypoint_xy(self, image: torch.Tensor) -> torch.Tensor:
        """``(B, keypoints, 2)`` expected coordinates in [-1, 1] (x right, y down)."""
        x = image.permute(0, 3, 1, 2).to(torch.float32) * (1.0 / 255.0) - 0.5
        h = self.heat(self.convs(x))
        b, k, hh, ww = h.shape
        attn = torch.softmax(h.reshape(b, k, hh * ww) / self.log_temperature.exp(), dim=-1)
        ys = torch.linspace(-1.0, 1.0, hh, device=h.device, dtype=h.dtype)
        xs = torch.linspace(-1.0, 1.0, ww, device=h.device, dtype=h.dtype)
        grid = torch.stack(
            [xs.repeat(hh), ys.repeat_interleave(ww)], dim=-1
        )  # (hh * ww, 2), row-major like the flattened maps
        return attn @ grid

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """``(B, tokens, hidden)``."""
        kp = self.keypoint_xy(image)
        return self.out(kp.flatten(1)).view(kp.shape[0], self.tokens, self.hidden)


def _groups(c: int) -> int:
    for g in (8, 4, 2):
        if c % g == 0:
            return g
    return 1


def image_encoder(
    kind: str, channels: list[int], hidden: int, *, keypoints: int = 32, tokens: int = 1
) -> nn.Module:
    """One camera's encoder: module returning ``(B, tokens, hidden)``."""
    if kind == "gap":
        if tokens != 1:
            raise ValueError("the gap image encoder gives one token per camera (image_tokens 1)")
        return CNNEncoder(channels, hidden)
    if kind == "spatial_softmax":
        return SpatialSoftmaxEncoder(channels, hidden, keypoints=keypoints, tokens=tokens)
    raise ValueError(f"unknown image encoder {kind!r} (choose from {', '.join(IMAGE_ENCODERS)})")


def sequence_length(n_ctx: int, n_cond: int, n_rows: int) -> int:
    return n_ctx + n_cond + n_rows - 1


class Stage(nn.Module):
    """One trunk predicting ``rows x row_dim`` (+ optionally a time-domain gripper chunk).

    ``state`` is the *normalised* state vector, ``images`` raw uint8, ``lang`` the language
    vector, ``cond`` ``(B, n_cond, cond_dim)`` rows of the other stage (already detached).
    """

    def __init__(
        self,
        *,
        hidden: int,
        layers: int,
        heads: int,
        block_size: int,
        dropout: float,
        state_dim: int,
        n_images: int,
        cnn_channels: list[int],
        image_encoder_kind: str = "gap",
        keypoints: int = 32,
        image_tokens: int = 1,
        lang_dim: int | None,
        n_cond: int,
        cond_dim: int,
        rows: int,
        row_dim: int,
        gripper_out: tuple[int, int] | None,
        name: str,
    ) -> None:
        super().__init__()
        self.rows, self.row_dim, self.n_cond = rows, row_dim, n_cond
        self.gripper_out = gripper_out
        self.state_proj = (
            nn.Sequential(nn.Linear(state_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden))
            if state_dim
            else None
        )
        self.lang_proj = nn.Linear(lang_dim, hidden) if lang_dim else None
        self.cnns = nn.ModuleList(
            image_encoder(image_encoder_kind, cnn_channels, hidden, keypoints=keypoints, tokens=image_tokens)
            for _ in range(n_images)
        )
        self.cond_proj = nn.Linear(cond_dim, hidden) if n_cond else None
        self.cond_index = nn.Parameter(torch.zeros(1, n_cond, hidden)) if n_cond else None
        self.n_ctx = (
            int(self.state_proj is not None) + int(self.lang_proj is not None) + n_images * image_tokens
        )
        if self.n_ctx == 0:
            raise ValueError(f"stage {name!r} has no inputs (no state, image or language)")
        self.queries = nn.Parameter(torch.zeros(1, rows - 1, hidden)) if rows > 1 else None
        need = sequence_length(self.n_ctx, n_cond, rows)
        if need > block_size:
            raise ValueError(
                f"stage {name!r} needs {need} tokens ({self.n_ctx} context + {n_cond} condition"
                f" + {rows - 1} query) but block_size is {block_size};"
                " use a config with a larger block_size or a shorter chunk"
            )
        self.trunk = Trunk(hidden, layers, heads, block_size, dropout)
        self.head = nn.Linear(hidden, row_dim)
        self.gripper_head = nn.Linear(hidden, gripper_out[0] * gripper_out[1]) if gripper_out else None
        for p in (self.cond_index, self.queries):
            if p is not None:
                nn.init.normal_(p, std=0.02)
        self.apply(_init_linear)

    def forward(
        self,
        state: torch.Tensor,
        images: list[torch.Tensor],
        lang: torch.Tensor | None,
        cond: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        tokens: list[torch.Tensor] = []
        if self.lang_proj is not None:
            assert lang is not None
            tokens.append(self.lang_proj(lang)[:, None])
        if self.state_proj is not None:
            tokens.append(self.state_proj(state)[:, None])
        for cnn, img in zip(self.cnns, images, strict=True):
            tokens.append(cnn(img))
        b = tokens[0].shape[0]
        if self.cond_proj is not None:
            assert cond is not None and self.cond_index is not None
            tokens.append(self.cond_proj(cond) + self.cond_index)
        if self.queries is not None:
            tokens.append(self.queries.expand(b, -1, -1))
        x = self.trunk(torch.cat(tokens, dim=1))
        start = self.n_ctx + self.n_cond - 1
        out = self.head(x[:, start : start + self.rows])
        grip = None
        if self.gripper_head is not None and self.gripper_out is not None:
            grip = self.gripper_head(x[:, -1]).view(b, *self.gripper_out)
        return out, grip


def _init_linear(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)


def count_parameters(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def cosine_lr(step: int, base: float, warmup: int, total: int, floor: float = 0.1) -> float:
    """Linear warm-up, then cosine decay to ``floor * base`` (stateless: resumable by step)."""
    if step < warmup:
        return base * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return base * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress)))
