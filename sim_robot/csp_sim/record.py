"""Scripted-expert demonstrations with teleoperation noise, recorded to the dataset layout.

The noise is injected the way a teleoperator produces it: at every tick the closed-loop
expert computes its action from the current (already perturbed) state, the noise model
perturbs that action, and the *executed* action is what goes into the file. Only episodes
that end in success are kept; the kept fraction is the expert's success rate under that
noise and is reported, never assumed.

Episode ``i`` of a run with ``--seed S`` uses sim seed ``S + i`` (layout and start) and a
noise stream derived from ``(S, i)``; both are stored in the demo's attrs, so any demo can
be regenerated or replayed on its own.

Nothing finished is lost: every finished episode goes to the run's journal
(:mod:`csp_sim.journal`) before the next starts, and ``out`` is assembled from it at the end,
on Ctrl-C or SIGTERM too (the demos so far, and the journal kept for ``--resume``). The
assembly runs in a child process: HDF5 on a full disk can crash the process that wrote it, and
a crash there must cost neither the journal nor leave a temporary file behind.
"""

from __future__ import annotations

import errno
import gc
import json
import multiprocessing as mp
import os
import re
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.formats.convert import open_writer
from csp_core.interrupts import ignore_interrupts, terminate_as_interrupt
from csp_core.noise import TeleopNoise, noise_regime
from csp_sim.journal import EpisodeJournal, JournalError, RecordSettings

__all__ = [
    "EpisodeRecord",
    "RecordError",
    "RecordSummary",
    "RecordUsageError",
    "env_args_for",
    "noise_seed",
    "record_dataset",
    "record_episode",
]

#: errno values that mean "the disk (or this process's file-size allowance) is full".
_FULL = (errno.ENOSPC, errno.EFBIG, getattr(errno, "EDQUOT", errno.ENOSPC))


class RecordError(Exception):
    """A recording that could not be written or continued (exit 1); the message says what
    is kept and how to go on."""


class RecordUsageError(RecordError):
    """A resume that does not match the journal, or a journal in the way (exit 2)."""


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
    episodes_requested: int = 0
    episodes_resumed: int = 0
    interrupted: bool = False
    journal: str | None = None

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
            "demos_per_minute": (
                60.0 * (self.episodes_attempted - self.episodes_resumed) / self.seconds
                if self.seconds > 0
                else None
            ),
            "mean_length": self.mean_length,
            "precision_error_median": self.precision_error_median,
            "failed_seeds": self.failed_seeds,
            "episodes_requested": self.episodes_requested,
            "episodes_resumed": self.episodes_resumed,
            "interrupted": self.interrupted,
            "journal": self.journal,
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
    # the twist dims the env actuates (limits [0, 0]: none, as Meta-World's rotation) get noise
    dims = np.flatnonzero(scale[:-1] > 0)
    scale = np.where(scale > 0, scale, 1.0)
    teleop = TeleopNoise(noise_regime(noise), scale, noise_stream_seed, dims=dims)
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
        pert_sq += float(np.sum(((executed - expert.action)[dims] / scale[dims]) ** 2))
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
        perturbation_rms=float(np.sqrt(pert_sq / max(1, t * len(dims)))),
    )


# -- parallel workers: each process builds its env once --------------------------------
_WORKER_ENV: Any = None


def _make_env(env_kwargs: dict[str, Any]) -> Any:
    from csp_sim.suites import make_env

    return make_env(**env_kwargs)


def _worker_init(env_kwargs: dict[str, Any]) -> None:
    global _WORKER_ENV
    ignore_interrupts()  # Ctrl-C is the parent's: it saves the journal, then ends the pool
    _WORKER_ENV = _make_env(env_kwargs)


def _worker_run(job: tuple[int, str, int]) -> EpisodeRecord:
    seed, noise, nseed = job
    return record_episode(_WORKER_ENV, seed, noise, nseed)


# -- the journal's episodes <-> records --------------------------------------------------
def _payload(rec: EpisodeRecord) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """A failed episode keeps only its metadata: a resume needs to know it was attempted."""
    meta = {
        "seed": rec.seed,
        "success": rec.success,
        "failure": rec.failure,
        "precision_error": rec.precision_error,
        "noise": rec.noise,
        "noise_stream_seed": rec.noise_stream_seed,
        "perturbation_rms": rec.perturbation_rms,
        "length": len(rec.actions),
    }
    if not rec.success:
        return {}, meta
    arrays = {"actions": rec.actions, "states": rec.states, "rewards": rec.rewards, "dones": rec.dones}
    arrays.update({f"obs/{k}": v for k, v in rec.obs.items()})
    return arrays, meta


def _free_space(path: Path) -> str:
    folder = path if path.is_dir() else path.parent
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return f"free space on {folder} unknown"
    return f"{free / 2**20:.1f} MiB free on {folder}"


def _write_failed(path: Path, err: int | None, text: str, journal: EpisodeJournal, kept: int) -> RecordError:
    what = os.strerror(err) if err in _FULL else text
    keep = (
        f"the {kept} finished episode(s) are kept in {journal.dir}: free space, then run the same"
        " command with --resume"
        if kept
        else "no episode had finished"
    )
    return RecordError(f"{path}: {what} ({_free_space(path)}); {keep}")


def _write_dataset(
    journal: EpisodeJournal, count: int, target: Path, fmt: str, header: dict[str, Any], demo: dict[str, Any]
) -> int:
    """Episodes ``0 .. count-1`` of the journal, the kept ones, as the dataset ``target``."""
    kept = 0
    with open_writer(target, format=fmt, **header) as writer:
        for i in range(count):
            arrays, meta = journal.read(i)
            if not meta["success"]:
                continue
            noise = {"regime": demo["noise"], "stream_seed": meta["noise_stream_seed"]}
            noise.update(meta["noise"] or {})
            writer.add(
                actions=arrays["actions"],
                states=arrays["states"],
                obs={k.removeprefix("obs/"): v for k, v in arrays.items() if k.startswith("obs/")},
                rewards=arrays["rewards"],
                dones=arrays["dones"],
                attrs={
                    "seed": meta["seed"],
                    "variant": demo["variant"],
                    "instruction": demo["instruction"],
                    "noise": json.dumps(noise),
                    "precision_error": meta["precision_error"],
                    "perturbation_rms": meta["perturbation_rms"],
                },
            )
            kept += 1
        writer.commit()
    return kept


def _child(conn: Any, log_fd: int, args: tuple[Any, ...]) -> None:
    # A forked copy of a process that runs other threads (a server's, a link's, a test
    # runner's) must not collect the garbage those threads left: a finalizer that joins a
    # thread that does not exist here hung the child forever. It lives a few seconds.
    gc.disable()
    os.dup2(log_fd, 2)  # HDF5's own complaints go to the parent's log, not the user's terminal
    try:
        conn.send(("ok", _write_dataset(*args)))
    except BaseException as exc:  # sent before the writer's clean-up, which may crash on a full disk
        err = exc.errno if isinstance(exc, OSError) else None
        conn.send(("error", err, str(exc).splitlines()[0] if str(exc) else type(exc).__name__))
        raise


_ERRNO_RE = re.compile(rb"errno = (\d+)")


def _log_file() -> int:
    """A file for the child's stderr that needs no disk (the disk may be what is full)."""
    if sys.platform == "linux":
        return os.memfd_create("csp-sim-write")
    return os.open(os.devnull, os.O_RDWR)


def _write_isolated(args: tuple[Any, ...]) -> tuple[str, Any, str]:
    """Run :func:`_write_dataset` in a child; ``("ok", kept, "")`` or ``("error", errno, text)``.

    A child that died without a word (HDF5 crashes in its clean-up after a failed write) is
    judged by what HDF5 printed: the last ``errno = N`` in its stderr.
    """
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    recv, send = ctx.Pipe(duplex=False)
    log_fd = _log_file()
    proc = ctx.Process(target=_child, args=(send, log_fd, args), name="csp-sim-write", daemon=True)
    try:
        proc.start()
        send.close()
        try:
            try:
                msg = recv.recv()
            except EOFError:
                msg = None
            proc.join()
        except BaseException:
            proc.terminate()
            proc.join()
            raise
        finally:
            recv.close()
        if msg is not None and msg[0] == "ok":
            return ("ok", msg[1], "")
        os.lseek(log_fd, 0, os.SEEK_SET)
        found = _ERRNO_RE.findall(os.read(log_fd, 1 << 20))
    finally:
        os.close(log_fd)
    err = int(found[-1]) if found else None
    if msg is None:
        return ("error", err, f"the writer process died (exit code {proc.exitcode})")
    return ("error", msg[1] if msg[1] is not None else err, msg[2])


def _publish(
    journal: EpisodeJournal,
    count: int,
    out: Path,
    fmt: str,
    header: dict[str, Any],
    demo: dict[str, Any],
    kept: int,
) -> None:
    """Assemble the journal's ``count`` episodes into ``out``, atomically.

    The dataset is built inside the journal folder (same file system as ``out``), so every
    temporary file of a failed attempt is removed with :meth:`EpisodeJournal.clean_partial`,
    whatever the writer named it, and a success is one rename.
    """
    target = journal.dir / ("assembled" if fmt == "lerobot" else "assembled.hdf5")
    journal.clean_partial()
    try:
        status, value, text = _write_isolated((journal, count, target, fmt, header, demo))
    except BaseException:
        journal.clean_partial()
        raise
    if status != "ok":
        journal.clean_partial()
        raise _write_failed(out, value, text, journal, kept)
    if fmt == "lerobot" and out.exists():  # a resumed run replaces its interrupted directory
        old = journal.dir / "previous"
        os.replace(out, old)
        os.replace(target, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(target, out)


def _resume_from(journal: EpisodeJournal, settings: RecordSettings, resume: bool, out: Path) -> int:
    """How many episodes a journal already holds (0 for a fresh run, which starts one)."""
    if journal.exists():
        try:
            n = len(journal.indices())
            diff = journal.settings().differences(settings)
        except JournalError as exc:
            raise RecordError(f"{exc}; delete {journal.dir} to start over") from None
        if not resume:
            raise RecordUsageError(
                f"{journal.dir} holds {n} episode(s) of an interrupted run of {out}: continue it"
                f" with --resume, or delete it to start over"
            )
        if diff:
            raise RecordUsageError(
                f"--resume: {journal.dir} was recorded with other settings: {'; '.join(diff)}"
            )
        return n
    if resume:
        raise RecordUsageError(
            f"--resume: nothing to resume for {out} (no {journal.dir}; a finished run keeps none):"
            " record more into another file with a --seed past the episodes it has"
        )
    if settings.format == "lerobot" and out.exists():
        raise RecordError(f"{out}: already exists")
    journal.start(settings)
    return 0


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
    resume: bool = False,
    suite: str = "csp",
) -> RecordSummary:
    """Attempt episodes ``0 .. episodes-1``; write the successful ones to ``out`` atomically.

    ``format`` ``hdf5`` writes the robomimic/LIBERO file; ``lerobot`` a LeRobotDataset v3.0
    directory (``csp_core.formats``), cameras as H.264 videos. Each finished episode is in the
    journal before the next one starts. On Ctrl-C / SIGTERM the demos so far are written to
    ``out`` and the summary says ``interrupted`` (the journal stays for ``resume``, which
    continues at the first episode not attempted, with the same settings). ``suite`` picks the
    simulation (:mod:`csp_sim.suites`: ``csp``, our own; ``metaworld``).
    """
    noise_regime(noise)  # validate before any work
    out = Path(out)
    env_kwargs = {
        "suite": suite,
        "task": task,
        "variant": variant,
        "cameras": tuple(cameras),
        "image_size": image_size,
    }
    probe = _make_env(env_kwargs)  # validates task/variant/cameras with the env's own errors
    probe_open = True
    try:
        from csp_sim.suites import get_suite

        env_args = get_suite(suite).env_args(probe)
        instruction = probe.instruction
        named = task if suite == "csp" else f"{suite}/{task}"  # a resume in another suite is refused
        settings = RecordSettings(named, probe.variant, noise, seed, tuple(cameras), image_size, format)
        journal = EpisodeJournal(out)
        resumed = _resume_from(journal, settings, resume, out)
        jobs = [(seed + i, noise, noise_seed(seed, i)) for i in range(resumed, episodes)]
        start = time.perf_counter()
        interrupted = False
        attempted = resumed

        def consume(rec: EpisodeRecord) -> None:
            nonlocal attempted
            try:
                journal.write(attempted, *_payload(rec))
            except OSError as exc:
                path = journal.dir / f"ep_{attempted:06d}.npz"
                raise _write_failed(path, exc.errno, str(exc), journal, attempted) from None
            attempted += 1
            if on_episode is not None:
                on_episode(rec)

        try:
            with terminate_as_interrupt():
                if workers <= 1 or len(jobs) < 4:
                    for job in jobs:
                        consume(record_episode(probe, *job))
                else:
                    probe.close()
                    probe_open = False
                    with mp.Pool(workers, initializer=_worker_init, initargs=(env_kwargs,)) as pool:
                        for rec in pool.imap(_worker_run, jobs):  # in order: the journal has no gaps
                            consume(rec)
        except KeyboardInterrupt:
            interrupted = True
    finally:
        if probe_open:
            probe.close()
    metas = [journal.meta(i) for i in range(attempted)]
    kept = [m for m in metas if m["success"]]
    if kept:
        header = {
            "env_args": env_args,
            "problem_info": {"language_instruction": instruction, "task": task, "variant": probe.variant},
            "attrs": {
                "noise": noise,
                "seed": seed,
                "episodes_attempted": attempted,
                "episodes_requested": episodes,
                "generator": "csp-sim record",
            },
        }
        demo = {"variant": probe.variant, "instruction": instruction, "noise": noise}
        with terminate_as_interrupt():
            _publish(journal, attempted, out, format, header, demo, len(kept))
    elif not interrupted:
        journal.remove()
        raise RuntimeError(
            f"the expert succeeded in none of {episodes} episodes of {task} "
            f"with noise {noise!r}; nothing written"
        )
    finished = attempted >= episodes
    if finished or attempted == 0:
        journal.remove()
    return RecordSummary(
        task=task,
        variant=probe.variant,
        instruction=instruction,
        noise=noise,
        episodes_attempted=attempted,
        episodes_kept=len(kept),
        out=str(out) if kept else "",
        seconds=time.perf_counter() - start,
        mean_length=float(np.mean([m["length"] for m in kept])) if kept else 0.0,
        precision_error_median=float(np.median([m["precision_error"] for m in kept])) if kept else None,
        failed_seeds=sorted(m["seed"] for m in metas if not m["success"]),
        episodes_requested=episodes,
        episodes_resumed=resumed,
        interrupted=interrupted,
        journal=None if finished or attempted == 0 else str(journal.dir),
    )
