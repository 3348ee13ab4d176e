"""All the cameras of one robot, read together once per control tick.

:class:`CameraRig` owns one source per image key; :meth:`CameraRig.snapshot` is what the
control loop calls each tick: every key's newest frame, which keys are stale, which cameras
are in error. Each frame comes from its own key's source and carries that key
(:attr:`Frame.key`), checked here again, so a frame can never be sent under another key.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .base import CameraError, CameraSource, CameraState, Frame
from .image import encode_frames
from .spec import parse_camera_args

__all__ = ["CameraRig", "CameraSnapshot"]


@dataclass(frozen=True)
class CameraSnapshot:
    """The cameras at one instant (``t``, monotonic seconds).

    ``frames``: every key that has a frame (stale ones too: see ``stale``); ``stale``: keys
    whose frame is missing or older than the source's ``max_frame_age_ms``; ``errors``: keys
    whose camera is in the error state, with the message.
    """

    t: float
    frames: Mapping[str, Frame]
    stale: tuple[str, ...]
    errors: Mapping[str, str]
    keys: tuple[str, ...]

    @property
    def ok(self) -> bool:
        """Every camera has a fresh frame: safe to send."""
        return not self.stale and not self.errors

    @property
    def all_stale(self) -> bool:
        """No camera has a fresh frame (the loop should decelerate as on starvation)."""
        return bool(self.keys) and len(self.stale) == len(self.keys)

    def images(self) -> dict[str, np.ndarray]:
        """``{key: RGB frame}`` (raw arrays, e.g. for an in-process policy or a recording)."""
        return {k: f.image for k, f in self.frames.items()}

    def ages_ms(self) -> dict[str, float]:
        return {k: (self.t - f.t_capture) * 1e3 for k, f in self.frames.items()}

    def describe_problems(self) -> str:
        """One line for a log or an error: which cameras are in error or stale, and why."""
        parts = [f"{k}: {msg}" for k, msg in self.errors.items()]
        parts += [
            f"{k}: stale" if k in self.frames else f"{k}: no frame"
            for k in self.stale
            if k not in self.errors
        ]
        return "; ".join(parts)


class CameraRig:
    """One :class:`CameraSource` per image key.

    Args:
        sources: the sources (their keys must be distinct).
    """

    def __init__(self, sources: Iterable[CameraSource]) -> None:
        self.sources: dict[str, CameraSource] = {}
        for s in sources:
            if s.key in self.sources:
                raise ValueError(
                    f"two camera sources for key {s.key!r}: {self.sources[s.key].describe}, {s.describe}"
                )
            self.sources[s.key] = s

    @classmethod
    def from_args(
        cls,
        values: Iterable[str],
        *,
        sizes: Mapping[str, tuple[int, ...]] | None = None,
        max_frame_age_ms: float | None = None,
        flag: str = "--camera",
        **common: Any,
    ) -> CameraRig:
        """From ``--camera KEY=SOURCE`` values. ``sizes`` (``{key: (H, W, ...)}``, the policy's
        image shapes) makes each source resize on its capture thread; a ``--camera`` key
        missing from ``sizes`` is a ValueError. Sources are created, not started."""
        specs = parse_camera_args(values, flag)
        if sizes is not None:
            extra = [k for k in specs if k not in sizes]
            if extra:
                raise ValueError(
                    f"{flag} {specs[extra[0]].arg!r}: the policy has no image input {extra[0]!r} "
                    f"(its image keys: {sorted(sizes)})"
                )
        sources = []
        try:
            for key, spec in specs.items():
                size = None if sizes is None else tuple(int(v) for v in sizes[key][:2])
                sources.append(spec.open(size=size, max_frame_age_ms=max_frame_age_ms, **common))
        except Exception:
            for s in sources:
                s.close()
            raise
        return cls(sources)

    # ----------------------------------------------------------------- setup
    def check_keys(self, image_keys: Iterable[str], flag: str = "--camera") -> None:
        """ValueError unless the rig has exactly the policy's image keys (naming every missing
        and every extra one)."""
        want = list(image_keys)
        missing = [k for k in want if k not in self.sources]
        extra = [k for k in self.sources if k not in want]
        problems = []
        if missing:
            problems.append(
                f"the policy needs images {missing} but no {flag} gives them "
                f"(add {' '.join(f'{flag} {k}=SOURCE' for k in missing)}; given: {sorted(self.sources)})"
            )
        if extra:
            many = len(extra) > 1
            problems.append(
                f"{flag} key{'s' if many else ''} {', '.join(map(repr, extra))} "
                f"{'are' if many else 'is'} not an image input of the policy (its image keys: {want})"
            )
        if problems:
            raise ValueError("; ".join(problems))

    def start(self, wait_s: float | None = None) -> CameraRig:
        """Start every source; with ``wait_s``, block until each threaded source has a first
        frame and raise CameraError naming every camera that has none (with its error) after
        ``wait_s``. Inline sources (a robot's own renderer) make their frames when read, so
        they are not waited for."""
        for s in self.sources.values():
            s.start()
        if wait_s is not None:
            end = time.monotonic() + wait_s
            problems = []
            for key, s in self.sources.items():
                if not s.threaded:
                    continue
                try:
                    s.wait_first(max(0.0, end - time.monotonic()))
                except CameraError:
                    problems.append(
                        f"{key}={s.describe}: {s.error or 'no frame within ' + format(wait_s, 'g') + ' s'}"
                    )
            if problems:
                raise CameraError("cameras not ready: " + "; ".join(problems))
        return self

    def close(self) -> None:
        for s in self.sources.values():
            s.close()

    def __enter__(self) -> CameraRig:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self.sources)

    def __iter__(self) -> Iterator[str]:
        return iter(self.sources)

    def __getitem__(self, key: str) -> CameraSource:
        return self.sources[key]

    # ------------------------------------------------------------------ tick
    def snapshot(self, now: float | None = None) -> CameraSnapshot:
        """Each key's newest frame now, with staleness (counted per source) and errors."""
        now = time.monotonic() if now is None else now
        frames: dict[str, Frame] = {}
        stale: list[str] = []
        errors: dict[str, str] = {}
        for key, s in self.sources.items():
            f = s.latest()
            if f is not None:
                if f.key != key:  # cannot happen by construction; never send it if it does
                    raise CameraError(f"camera {s.describe} produced a frame for {f.key!r}, expected {key!r}")
                frames[key] = f
            if s.is_stale(now, f):
                stale.append(key)
            if s.state is CameraState.ERROR and s.error:
                errors[key] = s.error
        return CameraSnapshot(now, frames, tuple(stale), errors, tuple(self.sources))

    def encode(
        self,
        snapshot: CameraSnapshot,
        sizes: Mapping[str, tuple[int, ...]],
        *,
        encoding: str = "jpeg",
        jpeg_quality: int = 90,
    ) -> dict[str, Any]:
        """The snapshot's frames as ``{key: csp.v1.Image}`` at the policy's sizes."""
        return encode_frames(snapshot.images(), sizes, encoding=encoding, jpeg_quality=jpeg_quality)

    def stats(self) -> dict[str, dict[str, Any]]:
        """Per key: the source's counters, its state and its last error (for the summary)."""
        return {
            k: {**s.stats.as_dict(), "state": s.state.value, "last_error": s.last_error}
            for k, s in self.sources.items()
        }
