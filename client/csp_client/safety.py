"""The last line between a policy's numbers and the arm: limits, workspace, watchdog.

:class:`SafetyFilter` turns the planned action for a tick (or ``None`` when the plan has
nothing for it: starvation) into the command actually sent, in this order:

1. reject NaN/inf (the whole action counts as missing);
2. starvation: the twist target becomes zero and is approached at ``starvation_decel``
   (a smooth linear ramp, not a jump); the gripper holds its last command;
3. watchdog: no valid action for ``watchdog_s`` -> exactly zero twist, immediately;
4. per-axis twist limits, then per-axis acceleration limits against the previous command;
5. workspace box: the linear velocity along an axis is cut so the end effector does not
   leave the box within one tick (the box wins over the acceleration limit);
6. gripper command clipped to its range.

All work is in preallocated arrays; :meth:`SafetyFilter.step` returns the same buffer
every tick (copy it to keep it). After each step, ``starving``, ``watchdog_active`` and
``clamped`` (a twist, acceleration or workspace limit changed a valid action) say what it did.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = ["SafetyConfig", "SafetyFilter", "SafetyStats", "parse_workspace"]

_LIN = 3
_TWIST = 6


@dataclass
class SafetyConfig:
    """Limits in SI units (m/s, rad/s, m/s^2, rad/s^2, m); per-axis, world frame."""

    max_twist: Sequence[float] = (0.25, 0.25, 0.25, 1.0, 1.0, 1.0)
    max_accel: Sequence[float] = (2.5, 2.5, 2.5, 10.0, 10.0, 10.0)
    #: Deceleration used when the plan runs dry (a fraction of max_accel feels smooth).
    starvation_decel: Sequence[float] = (1.25, 1.25, 1.25, 5.0, 5.0, 5.0)
    workspace_low: Sequence[float] | None = None
    workspace_high: Sequence[float] | None = None
    gripper_range: tuple[float, float] = (-1.0, 1.0)
    watchdog_s: float = 0.25

    def __post_init__(self) -> None:
        for name in ("max_twist", "max_accel", "starvation_decel"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (_TWIST,) or not np.all(v > 0) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be 6 positive finite numbers")
        if (self.workspace_low is None) != (self.workspace_high is None):
            raise ValueError("workspace needs both low and high corners")
        if self.workspace_low is not None:
            lo = np.asarray(self.workspace_low, dtype=np.float64)
            hi = np.asarray(self.workspace_high, dtype=np.float64)
            if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
                raise ValueError("workspace corners must be 3 numbers each with low < high")
        if not (self.watchdog_s > 0 and math.isfinite(self.watchdog_s)):
            raise ValueError("watchdog_s must be positive")


def parse_workspace(text: str) -> tuple[list[float], list[float]]:
    """``"x0,y0,z0,x1,y1,z1"`` -> (low, high)."""
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"workspace must be 6 comma-separated numbers, got {text!r}") from None
    if len(vals) != 6:
        raise ValueError(f"workspace must be 6 comma-separated numbers, got {text!r}")
    return vals[:3], vals[3:]


@dataclass
class SafetyStats:
    rejected: int = 0  # planned actions with NaN/inf
    starved: int = 0  # ticks without a planned action
    watchdog_ticks: int = 0  # ticks commanded exactly zero by the watchdog
    watchdog_trips: int = 0  # times the watchdog engaged
    twist_clamped: int = 0
    accel_limited: int = 0
    workspace_limited: int = 0
    events: list[str] = field(default_factory=list)


class SafetyFilter:
    """See the module doc. ``dt`` is the control period; actions are (vx..wz, gripper...)."""

    def __init__(self, config: SafetyConfig, dt: float, action_dim: int = 7) -> None:
        if action_dim < _TWIST:
            raise ValueError(f"action_dim must be >= 6 (twist first), got {action_dim}")
        self.config = config
        self.dt = float(dt)
        self.action_dim = action_dim
        self._vmax = np.asarray(config.max_twist, dtype=np.float64)
        self._dv = np.asarray(config.max_accel, dtype=np.float64) * self.dt
        self._dv_starve = np.asarray(config.starvation_decel, dtype=np.float64) * self.dt
        self._lo = (
            None if config.workspace_low is None else np.asarray(config.workspace_low, dtype=np.float64)
        )
        self._hi = (
            None if config.workspace_high is None else np.asarray(config.workspace_high, dtype=np.float64)
        )
        self._g_lo, self._g_hi = config.gripper_range
        #: The workspace box (low, high) in metres, or None.
        self.box = None if self._lo is None or self._hi is None else (self._lo, self._hi)
        self.cmd = np.zeros(action_dim)
        self._prev = np.zeros(action_dim)
        self._target = np.zeros(action_dim)
        self._tmp = np.zeros(_TWIST)
        self.stats = SafetyStats()
        self.reset(now=0.0)

    def reset(self, now: float, gripper: float | None = None) -> None:
        """Start from rest; the watchdog counts from ``now``."""
        self.cmd[:] = 0.0
        self._prev[:] = 0.0
        if gripper is not None:
            self._prev[_TWIST:] = gripper
            self.cmd[_TWIST:] = gripper
        self._last_valid = now
        self.watchdog_active = False
        self.starving = False
        self.clamped = False

    @property
    def last_valid_at(self) -> float:
        return self._last_valid

    def zero(self) -> np.ndarray:
        """Zero twist right now (shutdown, signal); the gripper keeps its command."""
        self.cmd[:_TWIST] = 0.0
        self._prev[:] = self.cmd
        return self.cmd

    def step(self, planned: np.ndarray | None, eef_pos: np.ndarray | None, now: float) -> np.ndarray:
        st = self.stats
        tgt, prev, cmd = self._target, self._prev, self.cmd
        self.clamped = False
        valid = planned is not None
        if valid and not np.isfinite(planned).all():  # type: ignore[union-attr]
            st.rejected += 1
            valid = False
        if valid:
            tgt[:] = planned  # type: ignore[index]
            self._last_valid = now
            self.starving = False
            dv = self._dv
        else:
            st.starved += 1
            self.starving = True
            tgt[:_TWIST] = 0.0
            tgt[_TWIST:] = prev[_TWIST:]
            dv = self._dv_starve
        if now - self._last_valid >= self.config.watchdog_s:
            if not self.watchdog_active:
                st.watchdog_trips += 1
                st.events.append(f"watchdog: no valid action for {now - self._last_valid:.3f} s")
            self.watchdog_active = True
            st.watchdog_ticks += 1
            cmd[:_TWIST] = 0.0
            cmd[_TWIST:] = np.clip(tgt[_TWIST:], self._g_lo, self._g_hi)
            prev[:] = cmd
            return cmd
        self.watchdog_active = False
        # 4. twist limits, then acceleration limits (relative to the previous command).
        tw = tgt[:_TWIST]
        if np.any(np.abs(tw) > self._vmax):
            st.twist_clamped += 1
            self.clamped = True
            np.clip(tw, -self._vmax, self._vmax, out=tw)
        d = self._tmp
        np.subtract(tw, prev[:_TWIST], out=d)
        if np.any(np.abs(d) > dv + 1e-12):
            if valid:
                st.accel_limited += 1
                self.clamped = True
            np.clip(d, -dv, dv, out=d)
        np.add(prev[:_TWIST], d, out=cmd[:_TWIST])
        # 5. workspace box on the linear part.
        if self._lo is not None and eef_pos is not None:
            self._workspace(cmd, eef_pos)
        # 6. gripper.
        np.clip(tgt[_TWIST:], self._g_lo, self._g_hi, out=cmd[_TWIST:])
        prev[:] = cmd
        return cmd

    def _workspace(self, cmd: np.ndarray, pos: np.ndarray) -> None:
        lo, hi, dt = self._lo, self._hi, self.dt
        limited = False
        for i in range(_LIN):
            v = cmd[i]
            nxt = pos[i] + v * dt
            if v > 0.0 and nxt > hi[i]:  # type: ignore[index]
                cmd[i] = max(0.0, (hi[i] - pos[i]) / dt)  # type: ignore[index]
                limited = True
            elif v < 0.0 and nxt < lo[i]:  # type: ignore[index]
                cmd[i] = min(0.0, (lo[i] - pos[i]) / dt)  # type: ignore[index]
                limited = True
        if limited:
            self.stats.workspace_limited += 1
            self.clamped = True
