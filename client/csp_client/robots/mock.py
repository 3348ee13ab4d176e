"""A kinematic point robot for tests: integrates the commanded twist, records every command.

It has the sim's observation keys, and a reach goal (the ``object`` observation) so an
episode can succeed. Given the server's observation fields
(``MockRobot(observation=spec.observation)``, what ``csp-client --robot mock`` does) it
observes exactly those keys in exactly those shapes and dtypes, so it fits any bundle: a
key it knows (end-effector pose, gripper, goal) is its value fitted to the field's size
(padded with zeros or cut), any other state field is zeros, and a camera is a constant
frame. Commands are kept in a preallocated array, so tests can assert on exactly what the
loop sent.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from csp_core.contract import ObservationField

from .base import Robot, StepResult

__all__ = ["MockRobot"]


class MockRobot(Robot):
    """Point-mass end effector at ``control_hz``; success within ``tolerance`` of the goal.

    Args:
        control_hz: integration rate (the loop's rate).
        goal: reach target in metres; None draws one per seed.
        tolerance: success radius in metres.
        max_steps: episode length limit.
        apply_delay_s: busy time per ``apply`` (emulates a slow robot API).
        observation: the policy's observation fields to observe exactly (see module doc);
            None: the sim's low-dim keys in the sim's reach shapes.
    """

    name = "mock"

    def __init__(
        self,
        control_hz: float = 20.0,
        *,
        goal: tuple[float, float, float] | None = None,
        start: tuple[float, float, float] = (0.45, 0.0, 0.30),
        tolerance: float = 0.01,
        max_steps: int = 400,
        apply_delay_s: float = 0.0,
        instruction: str | None = "reach the goal",
        observation: Sequence[ObservationField] | None = None,
    ) -> None:
        self.dt = 1.0 / float(control_hz)
        self._goal_fixed = None if goal is None else np.asarray(goal, dtype=np.float64)
        self._start = np.asarray(start, dtype=np.float64)
        self.goal = np.zeros(3)
        self.tolerance = float(tolerance)
        self.max_steps = int(max_steps)
        self.apply_delay_s = float(apply_delay_s)
        self.instruction = instruction
        self.workspace = ((0.0, -0.6, 0.0), (1.0, 0.6, 0.8))
        self.pos = np.zeros(3)
        self.gripper = -1.0
        self.commands = np.zeros((max_steps + 1, 7))
        self.n_commands = 0
        self.stops = 0
        self.t = 0
        self.fields = tuple(observation) if observation is not None else None
        #: One constant frame per camera field (a mid-grey image), shared by every observation.
        self._frames = {f.key: np.full(f.shape, 128, dtype=np.uint8) for f in self.fields or () if f.is_image}

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng(seed)
        self.goal = (
            self._goal_fixed.copy()
            if self._goal_fixed is not None
            else self._start + rng.uniform([-0.15, -0.15, -0.15], [0.15, 0.15, 0.0])
        )
        self.pos = self._start.copy()
        self.gripper = -1.0
        self.n_commands = 0
        self.t = 0
        return self.observe()

    def observe(self) -> dict[str, np.ndarray]:
        opening = 0.04 * float(np.clip(0.5 - self.gripper, 0.0, 1.0))
        obs = {
            "robot0_eef_pos": self.pos.copy(),
            "robot0_eef_quat": np.array([1.0, 0.0, 0.0, 0.0]),
            "robot0_gripper_qpos": np.array([opening, opening]),
            "robot0_joint_pos": np.zeros(7),
            "object": self.goal.copy(),
        }
        for f in self.fields or ():
            if f.is_image:
                obs[f.key] = self._frames[f.key]
            else:
                obs[f.key] = _fit(obs.get(f.key), f)
        return obs

    def apply(self, action: np.ndarray) -> StepResult:
        if self.apply_delay_s > 0:
            end = time.perf_counter() + self.apply_delay_s
            while time.perf_counter() < end:
                pass
        if self.n_commands < self.commands.shape[0]:
            self.commands[self.n_commands] = action
        self.n_commands += 1
        self.pos += np.asarray(action[:3]) * self.dt
        self.gripper = float(action[6])
        self.t += 1
        err = float(np.linalg.norm(self.pos - self.goal))
        success = err < self.tolerance
        done = success or self.t >= self.max_steps
        return StepResult(done=done, success=success, reward=float(success), info={"precision_error": err})

    def stop(self) -> None:
        self.stops += 1

    @property
    def sent(self) -> np.ndarray:
        """The commands received this episode, (n, 7)."""
        return self.commands[: min(self.n_commands, self.commands.shape[0])]


def _fit(value: np.ndarray | None, f: ObservationField) -> np.ndarray:
    """``value`` (flattened, padded with zeros or cut) in ``f``'s shape and dtype; zeros if None."""
    out = np.zeros(f.size, dtype=f.np_dtype)
    if value is not None:
        flat = np.asarray(value, dtype=f.np_dtype).ravel()[: f.size]
        out[: flat.size] = flat
    return out.reshape(f.shape)
