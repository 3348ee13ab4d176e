"""The robomimic / LIBERO HDF5 layout (docs/interfaces.md §3) <-> LeRobotDataset v3.0.

One mapping, used both ways and by the drop-in reader and writer below:

============================  =====================================  ==========================
HDF5 (``data/demo_<i>/``)     LeRobot v3 feature                     notes
============================  =====================================  ==========================
``actions (T, A)``            ``action`` [A]                         names from ``action_layout``
``obs/<cam>_image``           ``observation.images.<cam>`` video     H.264 MP4, lossy
``obs/<key>`` (low-dim)       ``observation.<key>`` [n]              dtype kept (exact)
(all low-dim obs)             ``observation.state`` [sum n] float32  derived, for LeRobot policies
``states (T, S)``             ``sim.state`` [S]                      the sim state for replay
``rewards``, ``dones``        ``next.reward``, ``next.done``         dtype kept
``<group>/<key>`` (T rows)    ``<group>.<key>``                      e.g. ``client.planned``
============================  =====================================  ==========================

The language instruction of each demo (its ``language_instruction`` / ``instruction`` attr,
else the file's ``problem_info.language_instruction``, else the env name, else the file
name: the rule ``csp-train`` uses) becomes the episode's task. The episode table gains
``seed`` and ``noise`` columns (the sim seed and the teleoperation noise parameters drawn for
the episode) and ``csp/attrs`` (every demo attr, JSON), ``csp/source`` (file and demo).
``meta/csp.json`` keeps what LeRobot has no place for: each source file's ``env_args``,
``problem_info`` and ``data`` attrs, the feature <-> HDF5 key map with original shapes and
dtypes, and per-demo arrays that are not per frame (a client rollout's received chunks),
so a dataset converted back is the original file, arrays identical, images within codec loss.

A LeRobot dataset written elsewhere (no ``meta/csp.json``) maps back by name:
``observation.images.X`` -> ``obs/X_image``, ``observation.X`` -> ``obs/X``, ``action`` ->
``actions``, ``next.reward`` / ``next.done`` -> ``rewards`` / ``dones``, ``fps`` ->
``env_args.control_hz``, tasks -> instructions.

:func:`open_dataset` and :func:`open_writer` pick the format by path, so the sim, the
trainer and the client read and write both with one call.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.dataset import (
    _RESERVED,
    IMAGE_SUFFIX,
    DatasetError,
    DatasetFile,
    DatasetWriter,
    Demo,
    _attr_value,
    camera_problem,
    meant_as_camera,
)
from csp_core.formats.lerobot import (
    INFO_PATH,
    NUMERIC_DTYPES,
    LeRobotDataset,
    LeRobotFormatError,
    LeRobotWriter,
    is_lerobot_dir,
)

__all__ = [
    "CSP_META_PATH",
    "LeRobotDemoFile",
    "LeRobotDemoWriter",
    "hdf5_to_lerobot",
    "lerobot_to_hdf5",
    "open_dataset",
    "open_writer",
]

CSP_META_PATH = "meta/csp.json"


def _cam_name(key: str) -> str:
    return key[: -len(IMAGE_SUFFIX)] if key.endswith(IMAGE_SUFFIX) else key


def _json_default(o: Any) -> Any:
    v = _attr_value(o)
    if v is o:
        raise TypeError(f"{type(o).__name__} is not JSON serialisable")
    return v


def _instruction(
    attrs: Mapping[str, Any], problem_info: Mapping[str, Any], env_args: Mapping[str, Any], stem: str
) -> str:
    for key in ("language_instruction", "instruction"):
        if attrs.get(key):
            return str(attrs[key])
    text = problem_info.get("language_instruction", "")
    text = " ".join(text) if isinstance(text, list) else str(text)
    if text:
        return text
    for key in ("task", "env_name"):
        if env_args.get(key):
            return str(env_args[key])
    return stem


def _action_names(env_args: Mapping[str, Any], a: int) -> list[str] | None:
    layout = env_args.get("action_layout")
    names = layout.get("dims") if isinstance(layout, dict) else layout
    if isinstance(names, list) and len(names) == a and all(isinstance(n, str) for n in names):
        return list(names)
    return None


class LeRobotDemoWriter:
    """:class:`csp_core.dataset.DatasetWriter`'s interface, writing a LeRobot v3 directory.

    ``add()`` takes the same arguments (actions, states, obs, rewards, dones, attrs, groups);
    the first demo fixes the features. ``commit()`` publishes the directory atomically.
    """

    def __init__(
        self,
        out: str | os.PathLike[str],
        *,
        env_args: Mapping[str, Any],
        problem_info: Mapping[str, Any],
        attrs: Mapping[str, Any] | None = None,
        image_filter: str | None = None,  # accepted for DatasetWriter compatibility; unused
        codec: str = "h264",
        crf: int | None = None,
        threads: int = 1,
        state: bool = True,
        overwrite: bool = False,
        frame_groups: Mapping[str, Sequence[str]] | None = None,
        **limits: Any,
    ) -> None:
        """``frame_groups`` names, per extra group, the arrays that have one row per frame
        (columns of the dataset); the group's other arrays go to ``meta/csp_extras.npz``.
        Without it the first demo decides by length, which a per-chunk array that happens to
        have one row per tick in that demo would fool."""
        self.out = Path(out)
        if not self.out.parent.exists():
            raise DatasetError(f"{self.out}: directory {self.out.parent} does not exist")
        if self.out.exists() and not overwrite:
            raise DatasetError(f"{self.out}: already exists")
        self.env_args = dict(env_args)
        self.problem_info = dict(problem_info)
        self.data_attrs = {k: _attr_value(v) for k, v in (attrs or {}).items()}
        hz = float(self.env_args.get("control_hz", 20))
        if not hz.is_integer():
            raise DatasetError(f"{self.out}: control_hz {hz} is not an integer; LeRobot v3 needs integer fps")
        self.fps = int(hz)
        self._opts = {"codec": codec, "crf": crf, "threads": threads, "overwrite": overwrite, **limits}
        self._frame_groups = None if frame_groups is None else {g: set(k) for g, k in frame_groups.items()}
        self.state = state
        self._w: LeRobotWriter | None = None
        self._map: dict[str, dict[str, Any]] = {}
        self._low: list[str] = []
        self._extras: dict[str, dict[str, np.ndarray]] = {}
        self._sources: list[dict[str, Any]] = [
            {
                "file": self.out.name,
                "env_args": self.env_args,
                "problem_info": self.problem_info,
                "attrs": self.data_attrs,
            }
        ]
        self._source = 0
        self.count = 0
        self._closed = False

    def add_source(
        self,
        file: str,
        env_args: Mapping[str, Any],
        problem_info: Mapping[str, Any],
        attrs: Mapping[str, Any],
    ) -> None:
        """The demos added next come from another file (a multi-file conversion)."""
        entry = {
            "file": file,
            "env_args": dict(env_args),
            "problem_info": dict(problem_info),
            "attrs": dict(attrs),
        }
        if self.count == 0 and len(self._sources) == 1:
            self._sources[0] = entry
        else:
            self._sources.append(entry)
        self._source = len(self._sources) - 1

    def _features(
        self,
        actions: np.ndarray,
        states: np.ndarray | None,
        obs: Mapping[str, np.ndarray],
        rewards: Any,
        dones: Any,
        groups: Mapping[str, Mapping[str, np.ndarray]],
    ) -> dict:
        env_args = self._sources[self._source]["env_args"]
        feats: dict[str, dict[str, Any]] = {}
        t = actions.shape[0]

        def vec(name: str, src: str, arr: np.ndarray, names: list[str] | None = None) -> None:
            per = arr.shape[1:]
            n = int(np.prod(per)) if per else 1
            feats[name] = {"dtype": arr.dtype.name, "shape": [n], "names": names}
            self._map[name] = {"hdf5": src, "shape": list(per), "dtype": arr.dtype.name}

        vec("action", "actions", actions, _action_names(env_args, actions.shape[1]))
        for key in sorted(obs):
            arr = np.asarray(obs[key])
            if meant_as_camera(key, arr):
                if why := camera_problem(f"obs/{key}", arr):
                    raise DatasetError(why)
                name = f"observation.images.{_cam_name(key)}"
                feats[name] = {
                    "dtype": "video",
                    "shape": list(arr.shape[1:]),
                    "names": ["height", "width", "channels"],
                }
                self._map[name] = {"hdf5": f"obs/{key}", "shape": list(arr.shape[1:]), "dtype": "uint8"}
            else:
                if arr.dtype.kind not in "biuf":
                    raise DatasetError(f"obs {key!r} has dtype {arr.dtype}; only numbers and images convert")
                vec(f"observation.{key}", f"obs/{key}", arr)
                self._low.append(key)
        if self.state and self._low:
            names = []
            for key in self._low:
                n = int(np.prod(np.shape(obs[key])[1:])) if np.ndim(obs[key]) > 1 else 1
                names += [key] if n == 1 else [f"{key}.{i}" for i in range(n)]
            feats["observation.state"] = {"dtype": "float32", "shape": [len(names)], "names": names}
            self._map["observation.state"] = {"derived": self._low}
        if states is not None:
            vec("sim.state", "states", np.asarray(states))
        vec("next.reward", "rewards", np.zeros(t) if rewards is None else np.asarray(rewards))
        vec("next.done", "dones", np.zeros(t, np.int64) if dones is None else np.asarray(dones))
        for g, arrays in groups.items():
            for key, value in arrays.items():
                arr = np.asarray(value)
                if self._frame_groups is not None:
                    if key not in self._frame_groups.get(g, ()):
                        continue
                    if arr.ndim < 1 or arr.shape[0] != t or arr.dtype.kind not in "biuf":
                        raise DatasetError(f"{g}/{key} is declared per frame but is {arr.dtype} {arr.shape}")
                elif not (arr.ndim >= 1 and arr.shape[0] == t and arr.dtype.kind in "biuf"):
                    continue
                vec(f"{g}.{key}", f"{g}/{key}", arr)
        return feats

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
        source_demo: str | None = None,
    ) -> str:
        """Append one demo as episode ``count``; returns ``demo_<count>`` (as DatasetWriter)."""
        a = np.asarray(actions)
        if a.ndim != 2 or a.shape[0] == 0:
            raise DatasetError(f"actions must be a non-empty (T, A) array, got {a.shape}")
        t = a.shape[0]
        groups = dict(groups or {})
        for g in groups:
            if g in _RESERVED:
                raise DatasetError(f"extra group {g!r} collides with the demo layout")
        for key, value in obs.items():
            if np.shape(value)[0] != t:
                raise DatasetError(f"obs {key!r} has {np.shape(value)[0]} rows, actions {t}")
        if states is not None and np.shape(states)[0] != t:
            raise DatasetError(f"states has {np.shape(states)[0]} rows, actions {t}")
        if self._w is None:
            feats = self._features(a, states, obs, rewards, dones, groups)
            src = self._sources[self._source]
            robot = src["env_args"].get("robot") or src["env_args"].get("type")
            self._w = LeRobotWriter(self.out, fps=self.fps, features=feats, robot_type=robot, **self._opts)
        data: dict[str, np.ndarray] = {}
        extras: dict[str, np.ndarray] = {}
        arrays = {"actions": a, "states": states, "rewards": np.zeros(t) if rewards is None else rewards}
        arrays["dones"] = np.zeros(t, np.int64) if dones is None else dones
        arrays.update({f"obs/{k}": v for k, v in obs.items()})
        for g, d in groups.items():
            arrays.update({f"{g}/{k}": v for k, v in d.items()})
        used: set[str] = set()
        for name, m in self._map.items():
            if "derived" in m:
                continue
            src_arr = arrays.get(m["hdf5"])
            if src_arr is None:
                raise DatasetError(f"demo {self.count}: {m['hdf5']} is missing (the first demo had it)")
            arr = np.asarray(src_arr)
            if arr.shape[:1] != (t,):
                raise DatasetError(
                    f"demo {self.count}: {m['hdf5']} has {arr.shape[0] if arr.ndim else 0} rows, not one per"
                    f" frame ({t}); if it is not per frame, leave it out of frame_groups"
                )
            if list(arr.shape[1:]) != m["shape"] or arr.dtype.name != m["dtype"]:
                raise DatasetError(
                    f"demo {self.count}: {m['hdf5']} is {arr.dtype} {list(arr.shape[1:])}, the first demo's"
                    f" {m['dtype']} {m['shape']}"
                )
            data[name] = arr if self._w.features[name]["dtype"] == "video" else arr.reshape(t, -1)
            used.add(m["hdf5"])
        for path, v in arrays.items():
            if v is not None and path not in used and path.split("/")[0] not in ("obs",):
                extras[path] = np.asarray(v)
        unknown = [k for k in obs if f"obs/{k}" not in used]
        if unknown:
            raise DatasetError(f"demo {self.count}: observations {unknown} were not in the first demo")
        if "observation.state" in self._map:
            data["observation.state"] = np.concatenate(
                [
                    np.asarray(obs[k], np.float32).reshape(t, -1)
                    for k in self._map["observation.state"]["derived"]
                ],
                axis=1,
            )
        dattrs = {k: _attr_value(v) for k, v in (attrs or {}).items()}
        src = self._sources[self._source]
        task = _instruction(dattrs, src["problem_info"], src["env_args"], Path(src["file"]).stem)
        seed = dattrs.get("seed")
        noise = dattrs.get("noise")
        meta = {
            "seed": int(seed) if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) else None,
            "noise": noise if isinstance(noise, str) else (json.dumps(noise) if noise is not None else None),
            "csp/attrs": json.dumps(dattrs, default=_json_default),
            "csp/source": json.dumps({"file": self._source, "demo": source_demo or f"demo_{self.count}"}),
        }
        try:
            self._w.add_episode(data, task, meta)
        except LeRobotFormatError as exc:
            raise DatasetError(f"{self.out}: {exc}") from None
        if extras:
            self._extras[str(self.count)] = extras
        self.count += 1
        return f"demo_{self.count - 1}"

    def commit(self) -> Path:
        if self._w is None:
            self._closed = True
            raise DatasetError(f"{self.out}: no demos were added")
        meta = {
            "version": 1,
            "sources": self._sources,
            "features": self._map,
            "data_attrs": self.data_attrs,
        }
        self._w.add_file(CSP_META_PATH, json.dumps(meta, indent=2, default=_json_default).encode())
        if self._extras:
            import io

            buf = io.BytesIO()
            np.savez(
                buf, **{f"{ep}|{path}": arr for ep, d in self._extras.items() for path, arr in d.items()}
            )
            self._w.add_file("meta/csp_extras.npz", buf.getvalue())
        self._closed = True
        return self._w.finalize()

    def abort(self) -> None:
        self._closed = True
        if self._w is not None:
            self._w.abort()

    def __enter__(self) -> LeRobotDemoWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        if not self._closed:
            self.abort()


class LeRobotDemoFile:
    """:class:`csp_core.dataset.DatasetFile`'s interface over a LeRobot v3 directory, so every
    reader of demos (``csp-train``, ``csp-sim spectrum``, ...) takes either format.

    Demos are ``demo_<episode_index>``; images are decoded from the videos when asked for.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.ds = LeRobotDataset(self.path)
        raw = self.ds.read_extra(CSP_META_PATH)
        try:
            self.meta: dict[str, Any] = json.loads(raw) if raw else {}
        except json.JSONDecodeError as exc:
            raise LeRobotFormatError(f"{self.path / CSP_META_PATH}: not valid JSON ({exc})") from None
        sources = self.meta.get("sources") or [{}]
        self.env_args: dict[str, Any] = dict(sources[0].get("env_args") or {})
        self.problem_info: dict[str, Any] = dict(sources[0].get("problem_info") or {})
        if not self.meta:
            self.env_args = {"env_name": self.ds.info.get("robot_type") or self.path.name, "type": "lerobot"}
            if len(self.ds.tasks) == 1:
                self.problem_info = {"language_instruction": self.ds.tasks[0]}
        self.env_args.setdefault("control_hz", self.ds.fps)
        self.map: dict[str, dict[str, Any]] = self.meta.get("features") or self._derive_map()
        self.demo_names = [f"demo_{i}" for i in range(len(self.ds))]
        self._extras: dict[str, np.ndarray] | None = None

    def _derive_map(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for name, ft in self.ds.features.items():
            shape = list(ft["shape"])
            if name == "action":
                out[name] = {"hdf5": "actions", "shape": shape}
            elif name.startswith("observation.images.") and ft["dtype"] == "video":
                out[name] = {
                    "hdf5": f"obs/{name[len('observation.images.') :]}{IMAGE_SUFFIX}",
                    "shape": shape,
                }
            elif name.startswith("observation.") and ft["dtype"] not in ("video", "image", "string"):
                out[name] = {"hdf5": f"obs/{name[len('observation.') :]}", "shape": shape}
            elif name == "next.reward":
                out[name] = {"hdf5": "rewards", "shape": []}
            elif name == "next.done":
                out[name] = {"hdf5": "dones", "shape": []}
        if "action" not in out:
            raise LeRobotFormatError(f"{self.path / INFO_PATH}: no 'action' feature")
        return out

    @property
    def instruction(self) -> str:
        text = self.problem_info.get("language_instruction", "")
        return " ".join(text) if isinstance(text, list) else str(text)

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.meta.get("data_attrs") or {})

    def _index(self, name: str) -> int:
        if name not in self.demo_names:
            raise DatasetError(f"{self.path}: no demo {name!r}")
        return int(name.split("_")[1])

    def demo_attrs(self, name: str) -> dict[str, Any]:
        ep = self.ds.episodes[self._index(name)]
        raw = ep.get("csp/attrs")
        if raw:
            return json.loads(raw)
        tasks = ep.get("tasks") or []
        return {"instruction": tasks[0] if tasks else "", "num_samples": int(ep["length"])}

    def _obs_map(self) -> dict[str, str]:
        return {m["hdf5"][4:]: f for f, m in self.map.items() if m.get("hdf5", "").startswith("obs/")}

    def obs_keys(self, name: str | None = None) -> list[str]:
        return sorted(self._obs_map())

    def action_dim(self) -> int:
        return int(self.ds.features["action"]["shape"][0])

    def _restore(self, feature: str, arr: np.ndarray) -> np.ndarray:
        """A column back to its HDF5 shape and dtype, as ``meta/csp.json`` records them; that
        file is content too, so the dtype must be a number type (never ``"U1000000000"``)
        and the shape must hold exactly the column's values."""
        m = self.map[feature]
        where = f"{self.path / CSP_META_PATH}: features.{feature}"
        t = arr.shape[0]
        if self.ds.features[feature]["dtype"] == "video":
            out = arr
        else:
            try:
                out = arr.reshape(t, *(int(d) for d in m["shape"]))
            except (TypeError, ValueError):
                raise LeRobotFormatError(
                    f"{where}: shape {m['shape']!r} does not fit the column ({arr.shape})"
                ) from None
        if "dtype" not in m:
            return out
        if m["dtype"] not in NUMERIC_DTYPES:
            raise LeRobotFormatError(f"{where}: dtype {str(m['dtype'])[:40]!r} is not a number type")
        return out.astype(m["dtype"], copy=False)

    def load(self, name: str, obs_keys: Sequence[str] | None = None, *, require_states: bool = False) -> Demo:
        i = self._index(name)
        omap = self._obs_map()
        keys = sorted(omap) if obs_keys is None else list(obs_keys)
        for k in keys:
            if k not in omap:
                raise DatasetError(
                    f"{self.path}: {name} has no observation {k!r} (has: {', '.join(sorted(omap))})"
                )
        feats = [f for f, m in self.map.items() if "hdf5" in m and not m["hdf5"].startswith("obs/")]
        feats += [omap[k] for k in keys]
        ep = self.ds.episode(i, feats)
        actions = np.asarray(self._restore("action", ep["action"]), dtype=np.float64)
        if not np.all(np.isfinite(actions)):
            raise DatasetError(f"{self.path}: {name}/actions has NaN or inf")
        states = self._restore("sim.state", ep["sim.state"]).astype(np.float64) if "sim.state" in ep else None
        if states is None and require_states:
            raise DatasetError(f"{self.path}: {name} has no 'states' (needed for replay)")
        rewards = self._restore("next.reward", ep["next.reward"]) if "next.reward" in ep else None
        dones = self._restore("next.done", ep["next.done"]) if "next.done" in ep else None
        obs = {k: self._restore(omap[k], ep[omap[k]]) for k in keys}
        return Demo(name, actions, states, rewards, dones, obs, self.demo_attrs(name))

    def groups(self, name: str) -> dict[str, dict[str, np.ndarray]]:
        """The extra per-demo groups (``client/`` of a rollout): per-frame columns and the
        arrays kept in ``meta/csp_extras.npz``."""
        i = self._index(name)
        out: dict[str, dict[str, np.ndarray]] = {}
        feats = [f for f, m in self.map.items() if "hdf5" in m and m["hdf5"].split("/")[0] not in _RESERVED]
        if feats:
            ep = self.ds.frames(i, feats)
            for f in feats:
                g, k = self.map[f]["hdf5"].split("/", 1)
                out.setdefault(g, {})[k] = self._restore(f, ep[f])
        if self._extras is None:
            raw = self.ds.read_extra("meta/csp_extras.npz")
            if raw:
                import io

                with np.load(io.BytesIO(raw), allow_pickle=False) as z:
                    self._extras = {k: z[k] for k in z.files}
            else:
                self._extras = {}
        for key, arr in self._extras.items():
            ep_s, path = key.split("|", 1)
            if int(ep_s) == i and "/" in path and path.split("/")[0] not in _RESERVED:
                g, k = path.split("/", 1)
                out.setdefault(g, {})[k] = arr
        return out

    def frames(self, name: str, key: str, indices: Sequence[int]) -> np.ndarray:
        """Frames ``indices`` of image observation ``key``, seeking in the video (for loaders
        that read random frames instead of whole demos)."""
        omap = self._obs_map()
        if key not in omap:
            raise DatasetError(f"{self.path}: {name} has no observation {key!r}")
        return self.ds.video_frames(self._index(name), omap[key], indices)

    def __iter__(self) -> Iterator[Demo]:
        for name in self.demo_names:
            yield self.load(name)

    def __len__(self) -> int:
        return len(self.demo_names)

    def close(self) -> None:
        pass

    def __enter__(self) -> LeRobotDemoFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_dataset(path: str | os.PathLike[str]) -> DatasetFile | LeRobotDemoFile:
    """A dataset in either format: a LeRobot v3 directory or a robomimic/LIBERO HDF5 file."""
    p = Path(path)
    if p.is_dir():
        if not is_lerobot_dir(p):
            raise DatasetError(f"{p}: a directory without {INFO_PATH} (not a LeRobot dataset)")
        return LeRobotDemoFile(p)
    return DatasetFile(p)


def open_writer(
    out: str | os.PathLike[str],
    *,
    format: str = "hdf5",
    env_args: Mapping[str, Any],
    problem_info: Mapping[str, Any],
    attrs: Mapping[str, Any] | None = None,
    **kwargs: Any,
) -> DatasetWriter | LeRobotDemoWriter:
    """A demo writer for ``format`` ``hdf5`` (a file) or ``lerobot`` (a v3 directory)."""
    if format == "hdf5":
        return DatasetWriter(out, env_args=env_args, problem_info=problem_info, attrs=attrs, **kwargs)
    if format == "lerobot":
        return LeRobotDemoWriter(out, env_args=env_args, problem_info=problem_info, attrs=attrs, **kwargs)
    raise DatasetError(f"unknown dataset format {format!r} (hdf5 or lerobot)")


def hdf5_to_lerobot(
    inputs: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    *,
    codec: str = "h264",
    crf: int | None = None,
    threads: int = 1,
    state: bool = True,
    overwrite: bool = False,
    progress: Any = None,
    **limits: Any,
) -> dict[str, Any]:
    """Convert one or more HDF5 files (one task each) into one LeRobot v3 directory."""
    if not inputs:
        raise DatasetError("no input files")
    t0 = time.perf_counter()
    frames = 0
    w: LeRobotDemoWriter | None = None
    try:
        for p in inputs:
            with DatasetFile(p) as f:  # the one HDF5 reader: links, storage and sizes checked
                if w is None:
                    w = LeRobotDemoWriter(
                        out, env_args=f.env_args, problem_info=f.problem_info, attrs=f.attrs,
                        codec=codec, crf=crf, threads=threads, state=state, overwrite=overwrite, **limits,
                    )  # fmt: skip
                hz = float(f.env_args.get("control_hz", 20))
                if hz != w.fps:
                    raise DatasetError(f"{f.path}: control_hz {hz} differs from the first file's {w.fps}")
                w.add_source(f.path.name, f.env_args, f.problem_info, f.attrs)
                names = f.demo_names if progress is None else progress(f.demo_names, desc=f.path.name)
                for name in names:
                    demo = f.load(name)
                    actions = demo.actions.astype(f.stored_dtype(name, "actions"), copy=False)
                    states = (
                        demo.states.astype(f.stored_dtype(name, "states"), copy=False)
                        if demo.states is not None
                        else None
                    )
                    try:
                        w.add(
                            actions=actions, states=states, obs=demo.obs, rewards=demo.rewards,
                            dones=demo.dones, attrs=demo.attrs, groups=f.groups(name),
                            source_demo=name,
                        )  # fmt: skip
                    except DatasetError as exc:
                        raise DatasetError(f"{f.path}: {name}: {exc}") from None
                    frames += len(demo)
        assert w is not None
        root = w.commit()
    except BaseException:
        if w is not None:
            w.abort()
        raise
    secs = time.perf_counter() - t0
    return {
        "out": str(root),
        "episodes": w.count,
        "frames": frames,
        "seconds": round(secs, 3),
        "frames_per_s": round(frames / secs, 1) if secs > 0 else None,
        "bytes_in": sum(Path(p).stat().st_size for p in inputs),
        "bytes_out": _dir_bytes(root),
    }


def lerobot_to_hdf5(
    src: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    image_filter: str | None = None,
    progress: Any = None,
) -> dict[str, Any]:
    """Convert a LeRobot v3 directory into one HDF5 file in the robomimic/LIBERO layout."""
    t0 = time.perf_counter()
    f = LeRobotDemoFile(src)
    kw = {"image_filter": image_filter} if image_filter else {}
    frames = 0
    with DatasetWriter(out, env_args=f.env_args, problem_info=f.problem_info, attrs=f.attrs, **kw) as w:
        names = f.demo_names if progress is None else progress(f.demo_names, desc=Path(src).name)
        for name in names:
            d = f.load(name)
            actions = f._restore("action", d.actions) if "dtype" in f.map["action"] else d.actions
            states = d.states
            if states is not None and "dtype" in f.map.get("sim.state", {}):
                states = states.astype(f.map["sim.state"]["dtype"])
            attrs = {k: v for k, v in d.attrs.items() if k != "num_samples"}
            w.add(
                actions=actions, states=states, obs=d.obs, rewards=d.rewards, dones=d.dones,
                attrs=attrs, groups=f.groups(name),
            )  # fmt: skip
            frames += len(d)
        path = w.commit()
    secs = time.perf_counter() - t0
    return {
        "out": str(path),
        "episodes": len(f),
        "frames": frames,
        "seconds": round(secs, 3),
        "frames_per_s": round(frames / secs, 1) if secs > 0 else None,
        "bytes_in": _dir_bytes(Path(src)),
        "bytes_out": Path(path).stat().st_size,
    }


def _dir_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
