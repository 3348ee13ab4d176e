"""Demonstration files in the robomimic / LIBERO HDF5 layout (docs/interfaces.md §3).

One file per task::

    data                      attrs: env_args (JSON), total, problem_info (JSON)
    data/demo_<i>             attrs: num_samples (+ ours: seed, variant, noise JSON, success)
        actions   (T, A)      executed actions (first 6: twist, last: gripper)
        states    (T, S)      full sim state before each action, for exact replay
        rewards   (T,)  dones (T,)
        obs/<key> (T, ...)    low-dim arrays and (T, H, W, 3) uint8 images

The writer never leaves a half-written file behind: it writes ``<out>.<pid>.tmp`` next to
the target and renames it over the target only when :meth:`DatasetWriter.commit` runs.
The reader accepts files written by other tools (robomimic, converted LIBERO) and reports
problems as :class:`DatasetError` with the file, demo and key in the message.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

__all__ = [
    "DEFAULT_IMAGE_FILTER",
    "IMAGE_FILTERS",
    "IMAGE_SUFFIX",
    "DatasetError",
    "DatasetFile",
    "DatasetWriter",
    "Demo",
]

IMAGE_SUFFIX = "_image"

#: HDF5 filters for image datasets, all built into h5py (no plugin: any robomimic/LIBERO
#: reader opens the file): name -> ``create_dataset`` keyword arguments.
IMAGE_FILTERS: dict[str, dict[str, Any]] = {
    "none": {},
    "lzf": {"compression": "lzf"},
    "gzip1": {"compression": "gzip", "compression_opts": 1},
    "gzip4": {"compression": "gzip", "compression_opts": 4},
    "gzip9": {"compression": "gzip", "compression_opts": 9},
}
#: Chosen by measurement (``bench/bench_vision_data.py filters``, README): see the table there.
DEFAULT_IMAGE_FILTER = "gzip4"
_DEMO_RE = re.compile(r"^demo_(\d+)$")


class DatasetError(ValueError):
    """A dataset file is missing, corrupt or does not follow the layout."""


@dataclass
class Demo:
    """One demonstration, loaded into memory."""

    name: str
    actions: np.ndarray
    states: np.ndarray | None
    rewards: np.ndarray | None
    dones: np.ndarray | None
    obs: dict[str, np.ndarray] = field(default_factory=dict)
    attrs: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])


def _json_attr(group: h5py.Group, key: str, path: Path) -> dict[str, Any]:
    if key not in group.attrs:
        return {}
    raw = group.attrs[key]
    if isinstance(raw, bytes):
        raw = raw.decode()
    try:
        value = json.loads(raw)
    except (TypeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: data attr {key!r} is not valid JSON ({exc})") from None
    if not isinstance(value, dict):
        raise DatasetError(f"{path}: data attr {key!r} must be a JSON object")
    return value


def _attr_value(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


class DatasetFile:
    """Read access to one dataset file. Use as a context manager or call :meth:`close`."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError(f"{self.path}: no such dataset file")
        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as exc:
            raise DatasetError(f"{self.path}: not a readable HDF5 file ({exc})") from None
        if "data" not in self._h5 or not isinstance(self._h5["data"], h5py.Group):
            self._h5.close()
            raise DatasetError(f"{self.path}: no 'data' group (not a robomimic/LIBERO-layout file)")
        self._data: h5py.Group = self._h5["data"]
        self.env_args = _json_attr(self._data, "env_args", self.path)
        self.problem_info = _json_attr(self._data, "problem_info", self.path)
        names = [n for n in self._data if _DEMO_RE.match(n)]
        self.demo_names: list[str] = sorted(names, key=lambda n: int(_DEMO_RE.match(n).group(1)))  # type: ignore[union-attr]
        if not self.demo_names:
            self._h5.close()
            raise DatasetError(f"{self.path}: 'data' holds no demo_<i> groups")

    # -- metadata -------------------------------------------------------------------------
    @property
    def instruction(self) -> str:
        """The language instruction (``problem_info.language_instruction``), or ''."""
        text = self.problem_info.get("language_instruction", "")
        return " ".join(text) if isinstance(text, list) else str(text)

    @property
    def attrs(self) -> dict[str, Any]:
        return {k: _attr_value(v) for k, v in self._data.attrs.items()}

    def demo_attrs(self, name: str) -> dict[str, Any]:
        return {k: _attr_value(v) for k, v in self._group(name).attrs.items()}

    def obs_keys(self, name: str | None = None) -> list[str]:
        g = self._group(name or self.demo_names[0])
        return sorted(g["obs"].keys()) if "obs" in g else []

    def action_dim(self) -> int:
        return int(self._dataset(self.demo_names[0], "actions").shape[1])

    # -- data -----------------------------------------------------------------------------
    def _group(self, name: str) -> h5py.Group:
        if name not in self._data:
            raise DatasetError(f"{self.path}: no demo {name!r}")
        return self._data[name]

    def _dataset(self, name: str, key: str) -> h5py.Dataset:
        g = self._group(name)
        if key not in g:
            raise DatasetError(f"{self.path}: {name} has no {key!r}")
        return g[key]

    def load(self, name: str, obs_keys: Sequence[str] | None = None, *, require_states: bool = False) -> Demo:
        """Load one demo; ``obs_keys=None`` loads every observation key, ``[]`` none."""
        g = self._group(name)
        try:
            actions = np.asarray(self._dataset(name, "actions")[()], dtype=np.float64)
        except OSError as exc:
            raise DatasetError(f"{self.path}: {name}/actions is unreadable ({exc})") from None
        if actions.ndim != 2 or actions.shape[0] == 0:
            raise DatasetError(
                f"{self.path}: {name}/actions must be a non-empty (T, A) array, got {actions.shape}"
            )
        if not np.all(np.isfinite(actions)):
            bad = int(np.argwhere(~np.isfinite(actions))[0, 0])
            raise DatasetError(f"{self.path}: {name}/actions has NaN or inf (first at step {bad})")
        t = actions.shape[0]
        states = None
        if "states" in g:
            states = np.asarray(g["states"][()], dtype=np.float64)
            if states.shape[0] != t:
                raise DatasetError(f"{self.path}: {name}/states has {states.shape[0]} rows, actions {t}")
        elif require_states:
            raise DatasetError(f"{self.path}: {name} has no 'states' (needed for replay)")
        obs: dict[str, np.ndarray] = {}
        if obs_keys is None:
            keys: Sequence[str] = sorted(g["obs"].keys()) if "obs" in g else []
        else:
            keys = obs_keys
        for key in keys:
            if "obs" not in g or key not in g["obs"]:
                have = ", ".join(sorted(g["obs"].keys())) if "obs" in g else "none"
                raise DatasetError(f"{self.path}: {name} has no observation {key!r} (has: {have})")
            arr = g["obs"][key][()]
            if arr.shape[0] != t:
                raise DatasetError(f"{self.path}: {name}/obs/{key} has {arr.shape[0]} rows, actions {t}")
            obs[key] = arr
        rewards = np.asarray(g["rewards"][()]) if "rewards" in g else None
        dones = np.asarray(g["dones"][()]) if "dones" in g else None
        return Demo(name, actions, states, rewards, dones, obs, self.demo_attrs(name))

    def __iter__(self) -> Iterator[Demo]:
        for name in self.demo_names:
            yield self.load(name)

    def __len__(self) -> int:
        return len(self.demo_names)

    def close(self) -> None:
        self._h5.close()

    def __enter__(self) -> DatasetFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DatasetWriter:
    """Write demos to ``out`` atomically; call :meth:`commit` to publish the file.

    Leaving the ``with`` block without :meth:`commit` (e.g. on an exception or Ctrl-C)
    removes the temporary file and leaves any existing ``out`` untouched.
    """

    def __init__(
        self,
        out: str | os.PathLike[str],
        *,
        env_args: Mapping[str, Any],
        problem_info: Mapping[str, Any],
        attrs: Mapping[str, Any] | None = None,
        image_filter: str = DEFAULT_IMAGE_FILTER,
    ) -> None:
        if image_filter not in IMAGE_FILTERS:
            choices = ", ".join(IMAGE_FILTERS)
            raise DatasetError(f"unknown image filter {image_filter!r} (choose from {choices})")
        self.out = Path(out)
        if self.out.parent and not self.out.parent.exists():
            raise DatasetError(f"{self.out}: directory {self.out.parent} does not exist")
        self._tmp = self.out.with_name(f".{self.out.name}.{os.getpid()}.tmp")
        self._h5 = h5py.File(self._tmp, "w")
        self._data = self._h5.create_group("data")
        self._data.attrs["env_args"] = json.dumps(dict(env_args))
        self._data.attrs["problem_info"] = json.dumps(dict(problem_info))
        for k, v in (attrs or {}).items():
            self._data.attrs[k] = v
        self._image_filter = IMAGE_FILTERS[image_filter]
        self.count = 0
        self._total = 0
        self._closed = False

    def add(
        self,
        *,
        actions: np.ndarray,
        states: np.ndarray | None,
        obs: Mapping[str, np.ndarray],
        rewards: np.ndarray | None = None,
        dones: np.ndarray | None = None,
        attrs: Mapping[str, Any] | None = None,
        groups: Mapping[str, Mapping[str, np.ndarray]] | None = None,
    ) -> str:
        """Append one demo as ``demo_<count>``; returns its name.

        ``groups`` adds extra per-demo groups beside ``obs`` (e.g. a robot client's received
        chunks and timing); readers that do not know them ignore them.
        """
        a = np.asarray(actions)
        t = a.shape[0]
        # validate everything before writing anything: a rejected demo leaves no trace
        for key, value in obs.items():
            if np.shape(value)[0] != t:
                raise DatasetError(f"obs {key!r} has {np.shape(value)[0]} rows, actions {t}")
        reserved = {"obs", "actions", "states", "rewards", "dones"}
        for group_name in groups or {}:
            if group_name in reserved:
                raise DatasetError(f"extra group {group_name!r} collides with the demo layout")
        name = f"demo_{self.count}"
        g = self._data.create_group(name)
        g.attrs["num_samples"] = t
        for k, v in (attrs or {}).items():
            g.attrs[k] = v
        g.create_dataset("actions", data=a)
        if states is not None:
            g.create_dataset("states", data=np.asarray(states))
        g.create_dataset("rewards", data=np.zeros(t) if rewards is None else np.asarray(rewards))
        done = np.zeros(t, dtype=np.int64) if dones is None else np.asarray(dones)
        g.create_dataset("dones", data=done)
        og = g.create_group("obs")
        for key, value in obs.items():
            arr = np.asarray(value)
            if arr.dtype == np.uint8 and arr.ndim == 4:
                # one chunk per frame: a training batch reads random frames, and a frame is
                # then exactly one chunk to read and decode, never a neighbour's too
                og.create_dataset(key, data=arr, chunks=(1, *arr.shape[1:]), **self._image_filter)
            else:
                og.create_dataset(key, data=arr)
        for group_name, arrays in (groups or {}).items():
            eg = g.create_group(group_name)
            for key, value in arrays.items():
                eg.create_dataset(key, data=np.asarray(value))
        self.count += 1
        self._total += t
        return name

    def commit(self) -> Path:
        """Finish the file and atomically move it to ``out``."""
        self._data.attrs["total"] = self._total
        self._h5.close()
        self._closed = True
        os.replace(self._tmp, self.out)
        return self.out

    def abort(self) -> None:
        if not self._closed:
            self._h5.close()
            self._closed = True
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        if not self._closed:
            self.abort()
