"""Stand-in policies for the in-process link (tests, benchmarks, demos without a server).

* :class:`GoalPolicy` - predicts the K-step trajectory of a saturated proportional reach
  towards ``obs["object"][:3]`` (the mock robot's goal, the sim ``reach`` task's target):
  smooth, deterministic, and honest about being open-loop within a chunk.
* :class:`SimExpertPolicy` - an oracle for the sim: copies the robot's full sim state into a
  private :class:`csp_sim.env.PandaEnv` and rolls the scripted expert forward K steps, so the
  chunk is what the expert would do if executed open-loop. Needs mujoco; the sim robot adds
  the state to its observations as ``_sim_state`` when asked to.

:func:`fake_spec` builds the matching :class:`~csp_client.messages.PolicySpec`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .messages import ObservationField, PolicySpec

__all__ = ["GoalPolicy", "SimExpertPolicy", "fake_spec"]

LOW_DIM_KEYS = (
    ("robot0_eef_pos", (3,)),
    ("robot0_eef_quat", (4,)),
    ("robot0_gripper_qpos", (2,)),
)


def fake_spec(
    chunk: int = 16,
    control_hz: float = 20.0,
    *,
    split: int = 4,
    object_dim: int = 3,
    coarse: bool = True,
    instructions: tuple[str, ...] = (),
) -> PolicySpec:
    """The spec an in-process fake policy serves (7-D twist + gripper actions)."""
    obs = (*(ObservationField(k, s) for k, s in LOW_DIM_KEYS), ObservationField("object", (object_dim,)))
    return PolicySpec(
        chunk=chunk,
        control_hz=control_hz,
        action_dim=7,
        split=split,
        spectral_dims=(0, 1, 2, 3, 4, 5),
        gripper_dims=(6,),
        observation=obs,
        instructions=instructions,
        method="fake",
        model_version="fake-0",
        coarse_available=coarse,
    )


class GoalPolicy:
    """Saturated P-controller rollout towards ``obs["object"][:3]`` (see module doc)."""

    def __init__(
        self, spec: PolicySpec, gain: float = 3.0, max_speed: float = 0.2, gripper: float = -1.0
    ) -> None:
        self.k = spec.chunk
        self.dt = spec.dt
        self.gain = float(gain)
        self.max_speed = float(max_speed)
        self.gripper = float(gripper)

    def __call__(self, obs: Mapping[str, np.ndarray], tick: int, instruction: str = "") -> np.ndarray:
        pos = np.asarray(obs["robot0_eef_pos"], dtype=np.float64).copy()
        goal = np.asarray(obs["object"], dtype=np.float64)[:3]
        out = np.zeros((self.k, 7))
        out[:, 6] = self.gripper
        for i in range(self.k):
            v = self.gain * (goal - pos)
            n = float(np.linalg.norm(v))
            if n > self.max_speed:
                v *= self.max_speed / n
            out[i, :3] = v
            pos += v * self.dt
        return out


class SimExpertPolicy:
    """Roll the sim's scripted expert forward K steps from the robot's exact state.

    ``chunk_noise`` (m/s) adds a per-chunk random linear-velocity offset, constant within a
    chunk: successive chunks then disagree at their junctions the way a learned policy's do,
    which is what the merges are for (the exact oracle's chunks always agree).
    """

    def __init__(
        self, task: str, variant: str | None, spec: PolicySpec, *, chunk_noise: float = 0.0, seed: int = 0
    ) -> None:
        from csp_sim.env import PandaEnv  # mujoco: only when this oracle is used

        self.env = PandaEnv(task, variant, control_hz=spec.control_hz)
        self.k = spec.chunk
        self._seeded = False
        self.chunk_noise = float(chunk_noise)
        self._rng = np.random.default_rng(seed)

    def __call__(self, obs: Mapping[str, np.ndarray], tick: int, instruction: str = "") -> np.ndarray:
        state = obs.get("_sim_state")
        if state is None:
            raise ValueError("SimExpertPolicy needs the sim state (SimRobot(expose_state=True))")
        if not self._seeded:
            self.env.reset(0)
            self._seeded = True
        self.env.set_state(np.asarray(state))
        out = np.zeros((self.k, 7))
        for i in range(self.k):
            a = self.env.expert_action().action
            out[i] = a
            _, _, done, _ = self.env.step(a)
            if done:
                out[i + 1 :] = a
                out[i + 1 :, :6] = 0.0
                break
        if self.chunk_noise > 0:
            out[:, :3] += self._rng.normal(0.0, self.chunk_noise, size=3)
        return out
