"""Demonstrations -> training samples: one K-step action chunk per timestep.

Reads one or more dataset files (one per task, so several files = multi-task) through the
shared reader :class:`csp_core.dataset.DatasetFile`, so a robomimic/LIBERO file written by
another tool loads the same way as ours. Everything that can be wrong with the data is
checked here, once, with the file, demo and key in the message: mismatched action dims
across files, missing or inconsistent observation keys, NaN values, and a chunk length
longer than every episode.

Chunks past the end of an episode repeat the last action in *raw* action space
(:func:`csp_core.spectral.chunk_actions`); normalisation happens afterwards, so the padding
is never a zero in normalised space (which would be an invented motion).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.contract import ObservationField
from csp_core.dataset import DatasetError, DatasetFile, camera_problem, meant_as_camera
from csp_core.formats.convert import open_dataset
from csp_core.spectral import chunk_actions

PROPRIO_KEYS: tuple[str, ...] = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
CAMERA_KEYS: tuple[str, ...] = ("agentview_image", "robot0_eye_in_hand_image")
DEFAULT_OBS_KEYS: tuple[str, ...] = (*PROPRIO_KEYS, "object")

#: Named observation sets (``csp-train --obs NAME``). Only ``state`` reads the simulator's
#: privileged ``object`` vector; every other set is what a real arm has: cameras and
#: proprioception. ``agentview`` and ``wrist`` drop one camera (to measure what each adds),
#: ``proprio`` drops both (the blind baseline: what the policy can do without seeing).
OBS_PRESETS: dict[str, tuple[str, ...]] = {
    "state": DEFAULT_OBS_KEYS,
    "vision": (*CAMERA_KEYS, *PROPRIO_KEYS),
    "agentview": (CAMERA_KEYS[0], *PROPRIO_KEYS),
    "wrist": (CAMERA_KEYS[1], *PROPRIO_KEYS),
    "proprio": PROPRIO_KEYS,
}

__all__ = [
    "CAMERA_KEYS",
    "DEFAULT_OBS_KEYS",
    "OBS_PRESETS",
    "PROPRIO_KEYS",
    "DemoSet",
    "Episode",
    "SampleArrays",
    "StepBatches",
    "build_samples",
    "load_demos",
    "obs_preset",
    "random_shift",
    "split_by_episode",
    "step_loader",
]


def obs_preset(name: str) -> list[str]:
    """The keys of a named observation set; ``ValueError`` names the choices."""
    try:
        return list(OBS_PRESETS[name])
    except KeyError:
        raise ValueError(f"unknown observation set {name!r} (choose from {', '.join(OBS_PRESETS)})") from None


@dataclass
class Episode:
    file: str
    name: str
    actions: np.ndarray  # (T, A) float64
    obs: dict[str, np.ndarray]
    instruction: str

    def __len__(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class DemoSet:
    """All episodes of all files, with the layout they share."""

    episodes: list[Episode]
    obs_keys: list[ObservationField]
    action_dim: int
    instructions: list[str]  # distinct, in first-seen order; the language table's rows
    control_hz: float
    env_args: dict[str, Any]
    files: list[str]

    @property
    def state_keys(self) -> list[ObservationField]:
        return [o for o in self.obs_keys if not o.is_image]

    @property
    def image_keys(self) -> list[ObservationField]:
        return [o for o in self.obs_keys if o.is_image]

    def instruction_id(self, text: str) -> int:
        return self.instructions.index(text)


def _field(where: str, name: str, key: str, arr: np.ndarray) -> ObservationField:
    if meant_as_camera(key, arr):
        if why := camera_problem(f"{name}/obs/{key}", arr):
            raise DatasetError(f"{where}: {why}")
        return ObservationField(key, tuple(int(x) for x in arr.shape[1:]), "uint8")
    return ObservationField(key, tuple(int(x) for x in arr.shape[1:]), "float32")


def _instruction(f: DatasetFile, attrs: dict[str, Any]) -> str:
    """Per-demo instruction if the demo carries one, else the file's, else the task name.

    Two files without an instruction must still be told apart in a multi-task run, so an
    empty instruction falls back to the env/task name and then the file name.
    """
    for key in ("language_instruction", "instruction"):
        if attrs.get(key):
            return str(attrs[key])
    if f.instruction:
        return f.instruction
    for key in ("task", "env_name"):
        if f.env_args.get(key):
            return str(f.env_args[key])
    return f.path.stem


def load_demos(
    paths: Sequence[str | os.PathLike[str]],
    obs_keys: Sequence[str] | None = None,
    *,
    chunk: int | None = None,
) -> DemoSet:
    """Load every demo of every file; raise :class:`DatasetError` on the first problem."""
    if not paths:
        raise DatasetError("no dataset files given")
    keys = list(obs_keys) if obs_keys is not None else list(DEFAULT_OBS_KEYS)
    if not keys:
        raise DatasetError("no observation keys given")
    if len(set(keys)) != len(keys):
        raise DatasetError(f"observation keys repeat: {keys}")
    episodes: list[Episode] = []
    specs: dict[str, tuple[ObservationField, str]] = {}
    action_dim: tuple[int, str] | None = None
    control_hz: tuple[float, str] | None = None
    instructions: list[str] = []
    env_args: dict[str, Any] = {}
    for p in paths:
        with open_dataset(p) as f:  # an HDF5 file or a LeRobot v3 directory
            where = str(f.path)
            a_dim = f.action_dim()
            if action_dim is None:
                action_dim = (a_dim, where)
                env_args = dict(f.env_args)
            elif a_dim != action_dim[0]:
                raise DatasetError(
                    f"{where}: actions have {a_dim} dims but {action_dim[1]} has {action_dim[0]}"
                    " (all files of one run need the same action layout)"
                )
            hz = float(f.env_args.get("control_hz", 20.0))
            if control_hz is None:
                control_hz = (hz, where)
            elif abs(hz - control_hz[0]) > 1e-9:
                raise DatasetError(f"{where}: control_hz {hz} differs from {control_hz[1]} ({control_hz[0]})")
            for name in f.demo_names:
                demo = f.load(name, keys)
                if demo.actions.shape[1] != a_dim:
                    raise DatasetError(
                        f"{where}: {name}/actions has {demo.actions.shape[1]} dims, expected {a_dim}"
                    )
                obs: dict[str, np.ndarray] = {}
                for key in keys:
                    arr = demo.obs[key]
                    spec = _field(where, name, key, arr)
                    if not spec.is_image:
                        arr = np.asarray(arr, dtype=np.float32)
                        if arr.ndim == 1:
                            arr = arr[:, None]
                        if not np.all(np.isfinite(arr)):
                            step = int(np.argwhere(~np.isfinite(arr))[0, 0])
                            raise DatasetError(
                                f"{where}: {name}/obs/{key} has NaN or inf (first at step {step})"
                            )
                        spec = _field(where, name, key, arr)
                    if key not in specs:
                        specs[key] = (spec, f"{where}:{name}")
                    elif specs[key][0] != spec:
                        first, at = specs[key]
                        raise DatasetError(
                            f"{where}: {name}/obs/{key} has shape {spec.shape} ({spec.dtype}) but {at} has"
                            f" {first.shape} ({first.dtype})"
                        )
                    obs[key] = arr
                text = _instruction(f, demo.attrs)
                if text not in instructions:
                    instructions.append(text)
                episodes.append(Episode(where, name, demo.actions, obs, text))
    assert action_dim is not None and control_hz is not None
    if chunk is not None:
        longest = max(episodes, key=len)
        if chunk > len(longest):
            raise DatasetError(
                f"chunk length K={chunk} is longer than every episode"
                f" (longest: {longest.file} {longest.name}, {len(longest)} steps)"
            )
    return DemoSet(
        episodes=episodes,
        obs_keys=[specs[k][0] for k in keys],
        action_dim=action_dim[0],
        instructions=instructions,
        control_hz=control_hz[0],
        env_args=env_args,
        files=[str(Path(p)) for p in paths],
    )


def split_by_episode(demos: DemoSet, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Train / validation episode indices, drawn per file so every task is validated.

    Splitting by episode (not by sample) keeps the overlapping chunks of one demo on one
    side; a per-sample split would leak near-identical chunks into validation.
    """
    rng = np.random.default_rng(seed)
    by_file: dict[str, list[int]] = {}
    for i, ep in enumerate(demos.episodes):
        by_file.setdefault(ep.file, []).append(i)
    train: list[int] = []
    val: list[int] = []
    for idx in by_file.values():
        n_val = round(val_fraction * len(idx)) if len(idx) > 1 else 0
        if val_fraction > 0 and len(idx) > 1:
            n_val = max(1, min(n_val, len(idx) - 1))
        order = rng.permutation(len(idx))
        val += sorted(idx[j] for j in order[:n_val])
        train += sorted(idx[j] for j in order[n_val:])
    return sorted(train), sorted(val)


@dataclass
class SampleArrays:
    """One row per (episode, timestep): raw inputs and the raw K-step action chunk."""

    state: np.ndarray  # (N, F) float32, low-dim keys concatenated in key order
    images: dict[str, np.ndarray] = field(default_factory=dict)  # key -> (N, H, W, 3) uint8
    lang_id: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (N,)
    chunks: np.ndarray = field(default_factory=lambda: np.zeros((0, 1, 1), np.float32))  # (N, K, A)

    def __len__(self) -> int:
        return int(self.chunks.shape[0])


def build_samples(demos: DemoSet, episode_ids: Sequence[int], chunk: int) -> SampleArrays:
    """Every timestep of the given episodes as a training sample with its padded chunk."""
    states, chunks, langs = [], [], []
    images: dict[str, list[np.ndarray]] = {o.key: [] for o in demos.image_keys}
    state_keys = demos.state_keys
    for i in episode_ids:
        ep = demos.episodes[i]
        t = len(ep)
        if state_keys:
            states.append(np.concatenate([ep.obs[o.key].reshape(t, -1) for o in state_keys], axis=1))
        for o in demos.image_keys:
            images[o.key].append(ep.obs[o.key])
        chunks.append(np.stack([chunk_actions(ep.actions, chunk, s) for s in range(t)]).astype(np.float32))
        langs.append(np.full(t, demos.instruction_id(ep.instruction), dtype=np.int64))
    n = sum(len(demos.episodes[i]) for i in episode_ids)
    state = np.concatenate(states).astype(np.float32) if states else np.zeros((n, 0), np.float32)
    return SampleArrays(
        state=state,
        images={k: np.concatenate(v) for k, v in images.items()},
        lang_id=np.concatenate(langs) if langs else np.zeros(0, np.int64),
        chunks=np.concatenate(chunks) if chunks else np.zeros((0, chunk, demos.action_dim), np.float32),
    )


# -- batches for training: gathered and augmented in loader workers -------------------------
def random_shift(images: np.ndarray, pad: int, rng: np.random.Generator) -> np.ndarray:
    """DrQ's random shift: edge-pad each image by ``pad`` and crop it back at a random offset.

    ``(B, H, W, 3)`` uint8 in and out, the same size (so the exported graph's input size is
    the trained size); every sample draws its own offset in ``[-pad, pad]`` on both axes.
    """
    if pad <= 0:
        return images
    b, h, w, _ = images.shape
    padded = np.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    dy = rng.integers(0, 2 * pad + 1, b)
    dx = rng.integers(0, 2 * pad + 1, b)
    out = np.empty_like(images)
    for i in range(b):  # 64 slice copies beat one fancy index over (B, H, W) index arrays
        out[i] = padded[i, dy[i] : dy[i] + h, dx[i] : dx[i] + w]
    return out


class StepBatches:
    """Item ``step`` is the (rank's part of the) batch of that step, augmented.

    A pure function of ``(seed, step, rank)``: the indices come from ``order(step)`` (the
    trainer's seeded epoch permutation) and the random shift from a generator seeded with
    ``(seed, step, rank)``, so a resumed run and a run with a different number of loader
    workers see exactly the same batches. Given to a ``torch.utils.data.DataLoader`` with
    ``batch_size=None`` so that gathering, augmentation and the uint8 -> tensor hand-off run
    in its worker processes while the main process trains.
    """

    def __init__(
        self,
        samples: SampleArrays,
        targets: dict[str, np.ndarray],
        order: Any,
        *,
        seed: int,
        rank: int = 0,
        world: int = 1,
        shift: int = 0,
    ) -> None:
        self.samples, self.targets, self.order = samples, targets, order
        self.seed, self.rank, self.world, self.shift = seed, rank, world, shift

    def batch(self, idx: np.ndarray, rng: np.random.Generator | None) -> dict[str, Any]:
        import torch

        s = self.samples
        images = []
        for arr in s.images.values():
            x = arr[idx]
            if rng is not None:
                x = random_shift(x, self.shift, rng)
            images.append(torch.from_numpy(x))
        return {
            "state": torch.from_numpy(s.state[idx]),
            "images": images,
            "lang_id": torch.from_numpy(s.lang_id[idx]),
            "targets": {k: torch.from_numpy(v[idx]) for k, v in self.targets.items()},
        }

    def __getitem__(self, step: int) -> dict[str, Any]:
        idx = np.asarray(self.order(int(step)))[self.rank :: self.world]
        rng = np.random.default_rng([self.seed, int(step), self.rank, 0xA06]) if self.shift > 0 else None
        return self.batch(idx, rng)


def _worker_init(_: int) -> None:
    import torch

    torch.set_num_threads(1)  # a loader worker gathers and shifts; torch threads would fight the trainer


def step_loader(batches: StepBatches, steps: range, *, workers: int, prefetch: int, pin: bool) -> Any:
    """Iterate the batches of ``steps`` in order; ``workers=0`` builds them in-process."""
    from torch.utils.data import DataLoader

    if workers <= 0:
        return (batches[s] for s in steps)
    return iter(
        DataLoader(
            batches,  # type: ignore[arg-type]
            batch_size=None,
            sampler=steps,  # type: ignore[arg-type]
            num_workers=workers,
            prefetch_factor=max(1, prefetch),
            pin_memory=pin,
            worker_init_fn=_worker_init,
            multiprocessing_context="fork",
        )
    )
