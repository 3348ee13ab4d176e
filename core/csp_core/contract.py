"""The policy contract: what one observation field is, what a served policy is, its stages.

Every side of the system reads these types and no other: training when it writes a
bundle, the bundle reader, the server when it validates requests and answers ``GetSpec``,
the wire codec when it converts to and from ``csp.v1`` messages, and the robot client when
it builds observations. One type per idea means one rule per idea; before this module the
project had five observation-field types with two different ideas of what an image is.

Pure Python + numpy: the robot client imports this without torch, onnxruntime or protobuf.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "FIELD_DTYPES",
    "IMAGE_SUFFIX",
    "InstructionError",
    "InstructionTable",
    "ObservationField",
    "PolicySpec",
    "Stage",
]

#: The dtypes an observation field may have: float32 low-dim state, uint8 images.
FIELD_DTYPES = ("float32", "uint8")
#: Conventional suffix of camera keys in robomimic/LIBERO files (``agentview_image``).
IMAGE_SUFFIX = "_image"


class Stage(enum.IntEnum):
    """Which part of the two-stage policy produced a chunk; values are ``csp.v1.Stage``'s.

    COARSE is the low band alone (the high band at its training mean); FINAL is both bands.
    """

    UNSPECIFIED = 0
    COARSE = 1
    FINAL = 2


@dataclass(frozen=True)
class ObservationField:
    """One observation input of a policy.

    The one rule for images: a field is an image exactly when its dtype is ``uint8``, and a
    uint8 field must be ``(H, W, 3)`` RGB. Low-dim state is float32 of any shape.
    """

    key: str
    shape: tuple[int, ...]
    dtype: str = "float32"

    def __post_init__(self) -> None:
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        if not self.key:
            raise ValueError("observation field key must not be empty")
        if self.dtype not in FIELD_DTYPES:
            raise ValueError(f"observation {self.key!r}: dtype {self.dtype!r} is not one of {FIELD_DTYPES}")
        if any(s < 0 for s in self.shape):
            raise ValueError(f"observation {self.key!r}: negative dimension in {list(self.shape)}")
        if self.dtype == "uint8" and (len(self.shape) != 3 or self.shape[2] != 3):
            raise ValueError(
                f"observation {self.key!r}: uint8 fields are (H, W, 3) RGB images,"
                f" got shape {list(self.shape)}"
            )

    @property
    def is_image(self) -> bool:
        return self.dtype == "uint8"

    @property
    def size(self) -> int:
        """Number of elements (a low-dim field's width in the flattened state vector)."""
        return math.prod(self.shape)

    @property
    def np_dtype(self) -> np.dtype:
        return np.dtype(self.dtype)

    def to_json(self) -> dict[str, Any]:
        return {"key": self.key, "shape": list(self.shape), "dtype": self.dtype}

    @staticmethod
    def from_json(d: dict[str, Any]) -> ObservationField:
        return ObservationField(str(d["key"]), tuple(int(x) for x in d["shape"]), str(d["dtype"]))


@dataclass(frozen=True)
class PolicySpec:
    """What a served policy is: chunking, action layout, observation fields, instructions.

    The server builds it from a bundle's manifest and sends it as ``csp.v1.PolicySpec``; the
    client receives it and builds every observation from it. Only the server chooses it.
    """

    chunk: int
    control_hz: float
    action_dim: int
    split: int = 0  # 0: the method has no coefficient split (time_chunk)
    spectral_dims: tuple[int, ...] = ()
    gripper_dims: tuple[int, ...] = ()
    observation: tuple[ObservationField, ...] = ()
    instructions: tuple[str, ...] = ()
    method: str = ""
    model_version: str = ""
    coarse_available: bool = False
    max_batch: int = 0
    action_names: tuple[str, ...] = ()
    free_text: bool = False  # instructions outside ``instructions`` are embedded, not refused

    def __post_init__(self) -> None:
        for name in ("spectral_dims", "gripper_dims", "observation", "instructions", "action_names"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.chunk < 1:
            raise ValueError(f"spec chunk must be >= 1, got {self.chunk}")
        if not (self.control_hz > 0 and math.isfinite(self.control_hz)):
            raise ValueError(f"spec control_hz must be a positive number, got {self.control_hz}")
        if self.action_dim < 1:
            raise ValueError(f"spec action_dim must be >= 1, got {self.action_dim}")
        if self.split and not 0 < self.split < self.chunk:
            raise ValueError(f"spec split {self.split} not in (0, chunk={self.chunk})")
        for d in (*self.spectral_dims, *self.gripper_dims):
            if not 0 <= d < self.action_dim:
                raise ValueError(f"spec dim {d} outside action_dim {self.action_dim}")
        keys = [f.key for f in self.observation]
        if len(set(keys)) != len(keys):
            raise ValueError(f"spec observation keys repeat: {keys}")

    @property
    def dt(self) -> float:
        return 1.0 / self.control_hz

    @property
    def dct_dims(self) -> tuple[int, ...]:
        """Dims that go through the DCT: the spec's, else all but the gripper dims."""
        if self.spectral_dims:
            return self.spectral_dims
        return tuple(d for d in range(self.action_dim) if d not in self.gripper_dims)

    @property
    def obs_keys(self) -> tuple[str, ...]:
        return tuple(f.key for f in self.observation)

    @property
    def state_fields(self) -> tuple[ObservationField, ...]:
        return tuple(f for f in self.observation if not f.is_image)

    @property
    def image_fields(self) -> tuple[ObservationField, ...]:
        return tuple(f for f in self.observation if f.is_image)

    @property
    def image_keys(self) -> tuple[str, ...]:
        return tuple(f.key for f in self.image_fields)

    def field(self, key: str) -> ObservationField:
        for f in self.observation:
            if f.key == key:
                return f
        raise KeyError(key)


class InstructionError(ValueError):
    """An instruction the policy does not know (or none where one is needed).

    ``field`` is always ``"instruction"`` so every transport names the same field; the
    server maps this to INVALID_ARGUMENT at its edge, ``csp-eval`` to a usage error.
    """

    field = "instruction"

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.detail = message

    def __str__(self) -> str:
        return self.detail


@dataclass
class InstructionTable:
    """Instruction text -> the policy's language embedding: the one lookup rule.

    Lookup is on a normalized form (case, surrounding and repeated whitespace, a trailing
    full stop), so ``"Press the C key."`` finds ``"press the C key"`` wherever a policy is
    run: the server, ``csp-eval`` and library users accept and refuse the same spellings.
    Results are cached per raw string (bounded) because robots send the same text each tick.

    A known instruction is always its table row. ``encoder`` (a bundle's sentence encoder,
    :class:`csp_core.text_encoder.TextEncoder`) embeds any other text; without one, unknown
    text is an :class:`InstructionError`, as for policies trained on learned embeddings,
    whose rows mean nothing outside the training set.
    """

    instructions: Sequence[str]
    table: np.ndarray
    encoder: Callable[[str], np.ndarray] | None = None
    _index: dict[str, int] = field(init=False, repr=False)
    _cache: dict[str, int] = field(init=False, repr=False)

    CACHE_SIZE = 4096

    def __post_init__(self) -> None:
        self.instructions = list(self.instructions)
        table = np.ascontiguousarray(self.table, dtype=np.float32)
        if table.ndim != 2 or table.shape[0] != len(self.instructions):
            raise ValueError(f"expected ({len(self.instructions)}, D) embeddings, got {table.shape}")
        table.setflags(write=False)
        self.table = table
        self._index = {}
        for i, text in enumerate(self.instructions):
            self._index.setdefault(self.normalize(text), i)
        self._cache = {}

    @property
    def free_text(self) -> bool:
        """Whether text outside :attr:`instructions` is accepted (the spec's ``free_text``)."""
        return self.encoder is not None

    @staticmethod
    def normalize(text: str) -> str:
        return " ".join(text.strip().rstrip(".").lower().split())

    def known(self, text: str) -> int | None:
        """Row of ``text`` when it is one of the table's instructions, else ``None``."""
        i = self._cache.get(text)
        if i is None:
            i = self._index.get(self.normalize(text))
            if i is not None and len(self._cache) < self.CACHE_SIZE:
                self._cache[text] = i
        return i

    def index(self, text: str | None) -> int:
        """Row of ``text``; ``None`` or ``""`` is allowed only when there is one instruction.

        Only table instructions have a row: free text is refused here even when an encoder
        is present (use :meth:`embed`).
        """
        if not text:
            if len(self.instructions) == 1:
                return 0
            raise InstructionError(
                f"required: this policy knows {len(self.instructions)} ({self.instructions})"
            )
        i = self.known(text)
        if i is None:
            shown = text if len(text) <= 200 else text[:200] + f"... ({len(text)} characters)"
            raise InstructionError(f"unknown instruction {shown!r}; this policy knows {self.instructions}")
        return i

    def embed(self, text: str | None) -> np.ndarray:
        """The ``(D,)`` embedding of one instruction (read-only: a table row or a cached vector)."""
        if text and self.encoder is not None:
            i = self.known(text)
            return self.table[i] if i is not None else self.encoder(text)
        return self.table[self.index(text)]

    def embed_batch(self, texts: str | Iterable[str | None] | None, batch: int) -> np.ndarray:
        """``(batch, D)`` embeddings: one text for every row, or one per row."""
        if texts is None or isinstance(texts, str):
            if self.encoder is not None and texts and self.known(texts) is None:
                return np.repeat(self.encoder(texts)[None], batch, axis=0)
            rows = [self.index(texts)] * batch
            return self.table[rows]
        texts = list(texts)
        if len(texts) != batch:
            raise InstructionError(f"{len(texts)} instructions for a batch of {batch}")
        if self.encoder is None:
            return self.table[[self.index(t) for t in texts]]
        return np.stack([self.embed(t) for t in texts])
