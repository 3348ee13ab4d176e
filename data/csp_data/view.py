"""A dataset (LeRobot v3 directory or HDF5 file) or a server recording (MCAP) in Rerun.

Each episode is its own entity tree ``episode_<i>/`` on the ``frame`` timeline (seconds on
``time``): ``action/<dim>``, ``obs/<key>/<dim>`` for low-dim observations, ``camera/<key>``
for images (JPEG), and the episode's task and attrs as a text document. An ``.mcap`` is
handed to Rerun's own MCAP importer (protobuf decoded from the embedded schemas).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.formats.convert import open_dataset
from csp_core.formats.rerun_log import connect

__all__ = ["default_target", "view"]


def default_target(dataset: str | os.PathLike[str]) -> str:
    """Spawn a viewer where there is a display, else ``<name>.rrd`` in the working directory."""
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return "spawn"
    return f"{Path(dataset).name.removesuffix('.hdf5').removesuffix('.mcap')}.rrd"


def _names(n: int, names: Sequence[str] | None) -> list[str]:
    return [str(x) for x in names] if names is not None and len(names) == n else [str(i) for i in range(n)]


def _view_mcap(rec: Any, path: Path, target: str) -> dict[str, Any]:
    """Rerun's importer needs the summary section a killed server's file lacks: such a file is
    copied, finished, into a temporary file first (every readable message kept)."""
    import tempfile

    from csp_data.mcap_read import finished_copy, has_summary

    with open(path, "rb") as f:
        finished = has_summary(f)
    out: dict[str, Any] = {"dataset": str(path), "target": target, "kind": "mcap"}
    with tempfile.TemporaryDirectory(prefix="csp-view-") as tmp:
        source = path
        if not finished:
            source = Path(tmp) / path.name
            out["recovered_messages"] = finished_copy(path, source)
        rec.log_file_from_path(source)
        rec.flush()
        rec.disconnect()
    return out


def view(
    dataset: str | os.PathLike[str],
    target: str,
    *,
    episodes: Sequence[int] | None = None,
    jpeg_quality: int = 85,
) -> dict[str, Any]:
    """Log ``dataset`` to ``target`` (``FILE.rrd``, an address, or ``spawn``); a summary."""
    import rerun as rr

    path = Path(dataset)
    rec = connect(target, app_id="csp-data", recording_name=path.name)
    if path.suffix == ".mcap":
        return _view_mcap(rec, path, target)
    frames = 0
    shown = []
    with open_dataset(path) as f:
        hz = float(f.env_args.get("control_hz", 20))
        layout = f.env_args.get("action_layout")
        action_names = layout.get("dims") if isinstance(layout, dict) else layout
        names = f.demo_names
        idx = range(len(names)) if episodes is None else episodes
        for i in idx:
            if not 0 <= i < len(names):
                continue
            demo = f.load(names[i])
            t = len(demo)
            root = f"episode_{i}"
            cols = [
                rr.TimeColumn("frame", sequence=np.arange(t)),
                rr.TimeColumn("time", duration=np.arange(t) / hz),
            ]
            a = np.asarray(demo.actions, np.float64)
            for j, name in enumerate(_names(a.shape[1], action_names)):
                rec.send_columns(
                    f"{root}/action/{name}", indexes=cols, columns=rr.Scalars.columns(scalars=a[:, j])
                )
            for key, arr in demo.obs.items():
                arr = np.asarray(arr)
                if arr.dtype == np.uint8 and arr.ndim == 4:
                    for k in range(t):
                        rec.set_time("frame", sequence=k)
                        rec.set_time("time", duration=k / hz)
                        rec.log(f"{root}/camera/{key}", rr.Image(arr[k]).compress(jpeg_quality=jpeg_quality))
                else:
                    v = arr.reshape(t, -1).astype(np.float64)
                    for j in range(v.shape[1]):
                        rec.send_columns(
                            f"{root}/obs/{key}/{j}", indexes=cols, columns=rr.Scalars.columns(scalars=v[:, j])
                        )
            attrs = {k: v for k, v in demo.attrs.items()}
            text = f"# {names[i]}\n\n" + "\n".join(
                f"* **{k}**: {json.dumps(v, default=str)}" for k, v in attrs.items()
            )
            rec.log(f"{root}/info", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
            frames += t
            shown.append(i)
    rec.flush()
    rec.disconnect()
    return {"dataset": str(path), "target": target, "episodes": shown, "frames": frames}
