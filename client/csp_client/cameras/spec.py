"""``--camera KEY=SOURCE`` values -> :class:`CameraSpec` -> a camera source.

Grammar (options after commas, all optional)::

    KEY=uvc:INDEX[,size=WxH][,fps=N][,fourcc=MJPG]      e.g. agentview_image=uvc:0
    KEY=uvc:/dev/videoN[,...]                            or uvc:/dev/v4l/by-id/usb-...-index0
    KEY=realsense:SERIAL[,size=WxH][,fps=N]              e.g. robot0_eye_in_hand_image=realsense:123622270136
    KEY=file:PATH[,fps=N]                                a video file, looped (tests, dry runs)

``KEY`` is the policy's image key. Commas, not ``?``, so the value needs no shell quoting.
Every malformed value is a ValueError that quotes it and says what was expected.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from .base import CameraSource

__all__ = ["SOURCE_KINDS", "CameraSpec", "parse_camera_arg", "parse_camera_args"]

SOURCE_KINDS = ("uvc", "realsense", "file")
USAGE = (
    "expected KEY=SOURCE with SOURCE one of uvc:INDEX, uvc:/dev/videoN, realsense:SERIAL, file:PATH "
    "(options after commas: size=WxH, fps=N, fourcc=MJPG for uvc)"
)
_OPTIONS = {"uvc": ("size", "fps", "fourcc"), "realsense": ("size", "fps"), "file": ("fps",)}
_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")
_SERIAL = re.compile(r"^[A-Za-z0-9_\-]+$")
_SIZE = re.compile(r"^(\d+)x(\d+)$")


@dataclass(frozen=True)
class CameraSpec:
    """A parsed ``--camera`` value. ``target`` is an int index, a path or a serial."""

    key: str
    kind: str
    target: int | str
    options: Mapping[str, Any] = field(default_factory=dict)
    arg: str = ""

    @property
    def identity(self) -> tuple[str, str]:
        """What one physical device is: two keys may not name the same one."""
        if self.kind == "uvc":
            path = f"/dev/video{self.target}" if isinstance(self.target, int) else str(self.target)
            return ("uvc", os.path.realpath(path))
        if self.kind == "file":
            return ("file", os.path.realpath(str(self.target)))
        return (self.kind, str(self.target))

    def open(self, **common: Any) -> CameraSource:
        """The source (not started). ``common``: ``size``, ``max_frame_age_ms``, ``backoff``,
        ``clock`` (see :class:`~csp_client.cameras.base.CameraSource`)."""
        opts = dict(self.options)
        if "size" in opts:
            opts["width"], opts["height"] = opts.pop("size")
        if self.kind == "uvc":
            from .sources import UvcSource

            return UvcSource(self.key, self.target, **opts, **common)
        if self.kind == "realsense":
            from .realsense import RealSenseSource

            return RealSenseSource(self.key, str(self.target), **opts, **common)
        from .sources import FileSource

        return FileSource(self.key, str(self.target), **opts, **common)


def parse_camera_arg(value: str, flag: str = "--camera") -> CameraSpec:
    """One ``KEY=SOURCE`` value -> :class:`CameraSpec`; ValueError naming ``flag`` and the value."""

    def bad(why: str) -> ValueError:
        return ValueError(f"{flag} {value!r}: {why}")

    if not isinstance(value, str) or "=" not in value:
        raise bad(USAGE)
    key, _, source = value.partition("=")
    key, source = key.strip(), source.strip()
    if not key:
        raise bad(f"empty KEY; {USAGE}")
    if not _KEY.match(key):
        raise bad(f"KEY {key!r} is not an observation key (letters, digits, _ . -)")
    kind, sep, rest = source.partition(":")
    kind = kind.strip().lower()
    if not sep or kind not in SOURCE_KINDS:
        raise bad(f"unknown camera source {source!r}; {USAGE}")
    target_text, *opt_texts = rest.split(",")
    target_text = target_text.strip()
    target: int | str
    if kind == "uvc":
        if target_text.isdigit():
            target = int(target_text)
        elif target_text.startswith("/"):
            target = target_text
        else:
            raise bad(
                f"uvc needs a device index (uvc:0) or a device path (uvc:/dev/video0), got {target_text!r}"
            )
    elif kind == "realsense":
        if not _SERIAL.match(target_text):
            raise bad(
                f"realsense needs the camera's serial number (realsense:123622270136), got {target_text!r}"
            )
        target = target_text
    else:
        if not target_text:
            raise bad("file needs a path (file:clip.mp4)")
        target = target_text
    options: dict[str, Any] = {}
    for text in opt_texts:
        name, eq, val = (s.strip() for s in text.partition("="))
        if not eq or name not in _OPTIONS[kind]:
            raise bad(f"unknown option {text.strip()!r} for {kind} (allowed: {', '.join(_OPTIONS[kind])})")
        if name in options:
            raise bad(f"option {name!r} given twice")
        options[name] = _option(name, val, bad)
    return CameraSpec(key, kind, target, options, value)


def _option(name: str, val: str, bad: Any) -> Any:
    if name == "size":
        m = _SIZE.match(val)
        if not m or int(m[1]) <= 0 or int(m[2]) <= 0:
            raise bad(f"size must be WIDTHxHEIGHT (size=640x480), got {val!r}")
        return int(m[1]), int(m[2])
    if name == "fps":
        try:
            fps = float(val)
        except ValueError:
            fps = -1.0
        if not 0 < fps <= 1000:
            raise bad(f"fps must be a number in (0, 1000], got {val!r}")
        return fps
    if len(val) != 4 or not val.isascii() or not val.isprintable():
        raise bad(f"fourcc must be 4 characters (fourcc=MJPG), got {val!r}")
    return val


def parse_camera_args(values: Iterable[str], flag: str = "--camera") -> dict[str, CameraSpec]:
    """Every ``--camera`` value -> ``{key: spec}``; a key given twice, or one device (the same
    UVC node or RealSense serial) under two keys, is a ValueError: a frame must have one key."""
    specs: dict[str, CameraSpec] = {}
    owners: dict[tuple[str, str], CameraSpec] = {}
    for value in values:
        spec = parse_camera_arg(value, flag)
        if spec.key in specs:
            raise ValueError(f"{flag} {value!r}: key {spec.key!r} already given by {specs[spec.key].arg!r}")
        ident = spec.identity
        if spec.kind != "file" and ident in owners:
            raise ValueError(
                f"{flag} {value!r}: the same device as {owners[ident].arg!r}; one camera feeds one key"
            )
        specs[spec.key] = spec
        owners[ident] = spec
    return specs
