"""A point-mass "reach and grasp" task with the sim's interface, and demos recorded from it.

Why it exists: training, export and the closed-loop evaluation loop must be testable
without MuJoCo (the CPU test install, and before the sim lands). :class:`PointReachEnv`
has the same surface as ``csp_sim.env.PandaEnv`` (``reset(seed)``, ``step(action7)`` ->
``(obs, reward, done, info)``, ``instruction``, ``max_steps``, ``action_low/high``, the same
observation keys), and :func:`record_synthetic` writes its scripted-expert demos with
:class:`csp_core.dataset.DatasetWriter`, i.e. in exactly the layout ``csp-sim record``
writes. It is a stand-in for tests and benches, not a benchmark.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from csp_core.dataset import DatasetWriter

__all__ = ["PointReachEnv", "record_synthetic"]

_QUAT = np.array([0.0, 0.0, 0.0, 1.0])


class PointReachEnv:
    """Move the end effector to the target and close the gripper there.

    Velocity control at ``control_hz``; success when within ``tol`` of the target with the
    gripper command closed. ``object`` is the target position (3) and the offset to it (3).
    """

    def __init__(
        self,
        task: str = "point_reach",
        variant: str | None = None,
        control_hz: float = 20.0,
        cameras: Sequence[str] = (),
        image_size: int = 32,
        tol: float = 0.02,
    ) -> None:
        self.task, self.variant = task, variant
        self.dt = 1.0 / control_hz
        self.cameras = tuple(cameras)
        self.image_size = image_size
        self.tol = tol
        self.max_steps = 80
        self.instruction = "reach the red target and close the gripper"
        self.action_low = np.array([-0.5] * 3 + [-1.0] * 3 + [-1.0])
        self.action_high = -self.action_low
        self._rng = np.random.default_rng(0)
        self.pos = np.zeros(3)
        self.goal = np.zeros(3)
        self.grip = 0.04
        self.t = 0

    def _obs(self) -> dict[str, np.ndarray]:
        obs: dict[str, np.ndarray] = {
            "robot0_eef_pos": self.pos.copy(),
            "robot0_eef_quat": _QUAT.copy(),
            "robot0_gripper_qpos": np.array([self.grip, -self.grip]),
            "robot0_joint_pos": np.zeros(7),
            "object": np.concatenate([self.goal, self.goal - self.pos]),
        }
        for cam in self.cameras:
            obs[f"{cam}_image"] = self.render()
        return obs

    def render(self) -> np.ndarray:
        """A top-down picture: target red, end effector green (for image-policy tests)."""
        n = self.image_size
        img = np.zeros((n, n, 3), np.uint8)
        for p, ch in ((self.goal, 0), (self.pos, 1)):
            u, v = (np.clip((p[:2] + 0.25) / 0.5, 0, 0.999) * n).astype(int)
            img[max(0, v - 1) : v + 2, max(0, u - 1) : u + 2, ch] = 255
        return img

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        self._rng = np.random.default_rng(seed)
        self.pos = self._rng.uniform(-0.05, 0.05, 3)
        self.goal = self._rng.uniform(-0.2, 0.2, 3)
        self.grip, self.t = 0.04, 0
        return self._obs()

    def state(self) -> np.ndarray:
        return np.concatenate([self.pos, self.goal, [self.grip, self.t]])

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, dict[str, Any]]:
        a = np.clip(np.asarray(action, dtype=np.float64), self.action_low, self.action_high)
        self.pos = self.pos + a[:3] * self.dt
        target_grip = 0.0 if a[6] > 0 else 0.04
        self.grip += np.clip(target_grip - self.grip, -0.01, 0.01)
        self.t += 1
        err = float(np.linalg.norm(self.goal - self.pos))
        success = err < self.tol and a[6] > 0 and self.grip < 0.02
        done = success or self.t >= self.max_steps
        info = {
            "success": bool(success),
            "failure": bool(done and not success),
            "precision_error": err,
            "t": self.t,
        }
        return self._obs(), float(success), bool(done), info

    def expert(self, rng: np.random.Generator, noise: float = 0.0) -> np.ndarray:
        """Proportional reach, then close; ``noise`` adds AR(1) velocity jitter."""
        v = np.clip(4.0 * (self.goal - self.pos), -0.4, 0.4)
        if noise:
            self._ar = 0.7 * getattr(self, "_ar", np.zeros(3)) + rng.normal(0, noise, 3)
            v = v + self._ar * max(0.0, min(1.0, np.linalg.norm(self.goal - self.pos) / 0.05))
        close = 1.0 if np.linalg.norm(self.goal - self.pos) < 0.015 else -1.0
        return np.concatenate([v, np.zeros(3), [close]])


def record_synthetic(
    out: str | os.PathLike[str],
    *,
    episodes: int,
    seed: int = 0,
    action_dim: int = 7,
    cameras: Sequence[str] = (),
    image_size: int = 32,
    noise: float = 0.0,
    instruction: str | None = None,
) -> str:
    """Scripted-expert demos in the dataset layout; ``action_dim`` 7 (twist + gripper) or 4.

    Only successful episodes are kept, as ``csp-sim record`` does.
    """
    if action_dim not in (4, 7):
        raise ValueError("action_dim must be 7 (twist + gripper) or 4 (xyz + gripper)")
    env = PointReachEnv(cameras=cameras, image_size=image_size)
    text = instruction or env.instruction
    layout = (
        ["vx", "vy", "vz", "wx", "wy", "wz", "gripper"] if action_dim == 7 else ["vx", "vy", "vz", "gripper"]
    )
    rng = np.random.default_rng(seed)
    env_args = {"env_name": "point_reach", "robot": "point", "control_hz": 20.0, "action_layout": layout}
    with DatasetWriter(out, env_args=env_args, problem_info={"language_instruction": text}) as w:
        ep = 0
        while w.count < episodes:
            obs = env.reset(seed * 100_000 + ep)
            env._ar = np.zeros(3)
            ep += 1
            acts, states, keys = [], [], {k: [] for k in obs}
            done, info = False, {"success": False}
            while not done:
                a = env.expert(rng, noise)
                for k, v in obs.items():
                    keys[k].append(v)
                states.append(env.state())
                acts.append(a if action_dim == 7 else a[[0, 1, 2, 6]])
                obs, _, done, info = env.step(a)
            if info["success"]:
                w.add(
                    actions=np.asarray(acts),
                    states=np.asarray(states),
                    obs={k: np.asarray(v) for k, v in keys.items()},
                    attrs={"seed": seed * 100_000 + ep - 1, "success": True},
                )
        w.commit()
    return str(out)
