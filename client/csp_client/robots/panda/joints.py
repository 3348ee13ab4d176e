"""Joint limits of the Franka arms, and the check a home pose passes before anything moves.

franky does not check a ``JointMotion`` target against the joint limits, and ``--home`` once
took any 7 numbers: NaN or degrees (``0,-45,0,-135,0,90,45``) went to the arm. The check
here runs when the robot is built and again on the command line, so a bad pose is a usage
error naming the joint, never a motion.

The limits are libfranka's (the same numbers as ``panda_py.constants``): the Panda (FER),
the FR3 before robot system 5.9 and the FR3 from 5.9. The client does not know which arm
it drives until it is connected, so a home pose must lie inside all three envelopes
(:data:`COMMON_LIMITS`, their intersection) unless a backend knows better.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["COMMON_LIMITS", "FR3_5_9_LIMITS", "FR3_LIMITS", "PANDA_LIMITS", "JointLimits", "check_home"]


@dataclass(frozen=True)
class JointLimits:
    """Position limits (rad) of the 7 joints, and which arm they belong to."""

    name: str
    lower: tuple[float, ...]
    upper: tuple[float, ...]

    def intersect(self, other: JointLimits, name: str) -> JointLimits:
        return JointLimits(
            name,
            tuple(max(a, b) for a, b in zip(self.lower, other.lower, strict=True)),
            tuple(min(a, b) for a, b in zip(self.upper, other.upper, strict=True)),
        )


PANDA_LIMITS = JointLimits(
    "Panda",
    (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973),
    (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973),
)
FR3_LIMITS = JointLimits(
    "FR3",
    (-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159),
    (2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159),
)
FR3_5_9_LIMITS = JointLimits(
    "FR3 (system 5.9)",
    (-2.9007, -1.8361, -2.9007, -3.077, -2.8763, 0.4398, -3.0508),
    (2.9007, 1.8361, 2.9007, -0.1169, 2.8763, 4.6216, 3.0508),
)
#: Inside every Franka arm's envelope: what a home pose must satisfy when the arm is unknown.
COMMON_LIMITS = PANDA_LIMITS.intersect(FR3_LIMITS, "Panda and FR3").intersect(FR3_5_9_LIMITS, "Panda and FR3")


def check_home(q: Sequence[float], limits: JointLimits = COMMON_LIMITS) -> tuple[float, ...]:
    """``q`` as 7 floats, or a ValueError naming the joint that is not finite or out of limits.

    When the values look like degrees (converted to radians they would fit), the error says so.
    """
    try:
        values = tuple(float(v) for v in q)
    except (TypeError, ValueError):
        raise ValueError("must be 7 joint angles in radians") from None
    if len(values) != 7:
        raise ValueError(f"must be 7 joint angles in radians, got {len(values)}")
    for i, v in enumerate(values):
        if not math.isfinite(v):
            raise ValueError(f"joint {i + 1} is {v}: every joint angle must be a finite number of radians")
    bad = [i for i, v in enumerate(values) if not limits.lower[i] <= v <= limits.upper[i]]
    if not bad:
        return values
    i = bad[0]
    msg = (
        f"joint {i + 1} is {values[i]:g} rad, outside the {limits.name} limits "
        f"[{limits.lower[i]:g}, {limits.upper[i]:g}] rad"
    )
    as_rad = tuple(math.radians(v) for v in values)
    if all(limits.lower[k] <= r <= limits.upper[k] for k, r in enumerate(as_rad)):
        msg += "; the values look like degrees: in radians that is " + ",".join(f"{r:.4f}" for r in as_rad)
    else:
        msg += " (joint angles are in radians)"
    raise ValueError(msg)
