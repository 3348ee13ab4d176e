"""LeRobotDataset v3.0 directories, read and written with pyarrow and PyAV (no torch, no lerobot).

The layout is LeRobot's own (``lerobot/datasets/utils.py``, ``dataset_metadata.py``,
``dataset_writer.py``, ``compute_stats.py``, ``video_utils.py``), followed to the letter so
``lerobot.datasets.lerobot_dataset.LeRobotDataset(repo_id, root=DIR)`` loads what we write
unchanged::

    meta/info.json                                codebase_version "v3.0", fps, features, totals,
                                                  chunks_size, *_files_size_in_mb, data_path,
                                                  video_path, robot_type, splits
    meta/stats.json                               {feature: {min, max, mean, std, count, q01..q99}}
    meta/tasks.parquet                            task_index (int64), indexed by task (string)
    meta/episodes/chunk-000/file-000.parquet      one row per episode (below)
    data/chunk-000/file-000.parquet               one row per frame, one row group per episode
    videos/<video_key>/chunk-000/file-000.mp4     the episodes of one camera back to back

* **Frames** carry every non-video feature plus LeRobot's five default columns:
  ``timestamp`` (float32, ``frame_index / fps``), ``frame_index`` (int64, from 0 in each
  episode), ``episode_index`` (int64, from 0), ``index`` (int64, global frame index) and
  ``task_index`` (int64). A feature of shape ``(1,)`` is a scalar column, shape ``(n,)`` a
  fixed-size list of n; the schema carries the Hugging Face ``datasets`` feature metadata.
* **Episodes** (``meta/episodes``): ``episode_index, tasks (list<string>), length,
  data/chunk_index, data/file_index, dataset_from_index, dataset_to_index``, per video key
  ``videos/<key>/chunk_index, file_index, from_timestamp, to_timestamp``, any extra columns,
  the flattened per-episode stats ``stats/<feature>/<stat>``, and
  ``meta/episodes/chunk_index, meta/episodes/file_index``.
* **Videos**: frame *i* of episode *e* is shown at ``from_timestamp(e) + i / fps`` in its
  file (what LeRobot's decoder asks for, within its 1e-4 s tolerance). H.264 ``yuv420p``
  with a keyframe every 2 frames by default (cheap random access, as LeRobot's GOP of 2),
  AV1 as an option; a frame size that is odd uses ``yuv444p``.
* **Files roll over** as LeRobot's do: a data file past ``data_files_size_in_mb`` or a video
  file past ``video_files_size_in_mb`` starts the next ``file-NNN`` (``chunks_size`` files
  per ``chunk-NNN``).
* **Stats** follow ``compute_stats.py``: numeric features per dimension; cameras per channel
  on sampled frames, scaled to [0, 1], shape ``(3, 1, 1)``; episodes aggregated with
  count-weighted mean and variance, min/max, and LeRobot's quantile envelope.

The writer builds the directory under a temporary name and renames it on
:meth:`LeRobotWriter.finalize`. The reader checks everything it relies on and reports a
problem as one :class:`LeRobotFormatError` naming the file and the field.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from csp_core.dataset import DatasetError
from csp_core.formats.video import VideoError, VideoReader, VideoWriter, probe_video
from csp_core.safe_paths import UnsafePathError, resolve_inside

__all__ = [
    "CODEBASE_VERSION",
    "DEFAULT_FEATURES",
    "LeRobotDataset",
    "LeRobotFormatError",
    "LeRobotWriter",
    "aggregate_stats",
    "episode_stats",
    "is_lerobot_dir",
    "render_path_template",
]

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DEFAULT_EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE_PATTERN + ".parquet"
DEFAULT_DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE_PATTERN + ".mp4"
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
DEFAULT_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in DEFAULT_QUANTILES)
#: LeRobot's decoder asks for frames within this many seconds of their timestamp.
TOLERANCE_S = 1e-4
#: The fields LeRobot v3 puts in ``data_path`` / ``video_path`` (``lerobot/datasets/utils.py``:
#: ``chunk-{chunk_index:03d}/file-{file_index:03d}``, ``videos/{video_key}/...``).
DATA_PATH_FIELDS = ("chunk_index", "file_index")
VIDEO_PATH_FIELDS = ("video_key", "chunk_index", "file_index")
#: A template's zero-padded width is one digit (LeRobot writes 03d); an index is below 10**9.
MAX_TEMPLATE_INDEX = 10**9
#: fps above this is not a robot's control rate but a file built to overflow timestamps.
MAX_FPS = 100_000
_MB = 1024**2
_TEMPLATE_TOKEN = re.compile(r"\{([a-z_]+)(?::(0?[1-9]?d))?\}")


#: Feature dtypes a reader converts columns to: LeRobot's numeric ones and its non-array kinds.
#: Anything else (``"U1000000000"``, ``"V…"``, object) would make ``astype`` the allocation.
NUMERIC_DTYPES = frozenset(
    {"bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64"}
    | {"float16", "float32", "float64"}
)
OTHER_DTYPES = frozenset(["video", "image", "string", "language"])
#: Elements of one feature per frame (a 4096 x 4096 x 3 camera fits).
MAX_FEATURE_ELEMENTS = 1 << 26


def _check_feature(name: str, ft: Mapping[str, Any], where: Path) -> None:
    """A feature's dtype is a known one and its shape positive ints of bounded product."""
    dtype, shape = ft["dtype"], ft["shape"]
    if not isinstance(dtype, str) or dtype not in NUMERIC_DTYPES | OTHER_DTYPES:
        raise LeRobotFormatError(
            f"{where}: field 'features.{name}.dtype' is {_short(str(dtype))}; expected a number type"
            f" ({', '.join(sorted(NUMERIC_DTYPES))}) or one of {', '.join(sorted(OTHER_DTYPES))}"
        )
    if (
        not isinstance(shape, list)
        or not shape
        or any(isinstance(d, bool) or not isinstance(d, int) or d < 1 for d in shape)
        or math.prod(shape) > MAX_FEATURE_ELEMENTS
    ):
        raise LeRobotFormatError(
            f"{where}: field 'features.{name}.shape' must be a list of positive integers with at most"
            f" {MAX_FEATURE_ELEMENTS} elements, got {_short(str(shape))}"
        )


def _short(text: str, n: int = 120) -> str:
    """A file's string for an error message, cut: a hostile value is never echoed whole."""
    return repr(text) if len(text) <= n else repr(text[:n]) + f"... ({len(text)} characters)"


def _parse_template(template: str, fields: Sequence[str], where: str) -> list[str | tuple[str, str]]:
    """``template`` as literal text and ``(field, spec)`` parts, only ``fields`` allowed.

    A path template comes from ``meta/info.json``; ``str.format`` on it would let the file
    choose any format spec (``{chunk_index:>400000000}`` allocates 400 MB per call) and any
    attribute lookup. This parser knows exactly ``{name}`` and ``{name:0Nd}`` / ``{name:Nd}``
    / ``{name:d}`` with a one-digit width, and refuses every other brace.
    """
    parts: list[str | tuple[str, str]] = []
    pos = 0
    for m in _TEMPLATE_TOKEN.finditer(template):
        literal = template[pos : m.start()]
        if "{" in literal or "}" in literal:
            break
        name, spec = m.group(1), m.group(2) or ""
        if name not in fields:
            raise LeRobotFormatError(
                f"{where}: field {{{name}}} is not one of {', '.join('{' + f + '}' for f in fields)}"
            )
        if spec and name == "video_key":
            raise LeRobotFormatError(f"{where}: {{video_key}} takes no format spec, got {spec!r}")
        parts.extend([literal, (name, spec)] if literal else [(name, spec)])
        pos = m.end()
    else:
        literal = template[pos:]
        if "{" not in literal and "}" not in literal:
            if literal:
                parts.append(literal)
            return parts
    raise LeRobotFormatError(
        f"{where}: {_short(template)} is not a LeRobot path template (only"
        f" {', '.join('{' + f + '}' for f in fields)} with an optional 0Nd spec, N one digit)"
    )


def render_path_template(
    template: str, values: Mapping[str, int | str], fields: Sequence[str], where: str
) -> str:
    """Substitute ``values`` into a LeRobot path template, without ``str.format``.

    Integer fields must be ints in ``[0, MAX_TEMPLATE_INDEX)``: the episode table is file
    content too, and a float, a string or a 10**100 index is refused, not formatted.
    """
    out: list[str] = []
    for part in _parse_template(template, fields, where):
        if isinstance(part, str):
            out.append(part)
            continue
        name, spec = part
        value = values[name]
        if name == "video_key":
            out.append(str(value))
            continue
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < MAX_TEMPLATE_INDEX:
            raise LeRobotFormatError(
                f"{where}: {name} must be an integer in [0, {MAX_TEMPLATE_INDEX}), got {_short(repr(value))}"
            )
        out.append(format(value, spec))  # spec is one of "", "d", "Nd", "0Nd" with N <= 9
    return "".join(out)


class LeRobotFormatError(DatasetError):
    """A LeRobot v3 directory is missing a file or field, or its contents disagree."""


def is_lerobot_dir(path: str | os.PathLike[str]) -> bool:
    """True for a directory with ``meta/info.json`` (any LeRobot version)."""
    p = Path(path)
    return p.is_dir() and (p / INFO_PATH).is_file()


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    # lerobot.datasets.utils.update_chunk_file_indices
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


# ---------------------------------------------------------------------------------------------
# stats (lerobot/datasets/compute_stats.py)
# ---------------------------------------------------------------------------------------------
def _sample_indices(n: int) -> np.ndarray:
    # estimate_num_samples(min 100, max 10 000, power 0.75) and sample_indices
    lo = min(100, n)
    k = max(lo, min(int(n**0.75), 10_000))
    return np.round(np.linspace(0, n - 1, k)).astype(int)


def _vector_stats(x: np.ndarray, n_samples: int, keepdims_scalar: bool) -> dict[str, np.ndarray]:
    x = x.astype(np.result_type(x.dtype, np.float32), copy=False)
    if x.shape[0] < 2:
        mean = x.mean(axis=0)
        st = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": mean, "std": x.std(axis=0)}
        st.update({k: mean.copy() for k in QUANTILE_KEYS})
    else:
        qs = np.quantile(x, DEFAULT_QUANTILES, axis=0)
        st = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0), "std": x.std(axis=0)}
        st.update({k: qs[i] for i, k in enumerate(QUANTILE_KEYS)})
    out = {k: np.atleast_1d(np.asarray(v, dtype=np.float64)) for k, v in st.items()}
    if keepdims_scalar:
        out = {k: v.reshape(1) for k, v in out.items()}
    out["count"] = np.array([n_samples], dtype=np.int64)
    return out


def episode_stats(data: Mapping[str, np.ndarray], features: Mapping[str, Mapping[str, Any]]) -> dict:
    """Per-feature stats of one episode, as LeRobot's ``compute_episode_stats``."""
    out: dict[str, dict[str, np.ndarray]] = {}
    for key, arr in data.items():
        ft = features[key]
        if ft["dtype"] in ("string", "language"):
            continue
        if ft["dtype"] in ("video", "image"):
            idx = _sample_indices(len(arr))
            imgs = np.asarray(arr)[idx]  # (N, H, W, C) uint8
            h, w = imgs.shape[1:3]
            if max(h, w) >= 300:  # auto_downsample_height_width
                f = int(w / 150) if w > h else int(h / 150)
                imgs = imgs[:, ::f, ::f]
            pix = imgs.reshape(-1, imgs.shape[-1])  # per channel
            st = _vector_stats(pix, len(idx), keepdims_scalar=False)
            out[key] = {k: (v if k == "count" else (v / 255.0).reshape(-1, 1, 1)) for k, v in st.items()}
        else:
            a = np.asarray(arr)
            out[key] = _vector_stats(a, len(a), keepdims_scalar=a.ndim == 1)
    return out


def aggregate_stats(stats_list: Sequence[Mapping[str, Mapping[str, np.ndarray]]]) -> dict:
    """LeRobot's ``aggregate_stats``: count-weighted mean and variance, min/max, and the
    quantile envelope (min of the episodes' lower quantiles, max of the upper ones)."""
    keys = {k for s in stats_list for k in s}
    out: dict[str, dict[str, np.ndarray]] = {}
    for key in sorted(keys):
        fts = [s[key] for s in stats_list if key in s]
        means = np.stack([np.asarray(s["mean"], np.float64) for s in fts])
        variances = np.stack([np.asarray(s["std"], np.float64) ** 2 for s in fts])
        counts = np.stack([np.asarray(s["count"]) for s in fts])
        total = counts.sum(axis=0)
        c = counts.astype(np.float64)
        while c.ndim < means.ndim:
            c = c[..., None]
        mean = (means * c).sum(axis=0) / total
        var = ((variances + (means - mean) ** 2) * c).sum(axis=0) / total
        agg = {
            "min": np.min(np.stack([s["min"] for s in fts]), axis=0),
            "max": np.max(np.stack([s["max"] for s in fts]), axis=0),
            "mean": mean,
            "std": np.sqrt(var),
            "count": total,
        }
        for q in QUANTILE_KEYS:
            if all(q in s for s in fts):
                vals = np.stack([s[q] for s in fts])
                agg[q] = vals.min(axis=0) if int(q[1:]) <= 50 else vals.max(axis=0)
        out[key] = agg
    return out


def _jsonable(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in stats.items()}


# ---------------------------------------------------------------------------------------------
# arrow schema (lerobot/datasets/feature_utils.py get_hf_features_from_features)
# ---------------------------------------------------------------------------------------------
def _arrow_type(ft: Mapping[str, Any]) -> pa.DataType:
    dtype = ft["dtype"]
    if dtype == "string":
        return pa.string()
    base = pa.from_numpy_dtype(np.dtype(dtype))
    shape = tuple(ft["shape"])
    if shape == (1,):
        return base
    if len(shape) == 1:
        return pa.list_(base, int(shape[0]))
    raise LeRobotFormatError(f"feature shape {list(shape)} is not supported here (scalars and vectors only)")


def _hf_feature(ft: Mapping[str, Any]) -> dict[str, Any]:
    value = {"dtype": ft["dtype"], "_type": "Value"}
    if tuple(ft["shape"]) == (1,) or ft["dtype"] == "string":
        return value
    return {"feature": value, "length": int(ft["shape"][0]), "_type": "List"}


def _data_schema(features: Mapping[str, Mapping[str, Any]]) -> pa.Schema:
    cols = [(k, ft) for k, ft in features.items() if ft["dtype"] not in ("video", "image")]
    hf = {"info": {"features": {k: _hf_feature(ft) for k, ft in cols}}}
    return pa.schema(
        [pa.field(k, _arrow_type(ft)) for k, ft in cols], metadata={"huggingface": json.dumps(hf)}
    )


def _column(arr: np.ndarray, ft: Mapping[str, Any], typ: pa.DataType) -> pa.Array:
    a = np.ascontiguousarray(arr, dtype=np.dtype(ft["dtype"]) if ft["dtype"] != "string" else None)
    if pa.types.is_fixed_size_list(typ):
        n = typ.list_size
        flat = pa.array(a.reshape(-1), type=typ.value_type)
        return pa.FixedSizeListArray.from_arrays(flat, n)
    return pa.array(a.reshape(-1) if ft["dtype"] != "string" else list(a), type=typ)


def _tasks_table(tasks: Sequence[str]) -> pa.Table:
    """``meta/tasks.parquet`` as ``pandas.DataFrame.to_parquet`` writes it: a ``task_index``
    column and the ``task`` index (restored as the index by ``pandas.read_parquet``)."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema(
        [pa.field("task_index", pa.int64()), pa.field("task", pa.string())],
        metadata={"pandas": json.dumps(pandas_meta)},
    )
    return pa.table({"task_index": list(range(len(tasks))), "task": list(tasks)}, schema=schema)


def _pandas_index_column(t: pa.Table) -> str | None:
    """The column holding a pandas table's one index, as ``DataFrame.to_parquet`` stores it.

    LeRobot's own writer (``save_episode_tasks``) indexes its tasks table by the task strings
    without naming the index, so pandas stores them as ``__index_level_0__``, named in the
    schema's ``pandas`` metadata; ``pandas.read_parquet`` restores it as the index either way.
    """
    try:
        meta = json.loads((t.schema.metadata or {}).get(b"pandas", b"{}"))
    except (ValueError, UnicodeDecodeError):
        return None
    cols = meta.get("index_columns") if isinstance(meta, dict) else None
    if isinstance(cols, list) and len(cols) == 1 and isinstance(cols[0], str) and cols[0] in t.column_names:
        return cols[0]
    return None


# ---------------------------------------------------------------------------------------------
# writer
# ---------------------------------------------------------------------------------------------
class LeRobotWriter:
    """Write a LeRobot v3.0 directory episode by episode; :meth:`finalize` publishes it.

    Args:
        root: the dataset directory to create (must not exist unless ``overwrite``).
        fps: frames per second (an integer, as LeRobot requires).
        features: ``{name: {"dtype", "shape", "names"}}`` without the five default columns;
            cameras are ``{"dtype": "video", "shape": [H, W, 3]}``.
        robot_type: ``info.json``'s ``robot_type``.
        codec, crf, gop, threads: the camera videos (:class:`~csp_core.formats.video.VideoWriter`).
        chunks_size, data_files_size_in_mb, video_files_size_in_mb: LeRobot's roll-over limits.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        *,
        fps: int,
        features: Mapping[str, Mapping[str, Any]],
        robot_type: str | None = None,
        codec: str = "h264",
        crf: int | None = None,
        gop: int = 2,
        threads: int = 1,
        chunks_size: int = DEFAULT_CHUNK_SIZE,
        data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB,
        video_files_size_in_mb: float = DEFAULT_VIDEO_FILE_SIZE_IN_MB,
        overwrite: bool = False,
    ) -> None:
        if int(fps) != fps or fps <= 0:
            raise LeRobotFormatError(f"{root}: fps must be a positive integer for LeRobot v3, got {fps}")
        self.root = Path(root)
        if self.root.exists() and not overwrite:
            raise LeRobotFormatError(f"{self.root}: already exists (pass overwrite to replace it)")
        if not self.root.parent.exists():
            raise LeRobotFormatError(f"{self.root}: directory {self.root.parent} does not exist")
        self.fps = int(fps)
        feats: dict[str, dict[str, Any]] = {}
        for name, ft in features.items():
            if "/" in name:
                raise LeRobotFormatError(f"feature names may not contain '/': {name!r}")
            if name in DEFAULT_FEATURES:
                raise LeRobotFormatError(f"feature {name!r} is one of LeRobot's default columns")
            if "dtype" not in ft or "shape" not in ft:
                raise LeRobotFormatError(f"feature {name!r} needs a dtype and a shape")
            f = {"dtype": str(ft["dtype"]), "shape": [int(x) for x in ft["shape"]], "names": ft.get("names")}
            if f["dtype"] == "video":
                if len(f["shape"]) != 3 or f["shape"][2] != 3:
                    raise LeRobotFormatError(
                        f"video feature {name!r} must have shape [H, W, 3], got {f['shape']}"
                    )
                if f["names"] is None:
                    f["names"] = ["height", "width", "channels"]
            elif f["dtype"] == "image":
                raise LeRobotFormatError(
                    f"feature {name!r}: dtype 'image' (PNG in parquet) is not written here; use 'video'"
                )
            else:
                _arrow_type(f)  # validates dtype and shape
            feats[name] = f
        self.features: dict[str, dict[str, Any]] = {
            **feats,
            **{k: dict(v) for k, v in DEFAULT_FEATURES.items()},
        }
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        self.robot_type = robot_type
        self._video_opts = {"codec": codec, "crf": crf, "gop": gop, "threads": threads}
        self.chunks_size = int(chunks_size)
        self.data_mb = float(data_files_size_in_mb)
        self.video_mb = float(video_files_size_in_mb)
        self._tmp = self.root.with_name(f".{self.root.name}.{os.getpid()}.tmp")
        if self._tmp.exists():
            shutil.rmtree(self._tmp)
        (self._tmp / "meta").mkdir(parents=True)
        self._overwrite = overwrite
        self._schema = _data_schema(self.features)
        self.tasks: list[str] = []
        self._task_index: dict[str, int] = {}
        self.episodes: list[dict[str, Any]] = []
        self._ep_stats: list[dict] = []
        self.total_frames = 0
        self._data = {"chunk": 0, "file": 0, "writer": None, "path": None}
        self._videos: dict[str, dict[str, Any]] = {
            k: {"chunk": 0, "file": 0, "writer": None, "frames": 0} for k in self.video_keys
        }
        self._extra_columns: list[str] | None = None
        self._done = False
        self.extra_files: dict[str, bytes] = {}

    # -- episodes ---------------------------------------------------------------------------
    def _task(self, text: str) -> int:
        if text not in self._task_index:
            self._task_index[text] = len(self.tasks)
            self.tasks.append(text)
        return self._task_index[text]

    def add_episode(
        self,
        data: Mapping[str, np.ndarray],
        task: str | Sequence[str],
        metadata: Mapping[str, Any] | None = None,
    ) -> int:
        """Append one episode: every feature as a ``(T, ...)`` array (cameras ``(T, H, W, 3)``
        uint8), one task (or one per frame), and extra per-episode columns (scalars or strings,
        the same columns for every episode). Returns the episode index."""
        if self._done:
            raise LeRobotFormatError(f"{self.root}: the writer is finalized")
        user = [k for k in self.features if k not in DEFAULT_FEATURES]
        missing = [k for k in user if k not in data]
        extra = [k for k in data if k not in self.features]
        if missing or extra:
            raise LeRobotFormatError(
                f"episode {len(self.episodes)}: missing features {missing}, unknown {extra}"
            )
        t = len(data[user[0]]) if user else 0
        if t == 0:
            raise LeRobotFormatError(f"episode {len(self.episodes)}: no frames")
        for k in user:
            ft = self.features[k]
            arr = np.asarray(data[k])
            want = (t, *ft["shape"]) if tuple(ft["shape"]) != (1,) else None
            if arr.shape[0] != t:
                raise LeRobotFormatError(
                    f"episode {len(self.episodes)}: {k} has {arr.shape[0]} frames, expected {t}"
                )
            if want is not None and arr.shape != want:
                raise LeRobotFormatError(
                    f"episode {len(self.episodes)}: {k} has shape {arr.shape[1:]}, the feature {ft['shape']}"
                )
            if want is None and arr.reshape(t, -1).shape[1] != 1:
                raise LeRobotFormatError(f"episode {len(self.episodes)}: {k} must be one value per frame")
            if ft["dtype"] == "video" and arr.dtype != np.uint8:
                raise LeRobotFormatError(
                    f"episode {len(self.episodes)}: camera {k} must be uint8, got {arr.dtype}"
                )
        texts = [task] * t if isinstance(task, str) else list(task)
        if len(texts) != t:
            raise LeRobotFormatError(f"episode {len(self.episodes)}: {len(texts)} tasks for {t} frames")
        meta = dict(metadata or {})
        if self._extra_columns is None:
            self._extra_columns = list(meta)
        elif sorted(meta) != sorted(self._extra_columns):
            raise LeRobotFormatError(
                f"episode {len(self.episodes)}: metadata columns {sorted(meta)} differ from the first"
                f" episode's {sorted(self._extra_columns)}"
            )
        ep = len(self.episodes)
        task_idx = np.array([self._task(x) for x in texts], dtype=np.int64)
        frame = {
            "timestamp": (np.arange(t) / self.fps).astype(np.float32),
            "frame_index": np.arange(t, dtype=np.int64),
            "episode_index": np.full(t, ep, dtype=np.int64),
            "index": np.arange(self.total_frames, self.total_frames + t, dtype=np.int64),
            "task_index": task_idx,
        }
        row: dict[str, Any] = {"episode_index": ep, "tasks": list(dict.fromkeys(texts)), "length": t}
        row.update(self._write_data(data, frame, t))
        for k in self.video_keys:
            row.update(self._write_video(k, np.asarray(data[k])))
        row.update(meta)
        all_data = {**{k: np.asarray(data[k]) for k in user}, **frame}
        st = episode_stats(all_data, self.features)
        self._ep_stats.append(st)
        for fk, fst in st.items():
            for sk, sv in fst.items():
                row[f"stats/{fk}/{sk}"] = np.asarray(sv).tolist()
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        self.episodes.append(row)
        self.total_frames += t
        return ep

    def _write_data(self, data: Mapping[str, np.ndarray], frame: Mapping[str, np.ndarray], t: int) -> dict:
        d = self._data
        if d["writer"] is not None and os.path.getsize(d["path"]) / _MB >= self.data_mb:
            d["writer"].close()
            d["writer"] = None
            d["chunk"], d["file"] = _next_file(d["chunk"], d["file"], self.chunks_size)
        if d["writer"] is None:
            rel = DEFAULT_DATA_PATH.format(chunk_index=d["chunk"], file_index=d["file"])
            d["path"] = self._tmp / rel
            d["path"].parent.mkdir(parents=True, exist_ok=True)
            d["writer"] = pq.ParquetWriter(d["path"], self._schema, compression="snappy", use_dictionary=True)
            d["start"] = self.total_frames
        cols = []
        for field in self._schema:
            src = frame[field.name] if field.name in frame else data[field.name]
            cols.append(_column(np.asarray(src), self.features[field.name], field.type))
        d["writer"].write_table(pa.Table.from_arrays(cols, schema=self._schema))  # one row group
        return {
            "data/chunk_index": d["chunk"],
            "data/file_index": d["file"],
            "dataset_from_index": self.total_frames,
            "dataset_to_index": self.total_frames + t,
        }

    def _write_video(self, key: str, frames: np.ndarray) -> dict:
        v = self._videos[key]
        w: VideoWriter | None = v["writer"]
        if w is not None and w.nbytes / _MB >= self.video_mb:
            w.close()
            v["writer"] = w = None
            v["chunk"], v["file"] = _next_file(v["chunk"], v["file"], self.chunks_size)
        if w is None:
            rel = DEFAULT_VIDEO_PATH.format(video_key=key, chunk_index=v["chunk"], file_index=v["file"])
            h, wd = frames.shape[1:3]
            pix = "yuv420p" if h % 2 == 0 and wd % 2 == 0 else "yuv444p"
            w = VideoWriter(self._tmp / rel, self.fps, pix_fmt=pix, pad_even=False, **self._video_opts)
            v["writer"], v["frames"] = w, 0
        start = v["frames"]
        try:
            w.extend(frames)
        except VideoError as exc:
            raise LeRobotFormatError(f"{key}: {exc}") from None
        v["frames"] += len(frames)
        return {
            f"videos/{key}/chunk_index": v["chunk"],
            f"videos/{key}/file_index": v["file"],
            f"videos/{key}/from_timestamp": start / self.fps,
            f"videos/{key}/to_timestamp": v["frames"] / self.fps,
        }

    # -- finish -----------------------------------------------------------------------------
    def add_file(self, relpath: str, content: bytes) -> None:
        """An extra file in the dataset (e.g. ``meta/csp.json``); LeRobot ignores unknown files."""
        self.extra_files[relpath] = content

    def _info(self) -> dict[str, Any]:
        return {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self.episodes),
            "total_frames": self.total_frames,
            "total_tasks": len(self.tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": _num(self.data_mb),
            "video_files_size_in_mb": _num(self.video_mb),
            "fps": self.fps,
            "splits": {"train": f"0:{len(self.episodes)}"},
            "data_path": DEFAULT_DATA_PATH,
            "video_path": DEFAULT_VIDEO_PATH if self.video_keys else None,
            "features": self.features,
        }

    def finalize(self) -> Path:
        """Close every file, write the metadata, and move the directory into place."""
        if self._done:
            return self.root
        if not self.episodes:
            self.abort()
            raise LeRobotFormatError(f"{self.root}: no episodes were added")
        try:
            if self._data["writer"] is not None:
                self._data["writer"].close()
            for k in self.video_keys:
                w = self._videos[k]["writer"]
                if w is not None:
                    w.close()
            info = self._info()
            for k in self.video_keys:
                first = self._tmp / DEFAULT_VIDEO_PATH.format(video_key=k, chunk_index=0, file_index=0)
                vi = probe_video(first)
                self.features[k]["info"] = {
                    "video.height": vi["video.height"],
                    "video.width": vi["video.width"],
                    "video.codec": vi["video.codec"],
                    "video.pix_fmt": vi["video.pix_fmt"],
                    "video.is_depth_map": False,
                    "video.fps": vi["video.fps"],
                    "video.channels": vi["video.channels"],
                    "has_audio": False,
                }
            _write_json(self._tmp / INFO_PATH, info)
            _write_json(self._tmp / STATS_PATH, _jsonable(aggregate_stats(self._ep_stats)))
            pq.write_table(_tasks_table(self.tasks), self._tmp / TASKS_PATH)
            ep_path = self._tmp / DEFAULT_EPISODES_PATH.format(chunk_index=0, file_index=0)
            ep_path.parent.mkdir(parents=True, exist_ok=True)
            cols: dict[str, list[Any]] = {k: [row[k] for row in self.episodes] for k in self.episodes[0]}
            pq.write_table(pa.Table.from_pydict(cols), ep_path, compression="snappy")
            for rel, content in self.extra_files.items():
                p = self._tmp / rel
                p.parent.mkdir(parents=True, exist_ok=True)
                p.write_bytes(content)
        except BaseException:
            self.abort()
            raise
        if self.root.exists() and self._overwrite:
            shutil.rmtree(self.root)
        os.replace(self._tmp, self.root)
        self._done = True
        return self.root

    def abort(self) -> None:
        """Drop everything written; no directory appears."""
        with contextlib.suppress(Exception):
            if self._data["writer"] is not None:
                self._data["writer"].close()
        for v in self._videos.values():
            if v["writer"] is not None:
                v["writer"].abort()
        self._done = True
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is not None:
            self.abort()
        elif not self._done:
            self.finalize()


def _num(x: float) -> int | float:
    return int(x) if float(x).is_integer() else float(x)


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=4, ensure_ascii=False) + "\n")


# ---------------------------------------------------------------------------------------------
# reader
# ---------------------------------------------------------------------------------------------
_EPISODE_COLUMNS = (
    "episode_index",
    "length",
    "dataset_from_index",
    "dataset_to_index",
    "data/chunk_index",
    "data/file_index",
)
_VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")


class LeRobotDataset:
    """Read access to a LeRobot v3.0 directory, checked on open.

    ``info``, ``fps``, ``features``, ``video_keys``, ``tasks`` (by task index), ``episodes``
    (one dict per episode, without the ``stats/`` columns) and ``stats`` are loaded eagerly;
    frames and videos when an episode is asked for.
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise LeRobotFormatError(f"{self.root}: no such dataset directory")
        info_path = self._inside(INFO_PATH, "meta/info.json")
        if not info_path.is_file():
            raise LeRobotFormatError(f"{info_path}: missing (not a LeRobot dataset directory)")
        try:
            info = json.loads(info_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise LeRobotFormatError(f"{info_path}: not valid JSON ({exc})") from None
        if not isinstance(info, dict):
            raise LeRobotFormatError(f"{info_path}: must be a JSON object")
        version = info.get("codebase_version")
        if version != CODEBASE_VERSION:
            raise LeRobotFormatError(
                f"{info_path}: field 'codebase_version' is {version!r}; only {CODEBASE_VERSION!r} is"
                " supported (convert older datasets with lerobot.scripts.convert_dataset_v21_to_v30)"
            )
        for key, kind in (
            ("fps", (int, float)),
            ("features", dict),
            ("total_episodes", int),
            ("total_frames", int),
        ):
            if key not in info:
                raise LeRobotFormatError(f"{info_path}: missing field {key!r}")
            if not isinstance(info[key], kind) or isinstance(info[key], bool):
                raise LeRobotFormatError(
                    f"{info_path}: field {key!r} has the wrong type ({type(info[key]).__name__})"
                )
        try:
            fps = float(info["fps"])
        except OverflowError:  # an integer too large for a float
            fps = math.inf
        if not math.isfinite(fps) or not 0 < fps <= MAX_FPS:
            raise LeRobotFormatError(
                f"{info_path}: field 'fps' must be a finite number in (0, {MAX_FPS}],"
                f" got {_short(str(info['fps']))}"
            )
        self.info = info
        self.fps = fps
        self.features: dict[str, dict[str, Any]] = info["features"]
        for name, ft in self.features.items():
            if not isinstance(ft, dict) or "dtype" not in ft or "shape" not in ft:
                raise LeRobotFormatError(f"{info_path}: field 'features.{name}' needs 'dtype' and 'shape'")
            _check_feature(name, ft, info_path)
        for name in DEFAULT_FEATURES:
            if name not in self.features:
                raise LeRobotFormatError(f"{info_path}: field 'features.{name}' is missing")
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        self.data_path = info.get("data_path") or DEFAULT_DATA_PATH
        self.video_path = info.get("video_path")
        if self.video_keys and not self.video_path:
            raise LeRobotFormatError(
                f"{info_path}: field 'video_path' is missing but there are video features"
            )
        for key, template, fields in (
            ("data_path", self.data_path, DATA_PATH_FIELDS),
            ("video_path", self.video_path, VIDEO_PATH_FIELDS),
        ):
            if template is None:
                continue
            if not isinstance(template, str):
                raise LeRobotFormatError(f"{info_path}: field {key!r} must be a string")
            _parse_template(template, fields, f"{info_path}: field {key!r}")  # refused on open
        self.tasks = self._load_tasks()
        self.episodes = self._load_episodes(info_path)
        stats_path = self._inside(STATS_PATH, "meta/stats.json")
        self.stats: dict[str, Any] | None = None
        if stats_path.is_file():
            try:
                self.stats = json.loads(stats_path.read_text())
            except json.JSONDecodeError as exc:
                raise LeRobotFormatError(f"{stats_path}: not valid JSON ({exc})") from None
        self._tables: dict[Path, pa.Table] = {}
        self._readers: dict[Path, VideoReader] = {}

    def _inside(self, relpath: str, what: str) -> Path:
        """``root / relpath``, refused if it leaves the dataset (``..``, absolute, symlink out)."""
        try:
            return resolve_inside(self.root, relpath, f"{self.root}: {what}")
        except UnsafePathError as exc:
            raise LeRobotFormatError(str(exc)) from None

    def _read_parquet(self, path: Path) -> pa.Table:
        if not path.is_file():
            raise LeRobotFormatError(f"{path}: missing")
        try:
            return pq.read_table(path)
        except (pa.ArrowException, OSError) as exc:
            raise LeRobotFormatError(f"{path}: not a readable parquet file ({exc})") from None

    def _load_tasks(self) -> list[str]:
        path = self._inside(TASKS_PATH, "meta/tasks.parquet")
        t = self._read_parquet(path)
        text_col = "task" if "task" in t.column_names else _pandas_index_column(t)
        for col in ("task_index", text_col or "task"):
            if col not in t.column_names:
                raise LeRobotFormatError(f"{path}: missing column {col!r}")
        idx = t.column("task_index").to_pylist()
        text = t.column(text_col).to_pylist()
        out = [""] * len(idx)
        for i, s in zip(idx, text, strict=True):
            if not isinstance(i, int) or not 0 <= i < len(idx):
                raise LeRobotFormatError(f"{path}: column 'task_index' must be 0..{len(idx) - 1}, has {i}")
            out[i] = s
        return out

    def _load_episodes(self, info_path: Path) -> list[dict[str, Any]]:
        found = sorted((self.root / EPISODES_DIR).glob("chunk-*/file-*.parquet"))
        files = [self._inside(f.relative_to(self.root).as_posix(), "meta/episodes") for f in found]
        if not files:
            raise LeRobotFormatError(f"{self.root / EPISODES_DIR}: no episode parquet files")
        rows: list[dict[str, Any]] = []
        for f in files:
            t = self._read_parquet(f)
            need = list(_EPISODE_COLUMNS) + [
                f"videos/{k}/{c}" for k in self.video_keys for c in _VIDEO_COLUMNS
            ]
            for col in need:
                if col not in t.column_names:
                    raise LeRobotFormatError(f"{f}: missing column {col!r}")
            t = t.select([c for c in t.column_names if not c.startswith("stats/")])
            rows.extend(t.to_pylist())
        rows.sort(key=lambda r: r["episode_index"])
        for i, r in enumerate(rows):
            if r["episode_index"] != i:
                raise LeRobotFormatError(
                    f"{self.root / EPISODES_DIR}: column 'episode_index' must run 0..{len(rows) - 1},"
                    f" found {r['episode_index']}"
                )
            if r["dataset_to_index"] - r["dataset_from_index"] != r["length"]:
                raise LeRobotFormatError(
                    f"{self.root / EPISODES_DIR}: episode {i}: column 'length' ({r['length']}) is not"
                    f" dataset_to_index - dataset_from_index"
                    f" ({r['dataset_to_index'] - r['dataset_from_index']})"
                )
        if len(rows) != self.info["total_episodes"]:
            raise LeRobotFormatError(
                f"{info_path}: field 'total_episodes' is {self.info['total_episodes']},"
                f" meta/episodes has {len(rows)}"
            )
        total = sum(r["length"] for r in rows)
        if total != self.info["total_frames"]:
            raise LeRobotFormatError(
                f"{info_path}: field 'total_frames' is {self.info['total_frames']},"
                f" the episodes add up to {total}"
            )
        return rows

    def __len__(self) -> int:
        return len(self.episodes)

    def data_file(self, episode: int) -> Path:
        """The parquet file of ``episode``: ``data_path`` filled in, inside the dataset."""
        ep = self.episodes[episode]
        where = f"{self.root / INFO_PATH}: field 'data_path' (episode {episode})"
        values = {"chunk_index": ep["data/chunk_index"], "file_index": ep["data/file_index"]}
        rel = render_path_template(str(self.data_path), values, DATA_PATH_FIELDS, where)
        return self._inside(rel, f"field 'data_path' of episode {episode}")

    def video_file(self, episode: int, key: str) -> Path:
        """The video file of camera ``key`` in ``episode``: ``video_path`` filled in, inside."""
        ep = self.episodes[episode]
        assert self.video_path is not None
        where = f"{self.root / INFO_PATH}: field 'video_path' (episode {episode})"
        values = {
            "video_key": key,
            "chunk_index": ep[f"videos/{key}/chunk_index"],
            "file_index": ep[f"videos/{key}/file_index"],
        }
        rel = render_path_template(self.video_path, values, VIDEO_PATH_FIELDS, where)
        return self._inside(rel, f"field 'video_path' of episode {episode}, camera {key!r}")

    def _reader(self, path: Path) -> VideoReader:
        """Open video files are kept (a few), as LeRobot keeps its decoders: a random-frame
        loader then pays a seek and a short decode per frame, not an open."""
        r = self._readers.pop(path, None)
        if r is None:
            r = VideoReader(path)
            if len(self._readers) >= 8:
                self._readers.pop(next(iter(self._readers))).close()
        self._readers[path] = r
        return r

    def _table(self, path: Path) -> pa.Table:
        if path not in self._tables:
            if len(self._tables) > 4:
                self._tables.pop(next(iter(self._tables)))
            self._tables[path] = self._read_parquet(path)
        return self._tables[path]

    def frames(self, episode: int, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """The non-video columns of one episode, ``(T, ...)`` each, checked against the
        episode's metadata (row count, frame and global indices, timestamps)."""
        if not 0 <= episode < len(self.episodes):
            raise LeRobotFormatError(f"{self.root}: no episode {episode} (has {len(self.episodes)})")
        ep = self.episodes[episode]
        path = self.data_file(episode)
        table = self._table(path)
        cols = [k for k, f in self.features.items() if f["dtype"] not in ("video", "image")]
        want = cols if keys is None else [k for k in keys if k not in self.video_keys]
        for k in {*want, *DEFAULT_FEATURES}:
            if k not in table.column_names:
                raise LeRobotFormatError(
                    f"{path}: missing column {k!r} (declared in meta/info.json features)"
                )
        epi = table.column("episode_index").to_numpy()
        rows = np.flatnonzero(epi == episode)
        t = int(ep["length"])
        if rows.size != t:
            raise LeRobotFormatError(
                f"{path}: column 'episode_index' has {rows.size} rows for episode {episode},"
                f" meta/episodes says length {t}"
            )
        sub = table.take(pa.array(rows))
        out: dict[str, np.ndarray] = {}
        for k in {*want, *DEFAULT_FEATURES}:
            out[k] = _to_numpy(sub.column(k), self.features[k], path, k)
        if not np.array_equal(out["frame_index"], np.arange(t)):
            raise LeRobotFormatError(f"{path}: column 'frame_index' of episode {episode} is not 0..{t - 1}")
        if not np.array_equal(out["index"], np.arange(ep["dataset_from_index"], ep["dataset_to_index"])):
            raise LeRobotFormatError(
                f"{path}: column 'index' of episode {episode} is not dataset_from_index..dataset_to_index"
            )
        ts = out["timestamp"].astype(np.float64)
        bad = np.flatnonzero(np.abs(ts - np.arange(t) / self.fps) > TOLERANCE_S)
        if bad.size:
            raise LeRobotFormatError(
                f"{path}: column 'timestamp' of episode {episode} is {ts[bad[0]]:.6f} at frame {bad[0]},"
                f" expected {bad[0] / self.fps:.6f} (frame_index / fps)"
            )
        return {k: out[k] for k in (want + [d for d in DEFAULT_FEATURES if d not in want])}

    def video(self, episode: int, key: str) -> np.ndarray:
        """All frames of camera ``key`` in one episode, ``(T, H, W, 3)`` uint8."""
        ep = self.episodes[episode]
        path = self.video_file(episode, key)
        t0 = float(ep[f"videos/{key}/from_timestamp"])
        t1 = float(ep[f"videos/{key}/to_timestamp"])
        h, w = self.features[key]["shape"][:2]
        try:
            with VideoReader(path) as r:
                if (r.height, r.width) != (h, w):  # before decoding: frames are never bigger
                    raise LeRobotFormatError(
                        f"{path}: frames are {r.width}x{r.height}, meta/info.json features.{key} says {w}x{h}"
                    )
                arr = r.read_range(t0, t1)
        except VideoError as exc:
            raise LeRobotFormatError(f"{exc} (field videos/{key}, episode {episode})") from None
        if len(arr) != ep["length"]:
            raise LeRobotFormatError(
                f"{path}: field videos/{key} of episode {episode} holds {len(arr)} frames between"
                f" {t0:.4f} s and {t1:.4f} s, the episode has {ep['length']}"
            )
        return arr

    def video_frames(self, episode: int, key: str, frame_indices: Sequence[int]) -> np.ndarray:
        """Frames ``frame_indices`` of camera ``key`` in one episode, frame-accurately (seek to
        the keyframe before, decode forward), as LeRobot's decoder asks for them."""
        ep = self.episodes[episode]
        idx = np.asarray(frame_indices)
        if idx.size and (idx.min() < 0 or idx.max() >= ep["length"]):
            raise LeRobotFormatError(f"{self.root}: episode {episode} has no frame {int(idx.max())}")
        ts = float(ep[f"videos/{key}/from_timestamp"]) + idx / self.fps
        path = self.video_file(episode, key)
        try:
            return self._reader(path).frames_at(ts, TOLERANCE_S)
        except VideoError as exc:
            raise LeRobotFormatError(f"{exc} (field videos/{key}, episode {episode})") from None

    def episode(self, episode: int, keys: Sequence[str] | None = None) -> dict[str, Any]:
        """Every feature of one episode (videos decoded), plus ``task`` (the first frame's)."""
        out: dict[str, Any] = dict(self.frames(episode, keys))
        vids = self.video_keys if keys is None else [k for k in keys if k in self.video_keys]
        for k in vids:
            out[k] = self.video(episode, k)
        ti = int(out["task_index"][0])
        if not 0 <= ti < len(self.tasks):
            raise LeRobotFormatError(
                f"{self.data_file(episode)}: column 'task_index' {ti} is not in meta/tasks.parquet"
            )
        out["task"] = self.tasks[ti]
        return out

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for i in range(len(self.episodes)):
            yield self.episode(i)

    def read_extra(self, relpath: str) -> bytes | None:
        """An extra file's bytes (``meta/csp.json``), or None; never one outside the dataset."""
        p = self._inside(relpath, relpath)
        return p.read_bytes() if p.is_file() else None


def _to_numpy(col: pa.ChunkedArray, ft: Mapping[str, Any], path: Path, name: str) -> np.ndarray:
    arr = col.combine_chunks()
    dtype = ft["dtype"]
    if dtype == "string":
        return np.asarray(arr.to_pylist(), dtype=object)
    np_dtype = np.dtype(dtype)
    shape = tuple(ft["shape"])
    if (
        pa.types.is_list(arr.type)
        or pa.types.is_fixed_size_list(arr.type)
        or pa.types.is_large_list(arr.type)
    ):
        try:
            flat = arr.flatten().to_numpy(zero_copy_only=False)
            out = flat.reshape(len(arr), *shape)
        except (ValueError, pa.ArrowException):
            raise LeRobotFormatError(
                f"{path}: column {name!r} rows are not {list(shape)} as meta/info.json says"
            ) from None
        return out.astype(np_dtype, copy=False)
    if math.prod(shape) != 1:
        raise LeRobotFormatError(
            f"{path}: column {name!r} holds scalars but meta/info.json says shape {list(shape)}"
        )
    return arr.to_numpy(zero_copy_only=False).astype(np_dtype, copy=False)
