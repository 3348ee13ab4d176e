"""The one codec between numpy and the ``csp.v1`` messages (tensors, images, observations).

Why one module: the server validates what arrives and the client builds what it sends; if
the two had their own ideas of byte order, dtype names or image layout, every mismatch would
be a silent wrong action. Both import this module.

Rules (also in ``policy.proto``):

* a ``Tensor`` is little-endian, C-order; ``len(data)`` must equal ``prod(shape) * itemsize``;
* images decode to ``(H, W, 3)`` uint8 **RGB**, straight into one buffer (simplejpeg when
  installed, else OpenCV's ``IMREAD_COLOR_RGB``: no BGR copy); JPEG/PNG headers are read
  *before* decoding, so an oversize, mis-sized or non-RGB image is refused without
  allocating it;
* every refusal is a :class:`CodecError` whose ``field`` names the offending part
  (``state.<key>``, ``images.<key>``, ``instruction``) so transports can map it to
  INVALID_ARGUMENT with a useful message. Nothing here unpickles anything.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from csp_core.contract import ObservationField, PolicySpec, Stage
from csp_protos.image_budget import ImageRefused, check_jpeg, check_png, jpeg_frame

try:
    from csp_protos.v1 import policy_pb2 as pb
except ImportError as exc:  # pragma: no cover - only on a checkout that was never built
    raise ImportError(str(exc)) from None

__all__ = [
    "ChunkMessage",
    "CodecError",
    "Limits",
    "ObservationSchema",
    "Timings",
    "decode_chunk",
    "decode_image",
    "dtype_from_proto",
    "dtype_to_proto",
    "encode_chunk",
    "encode_error",
    "encode_image",
    "from_tensor",
    "image_header_size",
    "jpeg_backend",
    "make_observation",
    "pb",
    "read_image_header",
    "spec_from_proto",
    "spec_to_proto",
    "to_tensor",
]

_NP_BY_PROTO: dict[int, np.dtype] = {
    pb.FLOAT32: np.dtype("<f4"),
    pb.FLOAT64: np.dtype("<f8"),
    pb.FLOAT16: np.dtype("<f2"),
    pb.UINT8: np.dtype("u1"),
    pb.INT8: np.dtype("i1"),
    pb.INT32: np.dtype("<i4"),
    pb.INT64: np.dtype("<i8"),
    pb.BOOL: np.dtype("?"),
}
_PROTO_BY_NAME: dict[str, int] = {np.dtype(v).name: k for k, v in _NP_BY_PROTO.items()}


class CodecError(ValueError):
    """A malformed message part. ``code`` is a gRPC status name, ``field`` the part's path."""

    def __init__(self, field: str, message: str, code: str = "INVALID_ARGUMENT") -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field
        self.detail = message
        self.code = code


@dataclass(frozen=True)
class Limits:
    """Upper bounds on what one observation may make the receiver allocate."""

    max_tensor_bytes: int = 16 << 20
    max_image_bytes: int = 8 << 20  # encoded size
    max_image_pixels: int = 4096 * 4096


DEFAULT_LIMITS = Limits()
#: Most dimensions a tensor may have (numpy's own limit is 64; no policy input needs more).
MAX_DIMS = 8


def dtype_to_proto(dtype: np.dtype | str | type) -> int:
    name = np.dtype(dtype).name
    try:
        return _PROTO_BY_NAME[name]
    except KeyError:
        raise CodecError("", f"dtype {name} has no csp.v1.DType") from None


def dtype_from_proto(code: int, field: str = "") -> np.dtype:
    try:
        return _NP_BY_PROTO[code]
    except KeyError:
        raise CodecError(field, f"unknown or unspecified dtype {code}") from None


def to_tensor(array: np.ndarray, out: pb.Tensor | None = None) -> pb.Tensor:
    """numpy -> ``Tensor`` (fills ``out`` in place when given, e.g. a map entry)."""
    a = np.asarray(array)
    code = dtype_to_proto(a.dtype)
    le = _NP_BY_PROTO[code]
    if a.dtype != le or not a.flags.c_contiguous:
        a = np.ascontiguousarray(a, dtype=le)
    msg = pb.Tensor() if out is None else out
    msg.dtype = code  # type: ignore[assignment]
    del msg.shape[:]
    msg.shape.extend(a.shape)
    msg.data = a.tobytes()
    return msg


def from_tensor(msg: pb.Tensor, field: str = "tensor", limits: Limits = DEFAULT_LIMITS) -> np.ndarray:
    """``Tensor`` -> read-only numpy view of its bytes (no copy), after checking its size."""
    dtype = dtype_from_proto(msg.dtype, field)
    if len(msg.shape) > MAX_DIMS:
        raise CodecError(field, f"{len(msg.shape)} dimensions exceeds the limit of {MAX_DIMS}")
    shape = tuple(int(s) for s in msg.shape)
    if any(s < 0 for s in shape):
        raise CodecError(field, f"negative dimension in shape {list(shape)}")
    # Each dimension on its own, before the product: [0, 2**62, 2**62] holds no bytes but no
    # array of that shape can exist (numpy refuses it, which used to surface as INTERNAL).
    if any(s > limits.max_tensor_bytes for s in shape):
        shown = list(shape) if len(shape) <= MAX_DIMS else f"{len(shape)} dims"
        raise CodecError(
            field, f"a dimension of shape {shown} exceeds the limit of {limits.max_tensor_bytes} bytes"
        )
    n = math.prod(shape)
    expected = n * dtype.itemsize
    if expected > limits.max_tensor_bytes:
        raise CodecError(field, f"{expected} bytes exceeds the limit of {limits.max_tensor_bytes}")
    if len(msg.data) != expected:
        raise CodecError(
            field, f"has {len(msg.data)} bytes but shape {list(shape)} of {dtype.name} needs {expected}"
        )
    return np.frombuffer(msg.data, dtype=dtype).reshape(shape)


# -- images ---------------------------------------------------------------------------------
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_PNG_LAYOUT = {
    0: (1, "grayscale"),
    2: (3, "RGB"),
    3: (1, "palette"),
    4: (2, "grayscale+alpha"),
    6: (4, "RGBA"),
}
_JPEG_LAYOUT = {1: "grayscale", 3: "RGB", 4: "CMYK"}
#: JPEG codecs, fastest first (bench/bench_image_path.py); see :func:`jpeg_backend`.
JPEG_BACKENDS = ("simplejpeg", "opencv")
_jpeg_default: list[str] = []


@dataclass(frozen=True)
class ImageHeader:
    """What a JPEG SOF or PNG IHDR header says, read without decoding a pixel."""

    height: int
    width: int
    channels: int  # colour channels stored (3 for RGB / YCbCr)
    depth: int  # bits per sample
    layout: str  # "RGB", "grayscale", "RGBA", "palette", "CMYK", ...


def read_image_header(data: bytes, encoding: int) -> ImageHeader | None:
    """The :class:`ImageHeader` of a PNG (IHDR) or JPEG (first SOF), or None if there is none."""
    if encoding == pb.Image.PNG:
        if len(data) < 26 or not data.startswith(_PNG_SIG) or data[12:16] != b"IHDR":
            return None
        w, h = struct.unpack(">II", data[16:24])
        channels, layout = _PNG_LAYOUT.get(data[25], (0, f"color type {data[25]}"))
        return ImageHeader(int(h), int(w), channels, int(data[24]), layout)
    if encoding == pb.Image.JPEG:
        i = jpeg_frame(data)  # a bounded walk: no Python loop per byte of a hostile file
        if i is None or i + 8 > len(data):
            return None
        depth, h, w, nf = struct.unpack(">BHHB", data[i + 2 : i + 8])
        return ImageHeader(int(h), int(w), int(nf), int(depth), _JPEG_LAYOUT.get(nf, f"{nf}-component"))
    return None


def image_header_size(data: bytes, encoding: int) -> tuple[int, int] | None:
    """``(height, width)`` from a PNG IHDR or JPEG SOF header, without decoding pixels."""
    hdr = read_image_header(data, encoding)
    return None if hdr is None else (hdr.height, hdr.width)


def jpeg_backend(name: str | None = None) -> str:
    """The JPEG codec :func:`encode_image` / :func:`decode_image` use.

    ``name`` picks one explicitly (``"simplejpeg"`` or ``"opencv"``); by default it is
    ``$CSP_JPEG_BACKEND`` when set, else simplejpeg when installed (libjpeg-turbo straight to
    RGB, measured faster), else OpenCV. The default is resolved once per process.
    """
    if name is None:
        if not _jpeg_default:
            import os

            env = os.environ.get("CSP_JPEG_BACKEND", "").strip().lower()
            if env:
                _jpeg_default.append(jpeg_backend(env))
            else:
                try:
                    import simplejpeg
                except ImportError:
                    _jpeg_default.append("opencv")
                else:
                    _jpeg_default.append("simplejpeg")
        return _jpeg_default[0]
    if name not in JPEG_BACKENDS:
        raise ValueError(f"unknown JPEG backend {name!r} (one of {', '.join(JPEG_BACKENDS)})")
    if name == "simplejpeg":
        try:
            import simplejpeg  # noqa: F401
        except ImportError:
            raise ImportError("JPEG backend 'simplejpeg' is not installed: pip install simplejpeg") from None
    return name


def _cv2_rgb_flags() -> tuple[Any, int, bool]:
    """OpenCV and the imdecode flags that give RGB directly (OpenCV >= 4.10), EXIF ignored."""
    import cv2

    rgb = hasattr(cv2, "IMREAD_COLOR_RGB")
    flags = (cv2.IMREAD_COLOR_RGB if rgb else cv2.IMREAD_COLOR) | cv2.IMREAD_IGNORE_ORIENTATION
    return cv2, flags, rgb


def encode_image(
    rgb: np.ndarray, encoding: str = "jpeg", quality: int = 90, *, backend: str | None = None
) -> pb.Image:
    """``(H, W, 3)`` uint8 RGB -> ``Image`` (``"jpeg"``, ``"png"`` or ``"raw"``).

    JPEG takes RGB as it is with simplejpeg (no BGR copy), 4:2:0 chroma like OpenCV's default;
    ``quality`` is 1..100. ``backend`` overrides :func:`jpeg_backend`.
    """
    a = np.asarray(rgb)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise CodecError("image", f"expected (H, W, 3) uint8, got {a.shape} {a.dtype}")
    h, w, c = a.shape
    if h == 0 or w == 0:
        raise CodecError("image", f"empty image {h}x{w}")
    a = np.ascontiguousarray(a)
    if encoding == "raw":
        return pb.Image(encoding=pb.Image.RAW, data=a.tobytes(), height=h, width=w, channels=c)
    if encoding == "jpeg":
        if isinstance(quality, bool) or not isinstance(quality, (int, np.integer)) or not 1 <= quality <= 100:
            raise CodecError("image", f"JPEG quality must be an integer in 1..100, got {quality!r}")
        if jpeg_backend(backend) == "simplejpeg":
            import simplejpeg

            data = simplejpeg.encode_jpeg(a, int(quality), "RGB", "420")
            return pb.Image(encoding=pb.Image.JPEG, data=data, height=h, width=w, channels=c)
        import cv2

        ok, buf = cv2.imencode(
            ".jpg", cv2.cvtColor(a, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
        )
        enc = pb.Image.JPEG
    elif encoding == "png":
        import cv2

        ok, buf = cv2.imencode(".png", cv2.cvtColor(a, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        enc = pb.Image.PNG
    else:
        raise CodecError("image", f"unknown encoding {encoding!r} (jpeg, png, raw)")
    if not ok:
        raise CodecError("image", f"{encoding} encoding failed")
    return pb.Image(encoding=enc, data=buf.tobytes(), height=h, width=w, channels=c)


def _check_out(out: np.ndarray, shape: tuple[int, int, int], field: str) -> None:
    if out.dtype != np.uint8 or out.shape != shape or not out.flags.c_contiguous or not out.flags.writeable:
        # A caller's bug, not the sender's: a plain ValueError, never INVALID_ARGUMENT.
        raise ValueError(
            f"{field}: out must be a writable C-contiguous uint8 array of shape {list(shape)}, "
            f"got {list(out.shape)} {out.dtype}"
        )


def decode_image(
    msg: pb.Image,
    field: str = "image",
    expected_shape: tuple[int, ...] | None = None,
    limits: Limits = DEFAULT_LIMITS,
    *,
    out: np.ndarray | None = None,
    backend: str | None = None,
) -> np.ndarray:
    """``Image`` -> ``(H, W, 3)`` uint8 RGB, refusing oversize, undecodable or mis-sized images.

    Everything that can be refused from the bytes' length and the header is refused before a
    pixel is decoded: encoded size, pixel count, size against ``expected_shape`` and the
    message's ``height``/``width``/``channels``, and anything but 8-bit 3-channel colour
    (grayscale, alpha, palette, CMYK, 16-bit: refused, never converted). JPEG decodes straight
    to RGB in one buffer (simplejpeg, or OpenCV's ``IMREAD_COLOR_RGB``), PNG with OpenCV the
    same way; EXIF orientation is ignored. ``out`` (a writable C-contiguous uint8 array of the
    image's shape, e.g. one slot of a batch) receives the pixels instead of a new array;
    ``backend`` overrides :func:`jpeg_backend`. RAW without ``out`` returns a read-only view
    of the message's bytes. Every refusal is a :class:`CodecError` naming ``field``.
    """
    data = msg.data
    if len(data) > limits.max_image_bytes:
        raise CodecError(field, f"{len(data)} encoded bytes exceeds the limit of {limits.max_image_bytes}")
    if msg.encoding not in (pb.Image.RAW, pb.Image.JPEG, pb.Image.PNG):
        raise CodecError(field, "image encoding must be RAW, JPEG or PNG")
    if not data:
        raise CodecError(field, "empty image (0 bytes)")
    if msg.channels not in (0, 3):
        raise CodecError(field, f"has {msg.channels} channels, expected 3 (RGB)")
    kind = {pb.Image.RAW: "raw", pb.Image.JPEG: "JPEG", pb.Image.PNG: "PNG"}[msg.encoding]
    if msg.encoding == pb.Image.RAW:
        h, w = int(msg.height), int(msg.width)
    else:
        hdr = read_image_header(data, msg.encoding)
        if hdr is None:
            raise CodecError(field, f"not a decodable {kind} image (no {kind} header)")
        h, w = hdr.height, hdr.width
    if h == 0 or w == 0:
        raise CodecError(field, f"{kind} image is empty ({h}x{w})")
    if h * w > limits.max_image_pixels:
        raise CodecError(field, f"{h}x{w} exceeds the limit of {limits.max_image_pixels} pixels")
    if expected_shape is not None and (h, w, 3) != tuple(expected_shape):
        exp = tuple(expected_shape)
        if len(exp) == 3 and exp[2] == 3:
            raise CodecError(field, f"image is {h}x{w}, expected {exp[0]}x{exp[1]}")
        raise CodecError(field, f"image has shape {[h, w, 3]}, expected {list(exp)}")
    if msg.encoding != pb.Image.RAW:
        if msg.height and msg.width and (h, w) != (msg.height, msg.width):
            raise CodecError(
                field, f"{kind} header says {h}x{w} but the message says {msg.height}x{msg.width}"
            )
        if hdr.layout != "RGB" or hdr.channels != 3:
            raise CodecError(field, f"{kind} has {hdr.channels} channel(s) ({hdr.layout}), expected 3 (RGB)")
        if hdr.depth != 8:
            raise CodecError(field, f"{kind} has {hdr.depth}-bit samples, expected 8-bit")
    shape = (h, w, 3)
    if out is not None:
        _check_out(out, shape, field)
    if msg.encoding == pb.Image.RAW:
        if len(data) != h * w * 3:
            raise CodecError(field, f"raw image has {len(data)} bytes, {h}x{w}x3 needs {h * w * 3}")
        img = np.frombuffer(data, dtype=np.uint8).reshape(shape)
        if out is not None:
            np.copyto(out, img)
            img = out
        return img
    # What decoding will cost, from the bytes' structure (csp_protos.image_budget): an inflate
    # bomb, repeated scans, truncation (which OpenCV would fill with grey) are refused here.
    try:
        if msg.encoding == pb.Image.PNG:
            check_png(data, h, w, 3)
        else:
            check_jpeg(data)
    except ImageRefused as exc:
        raise CodecError(field, f"not a decodable {kind} image ({exc})") from None
    # The codec is chosen (and imported) outside the try: a missing or unknown backend is the
    # server's configuration, not the sender's bytes.
    use_simplejpeg = msg.encoding == pb.Image.JPEG and jpeg_backend(backend) == "simplejpeg"
    if use_simplejpeg:
        import simplejpeg
    else:
        cv2, flags, rgb = _cv2_rgb_flags()
    try:
        if use_simplejpeg:
            img = simplejpeg.decode_jpeg(data, colorspace="RGB", buffer=out, strict=True)
        else:
            img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
            if img is not None and not rgb:
                cv2.cvtColor(img, cv2.COLOR_BGR2RGB, dst=img)  # in place: no second frame
            if img is not None and out is not None and img.shape == shape:
                np.copyto(out, img)
                img = out
    except Exception as exc:  # ValueError, cv2.error: whatever a decoder raises on hostile bytes
        raise CodecError(field, f"not a decodable {kind} image ({type(exc).__name__}: {exc})") from None
    if img is None:
        raise CodecError(field, f"not a decodable {kind} image")
    if img.shape != shape or img.dtype != np.uint8:
        raise CodecError(field, f"decoded {list(img.shape)} {img.dtype} but the header says {h}x{w}x3")
    return img


# -- policy spec ----------------------------------------------------------------------------
def spec_to_proto(spec: PolicySpec) -> pb.PolicySpec:
    """:class:`csp_core.contract.PolicySpec` -> ``csp.v1.PolicySpec`` (what ``GetSpec`` sends)."""
    return pb.PolicySpec(
        method=spec.method,
        chunk=spec.chunk,
        split=spec.split,
        control_hz=spec.control_hz,
        action_dim=spec.action_dim,
        spectral_dims=spec.spectral_dims,
        gripper_dims=spec.gripper_dims,
        observation=[
            pb.ObservationField(
                key=f.key, dtype=dtype_to_proto(f.dtype), shape=list(f.shape), is_image=f.is_image
            )
            for f in spec.observation
        ],
        instructions=spec.instructions,
        model_version=spec.model_version,
        coarse_available=spec.coarse_available,
        max_batch=spec.max_batch,
        action_names=spec.action_names,
        free_text=spec.free_text,
    )


def spec_from_proto(msg: pb.PolicySpec) -> PolicySpec:
    """``csp.v1.PolicySpec`` -> :class:`PolicySpec`; a spec that breaks the contract (an
    image flag that disagrees with its dtype, a bad dimension) is a :class:`CodecError`."""
    fields = []
    for i, f in enumerate(msg.observation):
        where = f"spec.observation[{i}]"
        dtype = dtype_from_proto(f.dtype, where).name
        try:
            field = ObservationField(f.key, tuple(int(s) for s in f.shape), dtype)
        except ValueError as exc:
            raise CodecError(where, str(exc)) from None
        if field.is_image != bool(f.is_image):
            raise CodecError(where, f"is_image={f.is_image} contradicts dtype {dtype} of {f.key!r}")
        fields.append(field)
    try:
        return PolicySpec(
            chunk=int(msg.chunk),
            control_hz=float(msg.control_hz),
            action_dim=int(msg.action_dim),
            split=int(msg.split),
            spectral_dims=tuple(int(d) for d in msg.spectral_dims),
            gripper_dims=tuple(int(d) for d in msg.gripper_dims),
            observation=tuple(fields),
            instructions=tuple(msg.instructions),
            method=msg.method,
            model_version=msg.model_version,
            coarse_available=bool(msg.coarse_available),
            max_batch=int(msg.max_batch),
            action_names=tuple(msg.action_names),
            free_text=bool(msg.free_text),
        )
    except ValueError as exc:
        raise CodecError("spec", str(exc)) from None


# -- observations ---------------------------------------------------------------------------
class ObservationSchema:
    """What a policy expects: per key its shape and dtype, from the policy's fields."""

    def __init__(self, fields: Iterable[ObservationField]) -> None:
        self.fields: dict[str, ObservationField] = {f.key: f for f in fields}
        self._dtypes = {k: f.np_dtype for k, f in self.fields.items()}
        self.state_keys = [k for k, f in self.fields.items() if not f.is_image]
        self.image_keys = [k for k, f in self.fields.items() if f.is_image]

    def _check_keys(self, given: Iterable[str], expected: list[str], prefix: str) -> None:
        given_set = set(given)
        unknown = sorted(given_set - set(expected))
        if unknown:
            key = unknown[0] if len(unknown[0]) <= 80 else unknown[0][:80] + "..."
            raise CodecError(f"{prefix}.{key}", f"unknown key (expected {prefix} keys {expected})")
        missing = [k for k in expected if k not in given_set]
        if missing:
            raise CodecError(f"{prefix}.{missing[0]}", "missing")

    def check_array(self, key: str, array: np.ndarray, field: str, *, cast: bool = False) -> np.ndarray:
        """Check one array against its spec. ``cast=True`` accepts any real dtype (openpi
        clients send float64) and converts; otherwise the dtype must match exactly."""
        spec = self.fields[key]
        want = self._dtypes[key]
        a = np.asarray(array)
        if a.dtype != want:
            if not cast or a.dtype.kind not in "biuf" or (want.kind == "u" and a.dtype.kind == "f"):
                raise CodecError(field, f"dtype {a.dtype.name}, expected {want.name}")
            if want.kind in "iu" and not np.can_cast(a.dtype, want) and a.size:
                _check_int_range(a, want, field)  # astype would wrap: 300 -> 44, -1 -> 255
            a = a.astype(want)
        if a.shape != spec.shape:
            raise CodecError(field, f"shape {list(a.shape)}, expected {list(spec.shape)}")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise CodecError(field, "contains NaN or inf")
        return a

    def decode(self, msg: pb.Observation, limits: Limits = DEFAULT_LIMITS) -> dict[str, np.ndarray]:
        """``Observation`` -> ``{key: array}`` with every key of the schema, each checked."""
        self._check_keys(msg.state.keys(), self.state_keys, "state")
        self._check_keys(msg.images.keys(), self.image_keys, "images")
        out: dict[str, np.ndarray] = {}
        for key in self.state_keys:
            field = f"state.{key}"
            out[key] = self.check_array(key, from_tensor(msg.state[key], field, limits), field)
        for key in self.image_keys:
            field = f"images.{key}"
            out[key] = self.check_array(
                key, decode_image(msg.images[key], field, self.fields[key].shape, limits), field
            )
        return out

    def check_mapping(self, obs: Mapping[str, Any], *, cast: bool = True) -> dict[str, np.ndarray]:
        """A plain ``{key: array}`` (openpi requests) -> checked arrays; same rules as decode.

        Keys must be text (a msgpack map may also carry binary keys) and values rectangular
        numbers: anything else is refused naming the key, never an INTERNAL from numpy.
        """
        for k in obs:
            if not isinstance(k, str):
                raise CodecError("obs", f"keys must be strings, got {type(k).__name__} {_short(k)}")
        self._check_keys(obs.keys(), list(self.fields), "obs")
        out = {}
        for k in self.fields:
            field = f"obs.{k}"
            try:
                a = np.asarray(obs[k])
            except (ValueError, TypeError) as exc:
                raise CodecError(field, f"not a rectangular array ({_short(exc)})") from None
            out[k] = self.check_array(k, a, field, cast=cast)
        return out


def _check_int_range(a: np.ndarray, want: np.dtype, field: str) -> None:
    """Refuse values an integer cast would not keep (numpy wraps them silently, a NaN becomes
    any integer), so an openpi image of int64 300 is an error, not a pixel of 44."""
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise CodecError(field, "contains NaN or inf")
    info = np.iinfo(want)
    lo, hi = a.min(), a.max()
    if lo < info.min or hi > info.max:
        bad = lo if lo < info.min else hi
        raise CodecError(field, f"value {bad} is out of range for {want.name} ({info.min}..{info.max})")


def _short(x: object, limit: int = 80) -> str:
    text = repr(x)
    return text if len(text) <= limit else text[:limit] + "..."


def make_observation(
    state: Mapping[str, np.ndarray],
    images: Mapping[str, np.ndarray | pb.Image] | None = None,
    *,
    instruction: str = "",
    session_id: str = "",
    tick: int = 0,
    coarse_first: bool = False,
    return_coefficients: bool = False,
    request_id: int = 0,
    timeout_ms: int = 0,
    image_encoding: str = "jpeg",
) -> pb.Observation:
    """Build an ``Observation`` (the client side of :meth:`ObservationSchema.decode`)."""
    msg = pb.Observation(
        session_id=session_id,
        tick=tick,
        instruction=instruction,
        coarse_first=coarse_first,
        return_coefficients=return_coefficients,
        request_id=request_id,
        timeout_ms=timeout_ms,
    )
    for key, value in state.items():
        to_tensor(np.asarray(value), msg.state[key])
    for key, img in (images or {}).items():
        msg.images[key].CopyFrom(img if isinstance(img, pb.Image) else encode_image(img, image_encoding))
    return msg


@dataclass(frozen=True)
class Timings:
    """Server-side timings of one chunk, in milliseconds (``csp.v1.Timings``)."""

    queue_ms: float = 0.0
    infer_ms: float = 0.0
    total_ms: float = 0.0
    batch_size: int = 0


@dataclass(frozen=True)
class ChunkMessage:
    """A decoded ``ActionChunk``: read-only arrays that view the message's bytes."""

    start_tick: int
    actions: np.ndarray
    stage: Stage
    model_version: str
    session_id: str
    request_id: int
    timings: Timings
    coeff_low: np.ndarray | None = None
    coeff_high: np.ndarray | None = None


def decode_chunk(msg: pb.ActionChunk, limits: Limits = DEFAULT_LIMITS) -> ChunkMessage:
    """``ActionChunk`` -> :class:`ChunkMessage`; actions must be a finite 2-D float tensor."""
    actions = from_tensor(msg.actions, "actions", limits)
    if actions.ndim != 2 or actions.dtype.kind != "f":
        raise CodecError(
            "actions", f"expected a (K, A) float tensor, got {list(actions.shape)} {actions.dtype}"
        )
    if not np.isfinite(actions).all():
        raise CodecError("actions", "contains NaN or inf")
    t = msg.timings
    return ChunkMessage(
        start_tick=int(msg.start_tick),
        actions=actions,
        stage=Stage(msg.stage) if msg.stage in Stage._value2member_map_ else Stage.UNSPECIFIED,
        model_version=msg.model_version,
        session_id=msg.session_id,
        request_id=int(msg.request_id),
        timings=Timings(t.queue_ms, t.infer_ms, t.total_ms, int(t.batch_size)),
        coeff_low=from_tensor(msg.coeff_low, "coeff_low", limits) if msg.HasField("coeff_low") else None,
        coeff_high=from_tensor(msg.coeff_high, "coeff_high", limits) if msg.HasField("coeff_high") else None,
    )


def encode_chunk(
    actions: np.ndarray,
    *,
    stage: Stage,
    timings: Timings,
    start_tick: int = 0,
    model_version: str = "",
    session_id: str = "",
    request_id: int = 0,
    coeff_low: np.ndarray | None = None,
    coeff_high: np.ndarray | None = None,
) -> pb.ActionChunk:
    """Plain values -> ``ActionChunk`` (the inverse of :func:`decode_chunk`); coefficients
    only when given. ``Stage`` values are ``csp.v1.Stage``'s."""
    out = pb.ActionChunk(
        start_tick=start_tick,
        stage=int(stage),
        model_version=model_version,
        session_id=session_id,
        request_id=request_id,
    )
    to_tensor(actions, out.actions)
    if coeff_low is not None:
        to_tensor(coeff_low, out.coeff_low)
    if coeff_high is not None:
        to_tensor(coeff_high, out.coeff_high)
    t = out.timings
    t.queue_ms = timings.queue_ms
    t.infer_ms = timings.infer_ms
    t.total_ms = timings.total_ms
    t.batch_size = timings.batch_size
    return out


def encode_error(
    code: str, message: str, field: str = "", request_id: int = 0, session_id: str = ""
) -> pb.Error:
    """Plain values -> ``csp.v1.Error`` (a gRPC status name as ``code``)."""
    return pb.Error(code=code, message=message, field=field, request_id=request_id, session_id=session_id)
