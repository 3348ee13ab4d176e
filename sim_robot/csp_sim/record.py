"""Scripted-expert demonstrations with teleoperation noise, recorded to the dataset layout.

The noise is injected the way a teleoperator produces it: at every tick the closed-loop
expert computes its action from the current (already perturbed) state, the noise model
perturbs that action, and the *executed* action is what goes into the file. Only episodes
that end in success are kept; the kept fraction is the expert's success rate under that
noise and is reported, never assumed.

Episode ``i`` of a run with ``--seed S`` uses sim seed ``S + i`` (layout and start) and a
noise stream derived from ``(S, i)``; both are stored in the demo's attrs, so any demo can
be regenerated or replayed on its own.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.formats.convert import open_writer
from csp_core.noise import TeleopNoise, noise_regime

__all__ = ["EpisodeRecord", "RecordSummary", "env_args_for", "noise_seed", "record_dataset", "record_episode"]


def noise_seed(seed: int, episode: int) -> int:
    """A noise stream independent of the sim seed, reproducible from (seed, episode)."""
    return int(np.random.SeedSequence([seed, episode, 0x5EED]).generate_state(1)[0])


@dataclass
class EpisodeRecord:
    seed: int
    success: bool
    failure: bool
    precision_error: float
    actions: np.ndarray
    states: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    obs: dict[str, np.ndarray]
    noise: dict[str, Any] | None
    noise_stream_seed: int
    perturbation_rms: float


@dataclass
class RecordSummary:
    task: str
    variant: str
    instruction: str
    noise: str
    episodes_attempted: int
    episodes_kept: int
    out: str
    seconds: float
    mean_length: float
    precision_error_median: float | None
    failed_seeds: list[int] = field(default_factory=list)

    @property
    def expert_success_rate(self) -> float:
        return self.episodes_kept / self.episodes_attempted if self.episodes_attempted else 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "variant": self.variant,
            "instruction": self.instruction,
            "noise": self.noise,
            "episodes_attempted": self.episodes_attempted,
            "episodes_kept": self.episodes_kept,
            "expert_success_rate": self.expert_success_rate,
            "kept_fraction": self.expert_success_rate,
            "out": self.out,
            "seconds": self.seconds,
            "demos_per_minute": 60.0 * self.episodes_attempted / self.seconds if self.seconds > 0 else None,
            "mean_length": self.mean_length,
            "precision_error_median": self.precision_error_median,
            "failed_seeds": self.failed_seeds,
        }


def env_args_for(env: Any) -> dict[str, Any]:
    """The ``data.env_args`` JSON: enough to rebuild the same env for replay."""
    return {
        "env_name": f"csp_sim/{env.task_name}",
        "type": "csp_sim",
        "robot": "panda",
        "robot_model": env.robot_source,
        "control_hz": env.control_hz,
        "env_kwargs": {
            "task": env.task_name,
            "variant": env.variant,
            "control_hz": env.control_hz,
            "physics_hz": getattr(env, "physics_hz", None),
            "cameras": list(getattr(env, "cameras", ())),
            "image_size": getattr(env, "image_size", None),
            "render_supersample": getattr(env, "render_supersample", None),
        },
        "action_layout": {
            "dims": ["vx", "vy", "vz", "wx", "wy", "wz", "gripper"],
            "units": ["m/s", "m/s", "m/s", "rad/s", "rad/s", "rad/s", "[-1 open, +1 close]"],
            "low": [float(x) for x in env.action_low],
            "high": [float(x) for x in env.action_high],
        },
    }


TAIL_STEPS = 5


def record_episode(
    env: Any, seed: int, noise: str, noise_stream_seed: int, tail_steps: int = TAIL_STEPS
) -> EpisodeRecord:
    """Run the closed-loop expert for one episode with noise injected into its actions.

    After the first successful tick the expert keeps going for ``tail_steps`` more ticks
    (0.25 s at 20 Hz), as a person finishing a motion does, and the demo is kept only if it
    is still successful then. Stopping at the exact tick a threshold is crossed would make
    every demo end on a knife edge: any change to the actions (truncation, a policy's
    error) would then fail for lack of one more tick rather than for lack of precision.
    """
    obs = env.reset(seed)
    scale = np.maximum(np.abs(env.action_low), np.abs(env.action_high))
    teleop = TeleopNoise(noise_regime(noise), scale, noise_stream_seed)
    obs_log: dict[str, list[np.ndarray]] = {k: [] for k in obs}
    actions, states, rewards, dones = [], [], [], []
    pert_sq = 0.0
    info: dict[str, Any] = {"success": False, "failure": False, "precision_error": float("nan")}
    done = False
    tail = 0
    while not done or (info["success"] and not info["failure"] and tail < tail_steps):
        if done:
            tail += 1
        for k, v in obs.items():
            obs_log[k].append(v)
        states.append(env.get_state())
        expert = env.expert_action()
        executed = np.clip(
            teleop(expert.action, expert.progress, expert.critical), env.action_low, env.action_high
        )
        pert_sq += float(np.sum(((executed - expert.action)[:-1] / scale[:-1]) ** 2))
        obs, reward, done, info = env.step(executed)
        actions.append(executed)
        rewards.append(reward)
        dones.append(done)
    t = len(actions)
    return EpisodeRecord(
        seed=seed,
        success=bool(info["success"]) and not bool(info["failure"]),
        failure=bool(info["failure"]),
        precision_error=float(info["precision_error"]),
        actions=np.asarray(actions, dtype=np.float64),
        states=np.asarray(states, dtype=np.float64),
        rewards=np.asarray(rewards, dtype=np.float64),
        dones=np.asarray(dones, dtype=np.int64),
        obs={k: np.stack(v) for k, v in obs_log.items()},
        noise=teleop.params.to_json() if teleop.params is not None else None,
        noise_stream_seed=noise_stream_seed,
        perturbation_rms=float(np.sqrt(pert_sq / max(1, t * (len(scale) - 1)))),
    )


# -- parallel workers: each process builds its env once --------------------------------
_WORKER_ENV: Any = None


def _make_env(env_kwargs: dict[str, Any]) -> Any:
    from csp_sim.env import PandaEnv

    return PandaEnv(**env_kwargs)


def _worker_init(env_kwargs: dict[str, Any]) -> None:
    global _WORKER_ENV
    _WORKER_ENV = _make_env(env_kwargs)


def _worker_run(job: tuple[int, str, int]) -> EpisodeRecord:
    seed, noise, nseed = job
    return record_episode(_WORKER_ENV, seed, noise, nseed)


def record_dataset(
    *,
    task: str,
    variant: str | None,
    episodes: int,
    seed: int,
    noise: str,
    out: str | os.PathLike[str],
    cameras: Sequence[str] = (),
    image_size: int = 96,
    workers: int = 1,
    on_episode: Callable[[EpisodeRecord], None] | None = None,
    format: str = "hdf5",
) -> RecordSummary:
    """Record ``episodes`` attempts; write the successful ones to ``out`` atomically.

    ``format`` ``hdf5`` writes the robomimic/LIBERO file; ``lerobot`` a LeRobotDataset v3.0
    directory (``csp_core.formats``), cameras as H.264 videos.
    """
    noise_regime(noise)  # validate before any work
    env_kwargs = {"task": task, "variant": variant, "cameras": tuple(cameras), "image_size": image_size}
    probe = _make_env(env_kwargs)  # validates task/variant/cameras with the env's own errors
    env_args = env_args_for(probe)
    instruction = probe.instruction
    jobs = [(seed + i, noise, noise_seed(seed, i)) for i in range(episodes)]
    start = time.perf_counter()
    kept_lengths: list[int] = []
    errors: list[float] = []
    failed: list[int] = []
    with open_writer(
        out,
        format=format,
        env_args=env_args,
        problem_info={"language_instruction": instruction, "task": task, "variant": probe.variant},
        attrs={"noise": noise, "seed": seed, "episodes_attempted": episodes, "generator": "csp-sim record"},
    ) as writer:

        def consume(rec: EpisodeRecord) -> None:
            if on_episode is not None:
                on_episode(rec)
            if not rec.success:
                failed.append(rec.seed)
                return
            kept_lengths.append(len(rec.actions))
            errors.append(rec.precision_error)
            writer.add(
                actions=rec.actions,
                states=rec.states,
                obs=rec.obs,
                rewards=rec.rewards,
                dones=rec.dones,
                attrs={
                    "seed": rec.seed,
                    "variant": probe.variant,
                    "instruction": instruction,
                    "noise": json.dumps(
                        {"regime": noise, "stream_seed": rec.noise_stream_seed, **(rec.noise or {})}
                    ),
                    "precision_error": rec.precision_error,
                    "perturbation_rms": rec.perturbation_rms,
                },
            )

        if workers <= 1 or episodes < 4:
            for job in jobs:
                consume(record_episode(probe, *job))
        else:
            probe.close()
            with ProcessPoolExecutor(
                max_workers=workers, initializer=_worker_init, initargs=(env_kwargs,)
            ) as pool:
                for rec in pool.map(_worker_run, jobs, chunksize=2):
                    consume(rec)
        if not kept_lengths:
            raise RuntimeError(
                f"the expert succeeded in none of {episodes} episodes of {task} "
                f"with noise {noise!r}; nothing written"
            )
        writer.commit()
    probe.close()
    return RecordSummary(
        task=task,
        variant=probe.variant,
        instruction=instruction,
        noise=noise,
        episodes_attempted=episodes,
        episodes_kept=len(kept_lengths),
        out=str(Path(out)),
        seconds=time.perf_counter() - start,
        mean_length=float(np.mean(kept_lengths)),
        precision_error_median=float(np.median(errors)) if errors else None,
        failed_seeds=sorted(failed),
    )
