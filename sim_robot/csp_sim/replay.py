"""Open-loop replay of recorded demos, optionally with high frequencies removed.

This is the paper's truncation experiment (section 3.2, appendix "Zero-Out Frequency
Intervention"): each demo's actions are cut into consecutive K-step chunks, the highest
``cut`` DCT coefficients of every chunk are zeroed on the spectral dims (the gripper stays
as recorded), and the result is replayed from the demo's recorded initial state with no
feedback. With ``cut = 0`` the replay must reproduce the recorded success exactly; if it
does not, the sim is not deterministic and that is a bug, reported as such.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.dataset import DatasetError, DatasetFile
from csp_core.spectral import chunk_actions, truncate_high

__all__ = [
    "ReplayOutcome",
    "TruncationRow",
    "env_from_dataset",
    "replay",
    "truncate_episode",
    "truncation_sweep",
]


@dataclass(frozen=True)
class ReplayOutcome:
    demo: str
    cut: int
    success: bool
    precision_error: float
    steps: int


@dataclass(frozen=True)
class TruncationRow:
    cut: int
    episodes: int
    successes: int
    precision_error_median: float | None
    precision_error_mean: float | None

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes if self.episodes else 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            "cut": self.cut,
            "success_rate": self.success_rate,
            "episodes": self.episodes,
            "successes": self.successes,
            "precision_error_median": self.precision_error_median,
            "precision_error_mean": self.precision_error_mean,
        }


def truncate_episode(actions: np.ndarray, k: int, cut: int, dims: Sequence[int]) -> np.ndarray:
    """An episode's ``(T, A)`` actions with the top ``cut`` coefficients of each chunk zeroed.

    Chunks are consecutive and non-overlapping from t = 0, as a chunked policy executes
    them; the last partial chunk is padded by repeating the final action, filtered, then
    cut back to the episode length.
    """
    t = actions.shape[0]
    out = np.empty_like(actions, dtype=np.float64)
    for start in range(0, t, k):
        chunk = chunk_actions(actions, k, start)
        n = min(k, t - start)
        out[start : start + n] = truncate_high(chunk, cut, dims)[:n]
    return out


def replay(env: Any, seed: int, initial_state: np.ndarray, actions: np.ndarray) -> tuple[bool, float, int]:
    """Replay ``actions`` open-loop from a recorded state; (success, precision error, steps).

    All actions are executed (demos carry a short tail after their first success) and the
    outcome is judged at the end, as the recorder judged it; only a failure stops early.
    """
    env.reset(seed)
    env.set_state(initial_state)
    info: dict[str, Any] = {"success": False, "failure": False, "precision_error": float("nan")}
    steps = 0
    for a in actions:
        _, _, _, info = env.step(a)
        steps += 1
        if info["failure"]:
            break
    return bool(info["success"]) and not bool(info["failure"]), float(info["precision_error"]), steps


def env_from_dataset(f: DatasetFile) -> dict[str, Any]:
    """Constructor kwargs for the env a dataset was recorded in (cameras off for speed)."""
    kwargs = dict(f.env_args.get("env_kwargs", {}))
    if f.env_args.get("type") != "csp_sim" or "task" not in kwargs:
        raise DatasetError(f"{f.path}: not recorded by csp-sim (env_args has no csp_sim task); cannot replay")
    from csp_sim.robot import menagerie_root

    recorded_model = f.env_args.get("robot_model")
    active = "menagerie" if menagerie_root() is not None else "own"
    if recorded_model and recorded_model != active:
        raise DatasetError(
            f"{f.path}: recorded with the {recorded_model!r} Panda model but this run would use "
            f"{active!r} (set or unset MENAGERIE_ROOT to match)"
        )
    return {
        "task": kwargs["task"],
        "variant": kwargs.get("variant"),
        "control_hz": kwargs.get("control_hz") or 20.0,
        **({"physics_hz": kwargs["physics_hz"]} if kwargs.get("physics_hz") else {}),
    }


_WORKER_ENV: Any = None


def _init(env_kwargs: dict[str, Any]) -> None:
    global _WORKER_ENV
    from csp_sim.env import PandaEnv

    _WORKER_ENV = PandaEnv(**env_kwargs)


def _job(args: tuple[str, int, np.ndarray, np.ndarray, int, int, list[int]]) -> ReplayOutcome:
    demo, seed, state0, actions, k, cut, dims = args
    replayed = truncate_episode(actions, k, cut, dims)
    ok, err, steps = replay(_WORKER_ENV, seed, state0, replayed)
    return ReplayOutcome(demo, cut, ok, err, steps)


def truncation_sweep(
    dataset: str | Path,
    *,
    k: int,
    cuts: Sequence[int],
    dims: Sequence[int] | None = None,
    max_episodes: int | None = None,
    pad_short: bool = False,
    workers: int = 1,
    on_result: Callable[[ReplayOutcome], None] | None = None,
) -> tuple[list[TruncationRow], list[ReplayOutcome]]:
    """Replay every demo at every cut; per-cut success rate and precision error.

    A demo shorter than K is an error unless ``pad_short``: then its single chunk is padded
    with its last action, exactly like the last partial chunk of a longer demo.
    """
    if k < 2:
        raise ValueError(f"--chunk must be >= 2, got {k}")
    for c in cuts:
        if not 0 <= c < k:
            raise ValueError(f"cut {c} is out of range for chunk {k} (0 <= cut < {k})")
    with DatasetFile(dataset) as f:
        env_kwargs = env_from_dataset(f)
        a_dim = f.action_dim()
        spectral_dims = list(range(a_dim - 1)) if dims is None else list(dims)
        names = f.demo_names[:max_episodes] if max_episodes else f.demo_names
        demos = []
        for name in names:
            d = f.load(name, obs_keys=[], require_states=True)
            if len(d) < k and not pad_short:
                raise DatasetError(
                    f"{f.path}: {name} has {len(d)} steps, shorter than the chunk K={k} "
                    "(--pad-short pads it with its last action)"
                )
            if "seed" not in d.attrs:
                raise DatasetError(f"{f.path}: {name} has no 'seed' attr; cannot rebuild its layout")
            demos.append((name, int(d.attrs["seed"]), d.states[0], d.actions))
    jobs = [(n, s, st, a, k, c, spectral_dims) for c in cuts for (n, s, st, a) in demos]
    outcomes: list[ReplayOutcome] = []
    if workers <= 1 or len(jobs) < 4:
        _init(env_kwargs)
        it = map(_job, jobs)
        pool = None
    else:
        pool = ProcessPoolExecutor(max_workers=workers, initializer=_init, initargs=(env_kwargs,))
        it = pool.map(_job, jobs, chunksize=4)
    try:
        for r in it:
            outcomes.append(r)
            if on_result is not None:
                on_result(r)
    finally:
        if pool is not None:
            pool.shutdown()
    rows = []
    for c in cuts:
        rs = [o for o in outcomes if o.cut == c]
        errs = np.array([o.precision_error for o in rs if np.isfinite(o.precision_error)])
        rows.append(
            TruncationRow(
                cut=c,
                episodes=len(rs),
                successes=sum(o.success for o in rs),
                precision_error_median=float(np.median(errs)) if errs.size else None,
                precision_error_mean=float(np.mean(errs)) if errs.size else None,
            )
        )
    return rows, outcomes
