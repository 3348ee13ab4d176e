"""The contact guard against a push at an angle (issue 22, found by the outside attack).

Told to move +x+y into a wall across x, the panda_py hand slides along the wall in y, so
along the command it still progresses and presses with only ~70% of its ~12 N: a guard that
judged only along the command let it press the wall for two whole episodes. On the wall's
own axis the hand is held back, and that is where it must be judged too.
"""

from __future__ import annotations

import numpy as np
import pytest
from support.franka_fakes import ManualClock
from test_client_panda_contact import _motions, wall_ahead
from test_client_panda_guard import BOUND_TICKS, DT, _robot

from csp_client.robots.base import RobotFault

ANGLED = np.array([0.03, 0.03, 0.0, 0.0, 0.0, 0.0, -1.0])  # 4.2 cm/s at 45 degrees to the wall


@pytest.mark.parametrize("kind", ["franky", "panda_py"])
def test_an_angled_push_into_a_wall_is_a_contact_fault_at_the_defaults(kind):
    clk = ManualClock()
    robot, fake = _robot(kind, clk, wall_x=wall_ahead(kind))
    try:
        robot.reset(0)
        faulted_at = None
        for tick in range(3 * BOUND_TICKS):
            try:
                robot.apply(ANGLED)
            except RobotFault as fault:
                assert fault.kind == "contact"
                faulted_at = tick
                break
            clk.advance(DT)
        assert faulted_at is not None, "pressed the wall at an angle without a fault"
        assert faulted_at <= 2 * BOUND_TICKS  # slower than head-on: the wall is met at 3 cm/s, not 5
        sent = _motions(kind, fake)
        with pytest.raises(RobotFault):
            robot.apply(ANGLED)
        assert _motions(kind, fake) == sent
    finally:
        robot.close()
