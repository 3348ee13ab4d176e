"""Record rollouts in the dataset layout (docs/interfaces.md §3), so they replay and train like demos.

Per tick ``t`` the recorder keeps the observation taken before the command (``obs/<key>``),
the full sim state when the robot has one (``states``), the command actually sent after
safety filtering (``actions``: what replay must execute to reproduce the rollout), reward
and done, exactly like a recorded demonstration. What only a rollout has goes into an extra
group ``data/demo_<i>/client`` that demonstration readers ignore:

``planned (T, A)``         the plan's action before safety (NaN on starved ticks)
``starved (T,)``           1 where the plan had no action for the tick
``tick_time_s (T,)``       tick start on the client's monotonic clock, from episode start
``chunk_actions (N, K, A)`` every chunk received (padded with NaN when shorter than K)
``chunk_start_tick (N,)``, ``chunk_stage (N,)``, ``chunk_request_id (N,)``,
``chunk_received_tick (N,)``, ``chunk_latency_ms (N,)``, ``chunk_accepted (N,)``

Rows are written into preallocated arrays that double when full, so recording costs a few
row copies per tick and no per-tick allocation once warmed up. :class:`RolloutWriter` writes
them as an HDF5 file or a LeRobotDataset v3.0 directory (``csp-client --record OUT --format
hdf5|lerobot``), atomically: nothing half-written is ever published.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .messages import Chunk

__all__ = ["EpisodeRecord", "EpisodeRecorder", "RolloutWriter"]

#: The client group's arrays with one row per tick (the chunk_* arrays have one per chunk).
FRAME_KEYS = ("planned", "starved", "tick_time_s")


class _Rows:
    """A growable (T, ...) array written row by row."""

    def __init__(self, shape: tuple[int, ...], dtype: np.dtype | type, capacity: int) -> None:
        self._a = np.zeros((max(capacity, 1), *shape), dtype=dtype)
        self.n = 0

    def append(self, row: Any) -> None:
        if self.n == self._a.shape[0]:
            bigger = np.zeros((2 * self._a.shape[0], *self._a.shape[1:]), dtype=self._a.dtype)
            bigger[: self.n] = self._a
            self._a = bigger
        self._a[self.n] = row
        self.n += 1

    def array(self) -> np.ndarray:
        return self._a[: self.n].copy()


@dataclass
class EpisodeRecord:
    """One finished episode, ready to write."""

    actions: np.ndarray
    states: np.ndarray | None
    obs: dict[str, np.ndarray]
    rewards: np.ndarray
    dones: np.ndarray
    client: dict[str, np.ndarray]
    attrs: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])


class EpisodeRecorder:
    """Collects one episode at a time (see module doc). Keys starting with ``_`` are skipped."""

    def __init__(self, action_dim: int, chunk: int, *, capacity: int = 512, images: bool = True) -> None:
        self.action_dim = action_dim
        self.chunk_len = chunk
        self.capacity = capacity
        self.images = images
        self._active = False

    def begin(self, attrs: Mapping[str, Any] | None = None) -> None:
        cap = self.capacity
        a = self.action_dim
        self._obs: dict[str, _Rows] = {}
        self._states: _Rows | None = None
        self._actions = _Rows((a,), np.float64, cap)
        self._planned = _Rows((a,), np.float64, cap)
        self._rewards = _Rows((), np.float64, cap)
        self._dones = _Rows((), np.int64, cap)
        self._starved = _Rows((), np.int8, cap)
        self._times = _Rows((), np.float64, cap)
        self._chunks = _Rows((self.chunk_len, a), np.float32, 64)
        self._chunk_meta = {
            k: _Rows((), dt, 64)
            for k, dt in (
                ("chunk_start_tick", np.int64),
                ("chunk_stage", np.int8),
                ("chunk_request_id", np.int64),
                ("chunk_received_tick", np.int64),
                ("chunk_latency_ms", np.float64),
                ("chunk_accepted", np.int8),
            )
        }
        self._pad = np.full((self.chunk_len, a), np.nan, dtype=np.float32)
        self._attrs = dict(attrs or {})
        self._active = True

    def tick(
        self,
        obs: Mapping[str, np.ndarray],
        state: np.ndarray | None,
        planned: np.ndarray | None,
        executed: np.ndarray,
        reward: float,
        done: bool,
        t_rel: float,
    ) -> None:
        for key, value in obs.items():
            if key.startswith("_"):
                continue
            rows = self._obs.get(key)
            if rows is None:
                arr = np.asarray(value)
                if arr.dtype == np.uint8 and arr.ndim == 3 and not self.images:
                    continue
                rows = self._obs[key] = _Rows(arr.shape, arr.dtype, self.capacity)
            rows.append(value)
        if state is not None:
            if self._states is None:
                self._states = _Rows(np.shape(state), np.float64, self.capacity)
            self._states.append(state)
        self._actions.append(executed)
        if planned is None:
            self._planned.append(np.nan)
            self._starved.append(1)
        else:
            self._planned.append(planned)
            self._starved.append(0)
        self._rewards.append(reward)
        self._dones.append(1 if done else 0)
        self._times.append(t_rel)

    def chunk(self, chunk: Chunk, received_tick: int, accepted: bool) -> None:
        acts = np.asarray(chunk.actions)
        if acts.ndim == 2 and acts.shape[0] == self.chunk_len and acts.shape[1] == self.action_dim:
            self._chunks.append(acts)
        else:  # shorter (or malformed) chunks are kept padded so the array stays rectangular
            row = self._pad.copy()
            if acts.ndim == 2 and acts.shape[1] == self.action_dim:
                n = min(acts.shape[0], self.chunk_len)
                row[:n] = acts[:n]
            self._chunks.append(row)
        m = self._chunk_meta
        m["chunk_start_tick"].append(chunk.start_tick)
        m["chunk_stage"].append(int(chunk.stage))
        m["chunk_request_id"].append(chunk.request_id)
        m["chunk_received_tick"].append(received_tick)
        lat = chunk.latency_s
        m["chunk_latency_ms"].append(1000.0 * lat if math.isfinite(lat) else np.nan)
        m["chunk_accepted"].append(1 if accepted else 0)

    @property
    def ticks(self) -> int:
        return self._actions.n if self._active else 0

    def end(self, attrs: Mapping[str, Any] | None = None) -> EpisodeRecord:
        self._active = False
        dones = self._dones.array()
        if dones.size:
            dones[-1] = 1
        client = {
            "planned": self._planned.array(),
            "starved": self._starved.array(),
            "tick_time_s": self._times.array(),
            "chunk_actions": self._chunks.array(),
            **{k: v.array() for k, v in self._chunk_meta.items()},
        }
        all_attrs = {**self._attrs, **(attrs or {})}
        return EpisodeRecord(
            actions=self._actions.array(),
            states=None if self._states is None else self._states.array(),
            obs={k: v.array() for k, v in self._obs.items()},
            rewards=self._rewards.array(),
            dones=dones,
            client=client,
            attrs=all_attrs,
        )


def _attr(v: Any) -> Any:
    if isinstance(v, (dict, list, tuple)):
        return json.dumps(v)
    if v is None:
        return ""
    return v


class RolloutWriter:
    """Rollouts as demos: an HDF5 file (``format="hdf5"``) or a LeRobotDataset v3.0 directory
    (``format="lerobot"``), both through :func:`csp_core.formats.convert.open_writer`, with
    the rollout-only ``client`` group in each demo (LeRobot: ``client.*`` columns for the
    per-tick arrays, the received chunks in ``meta/csp_extras.npz``).

    Nothing is published until :meth:`commit`; leaving the ``with`` block without it (an
    error, Ctrl-C) leaves no file or directory behind.
    """

    def __init__(
        self,
        out: str | os.PathLike[str],
        *,
        env_args: Mapping[str, Any],
        instruction: str,
        attrs: Mapping[str, Any] | None = None,
        format: str = "hdf5",
    ) -> None:
        from csp_core.formats.convert import open_writer

        self.format = format
        # LeRobot columns are per frame: say which client arrays are, so a per-chunk array
        # never becomes a column because one episode had as many chunks as ticks.
        extra = {"frame_groups": {"client": FRAME_KEYS}} if format == "lerobot" else {}
        self._w = open_writer(
            out,
            format=format,
            env_args=env_args,
            problem_info={"language_instruction": instruction},
            attrs=attrs,
            **extra,
        )

    @property
    def out(self) -> Path:
        return Path(self._w.out)

    @property
    def count(self) -> int:
        return int(self._w.count)

    def add_rollout(self, record: EpisodeRecord) -> str | None:
        """Append one episode as ``demo_<i>``; an empty episode (0 ticks) is skipped."""
        if len(record) == 0:
            return None
        return self._w.add(
            actions=record.actions,
            states=record.states,
            obs=record.obs,
            rewards=record.rewards,
            dones=record.dones,
            attrs={k: _attr(v) for k, v in record.attrs.items()},
            groups={"client": record.client},
        )

    def commit(self) -> Path:
        """Publish the file (or directory); returns its path."""
        return Path(self._w.commit())

    def abort(self) -> None:
        self._w.abort()

    def __enter__(self) -> RolloutWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self._w.__exit__(*exc)
