"""The client's own view of what crosses the wire: the policy spec, chunks, errors.

Transports (gRPC, Zenoh, the in-process fake) translate their payloads into these plain
dataclasses so the scheduler, the control loop and the recorder never depend on protobuf
or on any one transport. Times are on the client's monotonic clock (``time.monotonic``):
the only clock the client trusts, since the server's clock is on another machine.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Chunk", "ObsField", "PolicySpec", "ReplyError", "Stage"]


class Stage(enum.IntEnum):
    """Wire values of ``csp.v1.Stage``; COARSE is the low band only, FINAL both bands."""

    UNSPECIFIED = 0
    COARSE = 1
    FINAL = 2


@dataclass(frozen=True)
class ObsField:
    """One observation entry the policy wants, as the spec lists it."""

    key: str
    shape: tuple[int, ...]
    dtype: str = "float32"
    is_image: bool = False


@dataclass(frozen=True)
class PolicySpec:
    """What the served policy is; only the server chooses it (``GetSpec``)."""

    chunk: int
    control_hz: float
    action_dim: int
    split: int = 0
    spectral_dims: tuple[int, ...] = ()
    gripper_dims: tuple[int, ...] = ()
    observation: tuple[ObsField, ...] = ()
    instructions: tuple[str, ...] = ()
    method: str = ""
    model_version: str = ""
    coarse_available: bool = False
    max_batch: int = 0

    def __post_init__(self) -> None:
        if self.chunk < 1:
            raise ValueError(f"spec chunk must be >= 1, got {self.chunk}")
        if not (self.control_hz > 0 and math.isfinite(self.control_hz)):
            raise ValueError(f"spec control_hz must be a positive number, got {self.control_hz}")
        if self.action_dim < 1:
            raise ValueError(f"spec action_dim must be >= 1, got {self.action_dim}")
        for d in (*self.spectral_dims, *self.gripper_dims):
            if not 0 <= d < self.action_dim:
                raise ValueError(f"spec dim {d} outside action_dim {self.action_dim}")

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
    def image_keys(self) -> tuple[str, ...]:
        return tuple(f.key for f in self.observation if f.is_image)


@dataclass
class Chunk:
    """K actions starting at control tick ``start_tick``, as received by the client.

    ``sent_at`` / ``received_at`` are client monotonic times of the request and of this
    reply's arrival; ``latency_s`` is their difference (NaN when the request is unknown,
    e.g. after a reconnect).
    """

    start_tick: int
    actions: np.ndarray
    stage: Stage = Stage.FINAL
    request_id: int = 0
    sent_at: float = math.nan
    received_at: float = math.nan
    server_total_ms: float = math.nan
    model_version: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def latency_s(self) -> float:
        return self.received_at - self.sent_at

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class ReplyError:
    """The server's answer that one observation failed (the stream goes on)."""

    code: str
    message: str
    request_id: int = 0
    field: str = ""
    received_at: float = math.nan
