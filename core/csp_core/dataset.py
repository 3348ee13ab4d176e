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

A dataset file is untrusted input, so the reader reads only what is in the file itself
and only what the file can hold (:func:`read_array`):

* an external link (``h5py.ExternalLink``) anywhere in the file is refused on open, a
  dataset with external raw storage (``external=``) or a virtual dataset (VDS) when read:
  each would make the file's "actions" the bytes of some other file;
* before a dataset is read, its declared size is checked against a memory budget
  (``max_array_bytes``, 2 GiB) and against the storage the file really holds for it: a
  contiguous dataset must have its bytes allocated, a chunked one may compress at most
  :data:`MAX_COMPRESSION_RATIO` (deflate's own bound) and no dataset claims more storage
  than the file's size. A 5 KB file declaring 100M rows is then an error, not 5 GB of RAM.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .contract import IMAGE_SUFFIX

__all__ = [
    "DEFAULT_IMAGE_FILTER",
    "IMAGE_FILTERS",
    "IMAGE_SUFFIX",
    "DatasetError",
    "DatasetFile",
    "DatasetWriter",
    "Demo",
    "camera_problem",
    "meant_as_camera",
    "read_array",
]


def meant_as_camera(key: str, arr: np.ndarray) -> bool:
    """An observation meant as a camera: named ``*_image`` or shaped ``(T, H, W, C)``.

    The one rule of every dataset reader (training, conversion to LeRobot): whether it *is* a
    valid image is :func:`camera_problem`'s question, so a float or single-channel camera is
    an error, never silently a low-dim vector of H*W*C numbers.
    """
    return key.endswith(IMAGE_SUFFIX) or np.ndim(arr) == 4


def camera_problem(key: str, arr: np.ndarray) -> str | None:
    """Why camera ``key`` is not a uint8 ``(T, H, W, 3)`` RGB sequence (None: it is)."""
    if arr.dtype == np.uint8 and arr.ndim == 4 and arr.shape[-1] == 3:
        return None
    return (
        f"{key} is a camera but has dtype {arr.dtype} and shape {tuple(arr.shape)};"
        " images must be uint8 (T, H, W, 3) RGB"
    )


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
#: The most one read of one dataset may allocate unless the caller says otherwise.
DEFAULT_MAX_ARRAY_BYTES = 2 * 1024**3
#: Declared bytes per stored byte a chunked dataset may claim: deflate cannot do better than
#: about 1032:1, lzf far less; beyond that the "data" is unallocated chunks or a forged index.
MAX_COMPRESSION_RATIO = 1100
#: Declared bytes that need no storage behind them (a small never-written dataset reads as
#: its fill value; anything larger must be in the file).
UNSTORED_BYTES_ALLOWED = 64 * 1024
#: A demo's own datasets; any other group in it is an extra group (:meth:`DatasetFile.groups`).
_RESERVED = ("obs", "actions", "states", "rewards", "dones")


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


def _refuse_external_links(h5: h5py.File, path: Path) -> None:
    """Raise on the first link that is neither a hard nor a soft link (an external link
    opens another file, a user-defined one does what its plugin says). Runs before any
    name is looked up: ``"data" in file`` already follows an external link."""

    def check(name: str, link: object) -> str | None:
        return None if isinstance(link, h5py.HardLink | h5py.SoftLink) else name

    bad = h5.visititems_links(check)
    if bad is not None:
        link = h5.get(bad, getlink=True)
        target = f" to {link.filename!r}:{link.path!r}" if isinstance(link, h5py.ExternalLink) else ""
        raise DatasetError(
            f"{path}: {bad} is an external link{target}; a dataset may only hold its own data: refused"
        )


def read_array(ds: h5py.Dataset, where: str, *, max_bytes: int, file_bytes: int) -> np.ndarray:
    """``ds[()]`` once the dataset is known to live in this file and to fit its budget.

    ``where`` names the dataset in errors (``file: demo_3/actions``); ``file_bytes`` is the
    file's size, the most storage any dataset in it can really have.
    """
    if not isinstance(ds, h5py.Dataset):
        raise DatasetError(f"{where} is a {type(ds).__name__}, not a dataset")
    if ds.is_virtual:
        raise DatasetError(f"{where} is a virtual dataset (its data lives in other files): refused")
    external = ds.external
    if external:
        files = ", ".join(sorted({str(e[0]) for e in external}))
        raise DatasetError(f"{where} uses external raw storage ({files}): refused")
    declared = math.prod(ds.shape or ()) * ds.dtype.itemsize
    shape = tuple(ds.shape or ())
    if declared > max_bytes:
        raise DatasetError(
            f"{where} declares {shape} {ds.dtype} = {declared} bytes, over the {max_bytes}-byte"
            " budget of one read: refused"
        )
    stored = int(ds.id.get_storage_size())
    if stored > file_bytes:
        raise DatasetError(
            f"{where} claims {stored} bytes of storage in a {file_bytes}-byte file"
            " (a forged chunk index): refused"
        )
    bound = stored if ds.chunks is None else stored * MAX_COMPRESSION_RATIO
    if declared > max(bound, UNSTORED_BYTES_ALLOWED):
        raise DatasetError(
            f"{where} declares {shape} {ds.dtype} = {declared} bytes but the file holds {stored} bytes"
            f" for it (at most {MAX_COMPRESSION_RATIO}:1 compressed): refused"
        )
    try:
        return np.asarray(ds[()])
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{where} is unreadable ({exc})") from None


class DatasetFile:
    """Read access to one dataset file. Use as a context manager or call :meth:`close`.

    ``max_array_bytes`` bounds what one read of one dataset may allocate (:func:`read_array`).
    """

    def __init__(
        self, path: str | os.PathLike[str], *, max_array_bytes: int = DEFAULT_MAX_ARRAY_BYTES
    ) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError(f"{self.path}: no such dataset file")
        self.max_array_bytes = int(max_array_bytes)
        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as exc:
            raise DatasetError(f"{self.path}: not a readable HDF5 file ({exc})") from None
        try:
            _refuse_external_links(self._h5, self.path)
        except BaseException:
            self._h5.close()
            raise
        self.file_bytes = os.path.getsize(self.path)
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

    def read(self, ds: h5py.Dataset, what: str) -> np.ndarray:
        """One dataset of this file through :func:`read_array` (``what``: ``demo_0/actions``)."""
        return read_array(
            ds, f"{self.path}: {what}", max_bytes=self.max_array_bytes, file_bytes=self.file_bytes
        )

    def load(self, name: str, obs_keys: Sequence[str] | None = None, *, require_states: bool = False) -> Demo:
        """Load one demo; ``obs_keys=None`` loads every observation key, ``[]`` none."""
        g = self._group(name)
        actions = np.asarray(self.read(self._dataset(name, "actions"), f"{name}/actions"), dtype=np.float64)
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
            states = np.asarray(self.read(g["states"], f"{name}/states"), dtype=np.float64)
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
            arr = self.read(g["obs"][key], f"{name}/obs/{key}")
            if arr.shape[0] != t:
                raise DatasetError(f"{self.path}: {name}/obs/{key} has {arr.shape[0]} rows, actions {t}")
            obs[key] = arr
        rewards = self.read(g["rewards"], f"{name}/rewards") if "rewards" in g else None
        dones = self.read(g["dones"], f"{name}/dones") if "dones" in g else None
        return Demo(name, actions, states, rewards, dones, obs, self.demo_attrs(name))

    def stored_dtype(self, name: str, key: str) -> np.dtype:
        """The dtype ``key`` (``actions``, ``states``) has in the file (load gives float64)."""
        return self._dataset(name, key).dtype

    def groups(self, name: str) -> dict[str, dict[str, np.ndarray]]:
        """The extra per-demo groups beside ``obs`` (a client rollout's ``client/``), each
        array read through :func:`read_array` like the demo's own."""
        out: dict[str, dict[str, np.ndarray]] = {}
        for gname, sub in self._group(name).items():
            if gname in _RESERVED or not isinstance(sub, h5py.Group):
                continue
            out[gname] = {
                k: self.read(v, f"{name}/{gname}/{k}") for k, v in sub.items() if isinstance(v, h5py.Dataset)
            }
        return out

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
        for group_name in groups or {}:
            if group_name in _RESERVED:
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
