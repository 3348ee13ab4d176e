"""Closed-loop evaluation of a bundle in the sim, through onnxruntime only.

Every ``horizon`` control ticks the policy is queried for a K-step chunk and its first
``horizon`` actions are executed (receding horizon; ``horizon = K`` is open-loop chunk
execution). The success rate comes with a 95% Wilson score interval, which stays inside
[0, 1] and is honest for the small episode counts a CPU allows.

Nothing here imports torch: it is the same path a robot takes through the server.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.contract import InstructionError
from csp_core.dataset import DatasetError
from csp_core.runtime import BundleRuntime

__all__ = ["EpisodeResult", "EvalResult", "evaluate", "make_env", "rollout", "wilson_interval", "write_video"]

POINT_REACH = "point_reach"  # the built-in MuJoCo-free task of csp_training.synthetic


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion (``(0, 1)`` when ``n == 0``)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    precision_error: float
    queries: int


@dataclass
class EvalResult:
    task: str
    variant: str | None
    episodes: int
    successes: int
    success_rate: float
    ci95: tuple[float, float]
    horizon: int
    graph: str
    bundle: str
    mean_steps: float
    mean_precision_error: float | None
    infer_ms_p50: float
    seconds: float
    video: str | None = None
    video_error: str | None = None  # why --video was not written (the evaluation still counts)
    instruction: str | None = None  # the spelling sent to the policy (None: its only one)
    per_episode: list[EpisodeResult] = field(default_factory=list)
    rerun: dict[str, Any] | None = None  # where --rerun went (and why, if not where asked)

    def to_json(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["ci95"] = list(self.ci95)
        d["per_episode"] = [e.__dict__ for e in self.per_episode]
        return d


def _camera_for(key: str) -> str:
    """Observation key -> sim camera name (``agentview_image`` -> ``agentview``)."""
    try:
        from csp_sim.cameras import OBS_KEYS

        for cam, k in OBS_KEYS.items():
            if k == key:
                return cam
    except ImportError:
        pass
    return key.removesuffix("_image").removeprefix("robot0_")


def make_env(
    task: str,
    variant: str | None,
    control_hz: float,
    cameras: Sequence[str],
    image_size: int,
    suite: str = "csp",
) -> Any:
    """The sim's ``PandaEnv``, another suite's env (:mod:`csp_sim.suites`), or the point-mass
    stand-in for ``point_reach``."""
    if task == POINT_REACH and suite == "csp":
        from csp_training.synthetic import PointReachEnv

        return PointReachEnv(task, variant, control_hz=control_hz, cameras=cameras, image_size=image_size)
    try:
        from csp_sim.suites import make_env as make_suite_env
    except ImportError as exc:
        raise RuntimeError(
            f"the sim is not installed (pip install 'causal-spectral-policy[sim]'): {exc}"
        ) from None
    return make_suite_env(
        suite, task, variant, control_hz=control_hz, cameras=tuple(cameras), image_size=image_size
    )


def rollout(
    policy: BundleRuntime,
    env: Any,
    seed: int,
    *,
    horizon: int,
    instruction: str | None,
    env_index: Sequence[int],
    frames: list[np.ndarray] | None = None,
    frame_key: str | None = None,
    timings: list[float] | None = None,
    rerun: Any = None,
    tick0: int = 0,
) -> EpisodeResult:
    """One episode: query a chunk, run its first ``horizon`` actions, repeat until done.

    ``rerun`` (a :class:`csp_core.formats.rerun_log.RerunLog`) gets every chunk and tick,
    numbered from ``tick0`` so several episodes share one timeline.
    """
    obs = env.reset(seed)
    low, high = np.asarray(env.action_low), np.asarray(env.action_high)
    keys = [o.key for o in policy.manifest.observation]
    missing = [k for k in keys if k not in obs]
    if missing:
        raise ValueError(f"the env's observation lacks {missing} (bundle: {keys}; env: {sorted(obs)})")
    info: dict[str, Any] = {"success": False, "precision_error": float("nan")}
    t, queries, done = 0, 0, False
    while not done and t < env.max_steps:
        t0 = time.perf_counter()
        chunk = policy({k: obs[k] for k in keys}, instruction)
        if timings is not None:
            timings.append(time.perf_counter() - t0)
        queries += 1
        if rerun is not None:
            rerun.chunk(tick0 + t, tick0 + t, chunk, latency_ms=(time.perf_counter() - t0) * 1e3)
        for a in chunk[:horizon]:
            action = np.zeros(len(low))
            action[list(env_index)] = a
            obs, _, done, info = env.step(np.clip(action, low, high))
            if rerun is not None:
                images = {k: v for k, v in obs.items() if k.endswith("_image")}
                rerun.tick(tick0 + t, commanded=a, images=images or None, ee_pos=obs.get("robot0_eef_pos"))
            t += 1
            if frames is not None and frame_key is not None and frame_key in obs:
                frames.append(np.asarray(obs[frame_key]))
            if done or t >= env.max_steps:
                break
    err = float(info.get("precision_error", float("nan")))
    return EpisodeResult(int(seed), bool(info.get("success", False)), t, err, queries)


def write_video(frames: list[np.ndarray], path: str | os.PathLike[str], fps: float) -> str:
    """A browser-playable MP4 (H.264, :mod:`csp_core.formats.video`) or, for a ``.png`` path,
    a strip of up to 8 frames."""
    out = Path(path)
    if not frames:
        raise RuntimeError("no frames were recorded for the video")
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".png":
        import cv2

        idx = np.linspace(0, len(frames) - 1, min(8, len(frames))).round().astype(int)
        strip = np.concatenate([frames[i] for i in idx], axis=1)
        if not cv2.imwrite(str(out), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR)):
            raise RuntimeError(f"{out}: cannot write PNG")
        return str(out)
    from csp_core.formats.video import write_video as write_mp4

    return str(write_mp4(out, frames, fps))


def _film(frames: list[np.ndarray], path: str, fps: float) -> tuple[str | None, str | None]:
    """(written path, None) or (None, why): an optional video never fails the evaluation it
    films (a read-only or full disk, a missing folder), it warns once on stderr instead."""
    try:
        return write_video(frames, path, fps), None
    except (OSError, RuntimeError, DatasetError) as exc:
        why = f"--video {path}: not written ({exc}); the evaluation's result is kept"
        print(f"warning: {why}", file=sys.stderr, flush=True)
        return None, why


def evaluate(
    bundle: str | os.PathLike[str],
    task: str,
    *,
    variant: str | None = None,
    episodes: int = 50,
    seed: int = 0,
    horizon: int | None = None,
    graph: str = "fused",
    instruction: str | None = None,
    video: str | None = None,
    env_factory: Callable[..., Any] | None = None,
    progress: Callable[[int, int, int], None] | None = None,
    rerun: str | None = None,
    suite: str = "csp",
) -> EvalResult:
    """Success rate of ``bundle`` on ``task``; episode ``i`` is reset with seed ``seed + i``.

    ``suite`` picks the simulation (:mod:`csp_sim.suites`; ``env_factory`` replaces it).

    ``rerun`` is ``--rerun``'s value: ``None`` (off), ``""`` (spawn or connect to a viewer),
    an address, or a ``.rrd`` file to write.
    """
    t_start = time.perf_counter()
    policy = BundleRuntime(bundle, graph=graph)
    m = policy.manifest
    h = min(m.chunk, 8) if horizon is None else horizon
    if not 1 <= h <= m.chunk:
        raise ValueError(f"--horizon must be in [1, chunk={m.chunk}], got {h}")
    image_specs = [o for o in m.observation if o.is_image]
    cameras = [_camera_for(o.key) for o in image_specs]
    size = image_specs[0].shape[0] if image_specs else 96
    frame_key = None
    if video:
        film, frame_key = "agentview", "agentview_image"
        if suite != "csp":
            from csp_sim.suites import get_suite

            film = get_suite(suite).video_camera
            frame_key = get_suite(suite).obs_key(film)
        if film not in cameras:
            cameras.append(film)
    if env_factory is None:
        env = make_env(task, variant, m.control_hz, cameras, size, suite)
    else:
        env = env_factory(task, variant, m.control_hz, cameras, size)
    if instruction is not None:
        # accepted (a table row, or the bundle's encoder for free text) or refused here
        # exactly as the server would
        policy.instructions.embed(instruction)
    else:
        try:
            policy.instructions.embed(env.instruction)
            instruction = env.instruction
        except InstructionError:
            if len(m.instructions) != 1:
                raise InstructionError(
                    f"the task's instruction {env.instruction!r} is not one the bundle was trained on"
                    f" ({m.instructions}); pass --instruction"
                ) from None
    index = m.extra.get("env_action_index") or (list(range(7)) if m.action_dim == 7 else [0, 1, 2, 6])
    if len(index) != m.action_dim:
        raise ValueError(f"bundle maps {len(index)} action dims to the sim, but has {m.action_dim}")
    results: list[EpisodeResult] = []
    timings: list[float] = []
    frames: list[np.ndarray] = []
    from csp_core.formats.rerun_log import open_rerun

    # a viewer that is not there falls back to csp-eval-<task>.rrd: the evaluation is the
    # point of the run, the picture of it is optional
    rr = open_rerun(
        rerun,
        app_id="csp-eval",
        recording_name=f"csp-eval-{task}",
        action_names=m.extra.get("action_names") or None,
    )
    ticks = 0
    try:
        for i in range(episodes):
            results.append(
                rollout(
                    policy,
                    env,
                    seed + i,
                    horizon=h,
                    instruction=instruction,
                    env_index=index,
                    frames=frames if (video and i == 0) else None,
                    frame_key=frame_key,
                    timings=timings,
                    rerun=rr,
                    tick0=ticks,
                )
            )
            ticks += results[-1].steps
            if rr is not None:
                rr.event(ticks, f"episode {i} {'succeeded' if results[-1].success else 'failed'}")
            if progress is not None:
                progress(i + 1, episodes, sum(r.success for r in results))
    finally:
        if rr is not None:
            rr.close()
        if hasattr(env, "close"):
            env.close()
    video_path, video_error = _film(frames, video, m.control_hz) if video else (None, None)
    k = sum(r.success for r in results)
    errs = [r.precision_error for r in results if math.isfinite(r.precision_error)]
    return EvalResult(
        task=task,
        variant=variant,
        episodes=episodes,
        successes=k,
        success_rate=k / episodes if episodes else 0.0,
        ci95=wilson_interval(k, episodes),
        horizon=h,
        graph=graph,
        bundle=str(bundle),
        mean_steps=float(np.mean([r.steps for r in results])) if results else 0.0,
        mean_precision_error=float(np.mean(errs)) if errs else None,
        infer_ms_p50=float(np.median(timings) * 1e3) if timings else 0.0,
        seconds=time.perf_counter() - t_start,
        video=video_path,
        video_error=video_error,
        instruction=instruction,
        per_episode=results,
        rerun=rr.summary() if rr is not None else None,
    )
