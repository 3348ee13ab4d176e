"""Fixtures shared by many test modules (helpers that are not fixtures live in ``tests/support``).

``tests/`` is on ``sys.path`` (pytest's rootdir-relative import of test modules), so tests
import ``support.*``; nothing here imports mujoco, torch or a server at collection time.
"""

from __future__ import annotations

import pytest


@pytest.fixture
def offscreen_gl() -> None:
    """Skip the test when this process cannot render offscreen (no EGL/OSMesa), saying why.

    Only a missing GL skips: any other error of the test itself fails it.
    """
    pytest.importorskip("csp_sim.cameras", reason="the sim (csp_sim + mujoco) is not available")
    from support.sim import require_offscreen_gl

    require_offscreen_gl()
