"""The client's own contact check: the hand held back while it is told to move is a contact fault.

libfranka's reflex fires only above the collision thresholds (30 N by default). panda-py's
impedance target is clamped within 2 cm of the hand (:mod:`.panda_py_backend`), so with the
default stiffness (600 N/m) the arm pushes an obstacle with at most ~12 N: no reflex ever,
and the arm presses a wall, or a person, for as long as the policy asks. This guard ends
that the same way a reflex does (a sticky ``contact`` fault of
:class:`~.robot.PandaRobot`), on both backends, from what the client knows each tick:

* ``v``: the linear velocity the client commanded during the tick that just ended, changed
  by at most the backend's acceleration (``lin_accel``: the dynamics factor times the arm's
  limit) per tick, as both backends change it (the raw command leads a slowly accelerating
  arm by centimetres: at ``--dynamics-factor 0.02`` a reversal took 0.3 s and looked held);
* the **lag**: how far the hand trails the client's own target (the commanded velocities
  integrated, kept within ``max_lead`` of the hand, panda-py's clamp) along ``v``;
* the **progress**: the hand's measured speed along ``v`` over that tick;
* the **external force** along ``v``: libfranka's ``O_F_ext_hat_K`` (the force the robot
  applies to the world, in the base frame), as both libraries expose it; NaN when unknown.

A tick is *pressing* when ``|v| >= min_speed``, the progress is below ``progress`` x ``|v|``
(the hand is not getting where it is sent), and the lag is at least ``lag_m`` or the force
along ``v`` at least ``force_n``. ``ticks`` pressing ticks in a row are a contact.

Why these gates: in free motion panda-py's hand trails its target by up to ~2 cm at the
speed cap, so lag alone cannot tell a wall from a fast move; the progress gate can. While
the arm turns round, progress is negative for a few ticks but the target is *behind* the
hand along the new direction (negative lag), so that is not pressing either. An unmodelled
payload reads as an external force, but a lifted object moves, so the progress gate keeps it
from faulting; the force only counts while the hand is held back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .common import limit_norm

__all__ = ["ContactGuard", "ContactGuardConfig"]


@dataclass(frozen=True)
class ContactGuardConfig:
    """Thresholds of :class:`ContactGuard` (``csp-client --contact-guard-*``); see the module doc.

    The defaults stop the slow push panda-py never reflexes on (~12 N at its lag clamp)
    within ``ticks`` ticks of the hand stopping, and leave free motion alone (tested on both
    backends' fakes with reversals, accelerations and a carried payload). ``ticks = 0``
    turns the guard off.
    """

    lag_m: float = 0.01  # half of panda-py's 2 cm clamp: ~6 N of its spring
    force_n: float = 10.0  # below the ~12 N panda-py can push with at its clamp
    ticks: int = 5  # 0.25 s at 20 Hz
    progress: float = 0.25  # the hand moves at less than this fraction of the commanded speed
    min_speed: float = 0.005  # m/s: slower commands are not judged
    max_lead: float = 0.02  # m: the client's target stays this close to the hand

    def __post_init__(self) -> None:
        finite = (self.lag_m, self.force_n, self.progress, self.min_speed, self.max_lead)
        if not all(math.isfinite(v) and v > 0 for v in finite):
            raise ValueError("contact guard thresholds must be positive and finite")
        if self.ticks < 0:
            raise ValueError("contact guard ticks must be >= 0 (0: off)")
        if self.lag_m >= self.max_lead:
            raise ValueError("the contact guard's lag must be below its max_lead (the lag never exceeds it)")

    @property
    def enabled(self) -> bool:
        return self.ticks > 0


class ContactGuard:
    """Per-tick state of the check (see the module doc); a few small vectors, no allocation per tick
    beyond numpy's temporaries.

    Each tick: :meth:`check` with the measured hand position and force (before the new
    command), then :meth:`commanded` with the velocity sent. :meth:`reset` after a reset or
    a recovery (the arm restarts from rest where it stands).
    """

    def __init__(self, config: ContactGuardConfig, dt: float, lin_accel: float) -> None:
        if not lin_accel > 0:
            raise ValueError("lin_accel must be positive")
        self.config = config
        self.dt = float(dt)
        self.dv_max = float(lin_accel) * self.dt
        self._target: np.ndarray | None = None
        self._pos: np.ndarray | None = None
        self._v = np.zeros(3)
        self.streak = 0
        #: The largest streak seen (how close free motion came to a fault; for tests, figures).
        self.max_streak = 0

    def reset(self) -> None:
        self._target = None
        self._pos = None
        self._v = np.zeros(3)
        self.streak = 0

    def check(self, pos: np.ndarray, force: np.ndarray) -> str | None:
        """A contact's description when ``ticks`` pressing ticks have come in a row, else None."""
        c = self.config
        pos = np.asarray(pos, dtype=np.float64)
        prev, self._pos = self._pos, pos.copy()
        if not c.enabled or prev is None or self._target is None:
            return None
        speed = float(np.linalg.norm(self._v))
        if speed < c.min_speed:
            self.streak = 0
            return None
        u = self._v / speed
        progress = float(np.dot(pos - prev, u)) / self.dt
        lag = float(np.dot(self._target - pos, u))
        push = float(np.dot(force[:3], u)) if np.all(np.isfinite(force[:3])) else math.nan
        held = progress < c.progress * speed and (lag >= c.lag_m or push >= c.force_n)
        if not held:
            # Each axis on its own too: pushed at an angle into a wall the hand slides along
            # it, so along the command it still progresses and presses with only a share of
            # its force, while on the wall's axis it is held back (issue 22, attacked).
            held = self._pressing_on_an_axis(pos - prev, force[:3])
        self.streak = self.streak + 1 if held else 0
        self.max_streak = max(self.max_streak, self.streak)
        if self.streak < c.ticks:
            return None
        pushed = "unknown" if math.isnan(push) else f"{push:.1f} N"
        return (
            f"client_contact_guard (the hand held back for {self.streak} ticks: "
            f"{1000 * lag:.1f} mm behind its target, {1000 * progress:.1f} of {1000 * speed:.1f} mm/s, "
            f"pushing {pushed})"
        )

    def _pressing_on_an_axis(self, moved: np.ndarray, force: np.ndarray) -> bool:
        """An axis the hand is told to move along, does not, and presses on with the force
        threshold. The force only, not the lag: a hand stopped on one axis by a limit of its
        own (a clamp, a fake's box) lags without pressing anything."""
        c = self.config
        if not np.all(np.isfinite(force)):
            return False
        for i in range(3):
            vi = float(self._v[i])
            if abs(vi) < c.min_speed:
                continue
            sign = 1.0 if vi > 0 else -1.0
            progress = sign * float(moved[i]) / self.dt
            if progress < c.progress * abs(vi) and sign * float(force[i]) >= c.force_n:
                return True
        return False

    def commanded(self, pos: np.ndarray, v: np.ndarray) -> None:
        """The linear velocity sent for the next tick: the reference follows it within the
        acceleration limit and the target moves by the reference (kept near ``pos``)."""
        v = self._v + limit_norm(np.asarray(v[:3], dtype=np.float64) - self._v, self.dv_max)
        pos = np.asarray(pos, dtype=np.float64)
        target = pos if self._target is None else self._target
        lead = target + v * self.dt - pos
        n = float(np.linalg.norm(lead))
        if n > self.config.max_lead:
            lead *= self.config.max_lead / n
        self._target = pos + lead
        self._v = v
