"""What an error from the arm means: contact and user stops are faults, the rest may be recovered.

Both libraries report libfranka's errors as text: franky raises ``franky.ControlException``
(and ``CommandException``) with libfranka's message, panda-py's ``raise_error()`` a
``RuntimeError`` with the same message. libfranka writes the reflex reasons as a list of
its ``Errors`` names (``... motion aborted by reflex! ["cartesian_reflex"]``) and a user
stop as ``User Stop pressed!`` (a motion running when it is pressed) or, for a motion sent
while it is held, ``command not possible in the current mode ("User stopped")``.

A reflex means the arm met something (or someone) or broke a safety limit; recovering it
and going on pushes into the same obstacle again every ~100 ms, and a released user stop
must not resume a policy by itself. Those are :attr:`ArmFaultKind.CONTACT` and
:attr:`ArmFaultKind.USER_STOP`: sticky, until an operator resets. Only errors that say
nothing about the world (timing: ``communication_constraints_violation``, discontinuities
of the commanded signal) are :attr:`ArmFaultKind.TRANSIENT` and may be recovered
automatically, a few times per window. An error this module cannot read is a fault too.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass

__all__ = ["ArmFault", "ArmFaultKind", "classify"]


class ArmFaultKind(str, enum.Enum):
    CONTACT = "contact"  # a reflex, a collision, a safety limit
    USER_STOP = "user_stop"
    TRANSIENT = "transient"  # timing or signal errors: recoverable
    UNKNOWN = "unknown"  # not a libfranka error we can read: treated as a fault


#: libfranka errors that say nothing about contact: the client's timing or its signal.
TRANSIENT_REASONS = frozenset(
    {
        "communication_constraints_violation",
        "cartesian_motion_generator_velocity_discontinuity",
        "cartesian_motion_generator_acceleration_discontinuity",
        "cartesian_motion_generator_joint_velocity_discontinuity",
        "cartesian_motion_generator_joint_acceleration_discontinuity",
        "joint_motion_generator_velocity_discontinuity",
        "joint_motion_generator_acceleration_discontinuity",
        "controller_torque_discontinuity",
    }
)

_REASONS = re.compile(r'"([a-z0-9_]+)"')
_USER_STOP = re.compile(r"user stop", re.IGNORECASE)


@dataclass(frozen=True)
class ArmFault:
    """One error of the arm, read: its kind, libfranka's reasons, the message as raised."""

    kind: ArmFaultKind
    reasons: tuple[str, ...]
    message: str
    exception: str  # the exception's type name

    @property
    def sticky(self) -> bool:
        """Whether it ends the episode and needs an explicit reset (everything but transient)."""
        return self.kind is not ArmFaultKind.TRANSIENT

    def describe(self) -> str:
        why = ", ".join(self.reasons) if self.reasons else self.message
        return f"{self.kind.value}: {why}"


def classify(exc: BaseException) -> ArmFault:
    """Read an exception from either library (see the module doc)."""
    message = str(exc)
    name = type(exc).__name__
    if _USER_STOP.search(message):
        return ArmFault(ArmFaultKind.USER_STOP, (), message, name)
    reasons = tuple(_REASONS.findall(message))
    if reasons and all(r in TRANSIENT_REASONS for r in reasons):
        return ArmFault(ArmFaultKind.TRANSIENT, reasons, message, name)
    if reasons or "reflex" in message.lower():
        return ArmFault(ArmFaultKind.CONTACT, reasons, message, name)
    return ArmFault(ArmFaultKind.UNKNOWN, (), message, name)
