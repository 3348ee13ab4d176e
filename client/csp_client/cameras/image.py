"""Frames to what goes on the wire: resize to the bundle's size, then encode.

The client never sends a full-resolution frame: :func:`fit_to` brings a camera frame to the
policy's ``(H, W)`` (centre crop to the target aspect ratio, then ``INTER_AREA``, the
resampling that averages source pixels instead of aliasing them), and :func:`encode_frame`
does that and encodes (JPEG at ``jpeg_quality`` by default) with ``csp_protos.codec``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["encode_frame", "encode_frames", "fit_to"]


def fit_to(image: np.ndarray, size: tuple[int, int], *, crop: bool = True) -> np.ndarray:
    """``(h, w, 3)`` uint8 -> ``(size[0], size[1], 3)`` uint8, C-contiguous.

    ``crop=True`` (default) first cuts the centre of the frame to the target's aspect ratio
    (a 640x480 webcam frame -> its central 480x480 for a square policy input), so nothing is
    stretched; ``crop=False`` resizes the whole frame, changing its aspect ratio. Downscaling
    uses ``INTER_AREA``, upscaling ``INTER_LINEAR``. A frame already at ``size`` is returned
    as it is (no copy when it is contiguous). Channel order is kept.
    """
    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) uint8 frame, got {a.shape} {a.dtype}")
    h, w = int(size[0]), int(size[1])
    if h <= 0 or w <= 0:
        raise ValueError(f"size must be (height, width) > 0, got {tuple(size)}")
    ih, iw = a.shape[:2]
    if ih == 0 or iw == 0:
        raise ValueError(f"empty frame {ih}x{iw}")
    if crop and ih * w != iw * h:
        if iw * h > ih * w:  # too wide: keep the full height
            cw = max(1, round(ih * w / h))
            x0 = (iw - cw) // 2
            a = a[:, x0 : x0 + cw]
        else:  # too tall: keep the full width
            ch = max(1, round(iw * h / w))
            y0 = (ih - ch) // 2
            a = a[y0 : y0 + ch]
        ih, iw = a.shape[:2]
    if (ih, iw) == (h, w):
        return np.ascontiguousarray(a)
    import cv2

    interp = cv2.INTER_AREA if h <= ih and w <= iw else cv2.INTER_LINEAR
    return cv2.resize(a, (w, h), interpolation=interp)


def encode_frame(
    image: np.ndarray,
    size: tuple[int, int],
    *,
    encoding: str = "jpeg",
    jpeg_quality: int = 90,
    crop: bool = True,
) -> Any:
    """Resize an RGB frame to ``size`` and encode it: a ``csp.v1.Image`` for the request.

    ``encoding`` is ``jpeg`` (at ``jpeg_quality``, 1..100), ``png`` or ``raw``; the result
    goes straight into ``make_observation(images={key: ...})``.
    """
    from csp_protos.codec import encode_image

    return encode_image(fit_to(image, size, crop=crop), encoding, jpeg_quality)


def encode_frames(
    images: Mapping[str, np.ndarray],
    sizes: Mapping[str, tuple[int, ...]],
    *,
    encoding: str = "jpeg",
    jpeg_quality: int = 90,
    crop: bool = True,
) -> dict[str, Any]:
    """``{key: RGB frame}`` -> ``{key: csp.v1.Image}``, each at ``sizes[key][:2]``.

    ``sizes`` is the policy's image shapes (``{key: (H, W, 3)}`` from the spec works as it
    is); a key without a size is a ValueError naming it.
    """
    out = {}
    for key, img in images.items():
        if key not in sizes:
            raise ValueError(f"images.{key}: the policy has no image input {key!r} (has {sorted(sizes)})")
        h, w = sizes[key][:2]
        out[key] = encode_frame(img, (h, w), encoding=encoding, jpeg_quality=jpeg_quality, crop=crop)
    return out
