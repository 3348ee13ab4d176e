"""Image encode / decode in csp_protos.codec: both JPEG backends, bad input, and a fuzz.

Every refusal must be a CodecError naming the field (``images.<key>``), decided from the
bytes' length and the header before any pixel is decoded where it can be; nothing else may
escape decode_image, and what it returns always has the promised shape.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from csp_core.contract import ObservationField
from csp_protos import codec
from csp_protos.codec import (
    CodecError,
    Limits,
    ObservationSchema,
    decode_image,
    encode_image,
    jpeg_backend,
    make_observation,
    pb,
    read_image_header,
)

cv2.setNumThreads(1)

try:
    import simplejpeg  # noqa: F401

    BACKENDS = ["simplejpeg", "opencv"]
except ImportError:  # pragma: no cover - the dev install has it
    BACKENDS = ["opencv"]

SHAPE = (16, 24, 3)


def _image(shape=SHAPE, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (4, 6, 3), dtype=np.uint8)
    return cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def _cv2_bytes(ext: str, img: np.ndarray, params=()) -> bytes:
    ok, buf = cv2.imencode(ext, img, list(params))
    assert ok
    return buf.tobytes()


def _jpeg(data: bytes, **kw) -> pb.Image:
    return pb.Image(encoding=pb.Image.JPEG, data=data, **kw)


def _png(data: bytes, **kw) -> pb.Image:
    return pb.Image(encoding=pb.Image.PNG, data=data, **kw)


@pytest.fixture(params=BACKENDS)
def backend(request):
    return request.param


# ------------------------------------------------------------------ round trips
def test_default_backend_is_the_fastest_installed(monkeypatch):
    assert jpeg_backend() == BACKENDS[0]
    assert jpeg_backend("opencv") == "opencv"
    with pytest.raises(ValueError, match="unknown JPEG backend 'pil'"):
        jpeg_backend("pil")


def test_round_trip_keeps_rgb_on_both_backends(backend):
    img = np.zeros(SHAPE, np.uint8)
    img[...] = (200, 30, 10)
    for enc_backend in BACKENDS:
        msg = encode_image(img, "jpeg", 95, backend=enc_backend)
        assert (msg.height, msg.width, msg.channels) == (16, 24, 3)
        out = decode_image(msg, "images.cam", SHAPE, backend=backend)
        assert out.shape == SHAPE and out.dtype == np.uint8
        assert np.abs(out.astype(int) - (200, 30, 10)).max() < 8  # RGB, not BGR
    png = decode_image(encode_image(_image(), "png"), "images.cam", SHAPE, backend=backend)
    assert np.array_equal(png, _image())


def test_backends_decode_the_same_bytes_to_the_same_pixels():
    if len(BACKENDS) < 2:
        pytest.skip("simplejpeg not installed")
    msg = encode_image(_image(seed=3), "jpeg", 90)
    a, b = (decode_image(msg, "images.cam", SHAPE, backend=name) for name in BACKENDS)
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 1


def test_decode_into_a_batch_slot_without_a_copy(backend):
    batch = np.zeros((3, *SHAPE), np.uint8)
    for i, enc in enumerate(("jpeg", "png", "raw")):
        msg = encode_image(_image(seed=i), enc)
        out = decode_image(msg, "images.cam", SHAPE, out=batch[i], backend=backend)
        assert out is batch[i] or np.shares_memory(out, batch[i])
        assert np.array_equal(batch[i], decode_image(msg, "images.cam", SHAPE, backend=backend))
    with pytest.raises(ValueError, match="out must be a writable C-contiguous uint8"):
        decode_image(encode_image(_image(), "jpeg"), "images.cam", SHAPE, out=np.zeros((16, 24), np.uint8))


def test_exif_orientation_is_ignored(backend):
    # APP1 Exif with Orientation = 6 (rotate 90): OpenCV's default would rotate 16x24 -> 24x16.
    tiff = b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", 1) + struct.pack("<HHII", 0x0112, 3, 1, 6)
    tiff += struct.pack("<I", 0)
    app1 = b"Exif\x00\x00" + tiff
    jpg = encode_image(_image(), "jpeg").data
    data = jpg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpg[2:]
    assert decode_image(_jpeg(data), "images.cam", SHAPE, backend=backend).shape == SHAPE


def test_encode_refusals():
    with pytest.raises(CodecError, match=r"JPEG quality must be an integer in 1\.\.100"):
        encode_image(_image(), "jpeg", 0)
    with pytest.raises(CodecError, match="JPEG quality"):
        encode_image(_image(), "jpeg", 90.5)
    with pytest.raises(CodecError, match=r"expected \(H, W, 3\) uint8"):
        encode_image(np.zeros((4, 4, 4), np.uint8))
    with pytest.raises(CodecError, match="empty image"):
        encode_image(np.zeros((0, 4, 3), np.uint8))
    # A non-contiguous view (a crop) is encoded as it looks.
    view = _image((16, 48, 3))[:, ::2]
    assert decode_image(encode_image(view, "png"), "images.cam", SHAPE).shape == SHAPE


# ------------------------------------------------------------------ bad input
def _refused(msg: pb.Image, match: str, backend: str | None = None, **kw) -> CodecError:
    with pytest.raises(CodecError, match=match) as err:
        decode_image(msg, "images.agentview_image", SHAPE, backend=backend, **kw)
    assert err.value.field == "images.agentview_image"
    assert err.value.code == "INVALID_ARGUMENT"
    assert str(err.value).startswith("images.agentview_image: ")
    return err.value


def test_corrupt_jpeg_is_refused(backend):
    good = encode_image(_image(), "jpeg", 90).data
    _refused(_jpeg(good[: len(good) // 2]), "not a decodable JPEG", backend)  # truncated
    _refused(_jpeg(good[:-2]), "truncated: no end-of-image marker", backend)
    _refused(_jpeg(b"\xff\xd8garbage"), "not a decodable JPEG image", backend)
    _refused(_jpeg(b"\x89PNG" + good[4:]), "no JPEG header", backend)  # PNG magic under JPEG
    # No quantization table: libjpeg cannot decode it.
    i = good.index(b"\xff\xdb")
    (length,) = struct.unpack(">H", good[i + 2 : i + 4])
    _refused(_jpeg(good[:i] + good[i + 2 + length :]), "not a decodable JPEG", backend)
    # Entropy-coded data cut short and padded with markers that cannot appear there: libjpeg
    # calls this recoverable (OpenCV, with no strict mode, would fill the rest with grey); the
    # structure walk refuses it for both backends before a decoder runs.
    sos = good.index(b"\xff\xda")
    broken = _jpeg(good[: sos + 20] + b"\xff\xc4" * 40 + b"\xff\xd9")
    _refused(broken, "not a decodable JPEG image \\(truncated: the segment at byte", backend)


def test_zero_byte_and_empty_images():
    for enc in (pb.Image.JPEG, pb.Image.PNG, pb.Image.RAW):
        _refused(pb.Image(encoding=enc, data=b"", height=16, width=24), r"empty image \(0 bytes\)")
    _refused(
        pb.Image(encoding=pb.Image.RAW, data=b"\x00", height=0, width=24), r"raw image is empty \(0x24\)"
    )
    sof0 = b"\xff\xd8\xff\xc0\x00\x11\x08\x00\x00\x00\x18\x03" + b"\x00" * 9 + b"\xff\xd9"
    _refused(_jpeg(sof0), r"JPEG image is empty \(0x24\)")


def test_wrong_size_is_refused_before_decoding(monkeypatch):
    _forbid_decoding(monkeypatch)
    big = encode_image(_image((32, 32, 3)), "jpeg")
    _refused(big, "image is 32x32, expected 16x24")
    _refused(encode_image(_image((32, 32, 3)), "png"), "image is 32x32, expected 16x24")
    _refused(
        pb.Image(encoding=pb.Image.RAW, data=bytes(10), height=16, width=24, channels=3),
        "raw image has 10 bytes, 16x24x3 needs 1152",
    )
    # The message's own height/width must agree with the header when they are set.
    lying = encode_image(_image(), "jpeg")
    lying.height, lying.width = 24, 16
    with pytest.raises(CodecError, match="JPEG header says 16x24 but the message says 24x16"):
        decode_image(lying, "images.agentview_image")


def test_wrong_channel_count_is_refused(monkeypatch):
    gray = cv2.cvtColor(_image(), cv2.COLOR_RGB2GRAY)
    _forbid_decoding(monkeypatch)
    _refused(_jpeg(_cv2_bytes(".jpg", gray)), r"JPEG has 1 channel\(s\) \(grayscale\), expected 3 \(RGB\)")
    _refused(_png(_cv2_bytes(".png", gray)), r"PNG has 1 channel\(s\) \(grayscale\), expected 3")
    rgba = cv2.cvtColor(_image(), cv2.COLOR_RGB2BGRA)
    _refused(_png(_cv2_bytes(".png", rgba)), r"PNG has 4 channel\(s\) \(RGBA\), expected 3")
    _refused(
        _png(_cv2_bytes(".png", _image().astype(np.uint16) * 257)), "PNG has 16-bit samples, expected 8-bit"
    )
    ok = encode_image(_image(), "jpeg")
    ok.channels = 4
    _refused(ok, "has 4 channels, expected 3")
    _refused(
        pb.Image(encoding=pb.Image.RAW, data=bytes(16 * 24), height=16, width=24, channels=1),
        "has 1 channels",
    )


def test_palette_and_cmyk_are_refused():
    pil = pytest.importorskip("PIL.Image")
    import io

    def save(image, fmt):
        buf = io.BytesIO()
        image.save(buf, fmt)
        return buf.getvalue()

    rgb = pil.fromarray(_image())
    _refused(_png(save(rgb.convert("P"), "PNG")), r"PNG has 1 channel\(s\) \(palette\)")
    _refused(_jpeg(save(rgb.convert("CMYK"), "JPEG")), r"JPEG has 4 channel\(s\) \(CMYK\)")
    _refused(_jpeg(save(rgb.convert("L"), "JPEG")), r"JPEG has 1 channel\(s\) \(grayscale\)")


def _forbid_decoding(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("a decoder was called for an image the header already refuses")

    monkeypatch.setattr(cv2, "imdecode", boom)
    try:
        import simplejpeg

        monkeypatch.setattr(simplejpeg, "decode_jpeg", boom)
    except ImportError:  # pragma: no cover
        pass


def test_a_50_mb_image_is_refused_before_decoding(monkeypatch):
    _forbid_decoding(monkeypatch)
    header = encode_image(_image(), "jpeg").data
    huge = header[:-2] + bytes(50 << 20) + b"\xff\xd9"
    err = _refused(_jpeg(huge), r"\d+ encoded bytes exceeds the limit of 8388608")
    assert "50" not in err.field
    _refused(_png(b"\x89PNG" + bytes(50 << 20)), "encoded bytes exceeds the limit")
    # Small bytes that claim a huge image: refused from the header, nothing allocated.
    bomb = bytearray(encode_image(_image(), "jpeg").data)
    i = bomb.index(b"\xff\xc0")
    bomb[i + 5 : i + 9] = struct.pack(">HH", 60000, 60000)
    _refused(_jpeg(bytes(bomb)), "60000x60000 exceeds the limit of 16777216 pixels")
    _refused(
        pb.Image(encoding=pb.Image.RAW, data=b"", height=100_000, width=100_000),
        r"empty image \(0 bytes\)",
    )
    _refused(
        pb.Image(encoding=pb.Image.RAW, data=b"x", height=100_000, width=100_000),
        "100000x100000 exceeds the limit",
    )
    with pytest.raises(CodecError, match="exceeds the limit of 100 pixels"):
        decode_image(encode_image(_image(), "jpeg"), "images.cam", limits=Limits(max_image_pixels=100))


def test_header_reader():
    hdr = read_image_header(encode_image(_image(), "jpeg").data, pb.Image.JPEG)
    assert (hdr.height, hdr.width, hdr.channels, hdr.depth, hdr.layout) == (16, 24, 3, 8, "RGB")
    hdr = read_image_header(encode_image(_image(), "png").data, pb.Image.PNG)
    assert (hdr.height, hdr.width, hdr.channels, hdr.depth, hdr.layout) == (16, 24, 3, 8, "RGB")
    progressive = _cv2_bytes(".jpg", _image(), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert read_image_header(progressive, pb.Image.JPEG).height == 16
    assert decode_image(_jpeg(progressive), "images.cam", SHAPE).shape == SHAPE
    for junk in (b"", b"\xff", b"\xff\xd8", b"\xff\xd8\xff\xc0\x00", b"\xff\xd8\x00\x00\x00\x00"):
        assert read_image_header(junk, pb.Image.JPEG) is None
    assert read_image_header(b"\x89PNG\r\n\x1a\n" + bytes(8), pb.Image.PNG) is None
    assert read_image_header(b"anything", pb.Image.RAW) is None


SCHEMA = ObservationSchema(
    [ObservationField("pos", (3,), "float32"), ObservationField("cam", SHAPE, "uint8")]
)


def test_schema_names_the_image_field_and_keeps_state_and_images_apart():
    good = make_observation({"pos": np.zeros(3, np.float32)}, {"cam": _image()})
    assert SCHEMA.decode(good)["cam"].shape == SHAPE
    bad = make_observation({"pos": np.zeros(3, np.float32)}, {"cam": _image()})
    bad.images["cam"].data = bad.images["cam"].data[:40]
    with pytest.raises(CodecError) as err:
        SCHEMA.decode(bad)
    assert err.value.field == "images.cam"
    gray = make_observation({"pos": np.zeros(3, np.float32)})
    gray.images["cam"].CopyFrom(_png(_cv2_bytes(".png", np.zeros(SHAPE[:2], np.uint8))))
    with pytest.raises(CodecError, match=r"images\.cam: PNG has 1 channel"):
        SCHEMA.decode(gray)
    # An image under a state key, and a state array under an image key.
    swapped = make_observation({"pos": np.zeros(3, np.float32), "cam": _image()}, {"cam": _image()})
    with pytest.raises(CodecError) as err:
        SCHEMA.decode(swapped)
    assert err.value.field == "state.cam"
    swapped = make_observation(
        {"pos": np.zeros(3, np.float32)}, {"cam": _image(), "pos": np.zeros((1, 3, 3), np.uint8)}
    )
    with pytest.raises(CodecError) as err:
        SCHEMA.decode(swapped)
    assert err.value.field == "images.pos"


# ------------------------------------------------------------------ fuzz
def _seeds() -> list[tuple[int, bytes]]:
    img = _image(seed=7)
    return [
        (pb.Image.JPEG, encode_image(img, "jpeg", 90).data),
        (pb.Image.JPEG, _cv2_bytes(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])),
        (pb.Image.JPEG, _cv2_bytes(".jpg", img[..., 0])),
        (pb.Image.PNG, encode_image(img, "png").data),
        (pb.Image.PNG, _cv2_bytes(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGRA))),
        (pb.Image.RAW, img.tobytes()),
    ]


SEEDS = _seeds()


@st.composite
def image_messages(draw):
    encoding, data = draw(st.sampled_from(SEEDS))
    data = bytearray(data)
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["truncate", "flip", "insert", "splice_header", "append"]))
        if not data:
            break
        pos = draw(st.integers(0, len(data) - 1))
        if op == "truncate":
            del data[pos:]
        elif op == "flip":
            data[pos] = draw(st.integers(0, 255))
        elif op == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        elif op == "splice_header":  # the header region is where the parsers are
            end = min(len(data), 64)
            p = draw(st.integers(0, end - 1))
            data[p : p + 2] = draw(st.binary(min_size=2, max_size=2))
        else:
            data += draw(st.binary(max_size=32))
    # Mostly honest message fields, so that most examples reach a decoder; sometimes not.
    # (The conditions test a middle value: hypothesis favours the bounds.)
    if draw(st.integers(0, 9)) == 5:
        encoding = draw(st.sampled_from([0, 1, 2, 3, 9]))
    h, w = (0, 0) if draw(st.integers(0, 3)) == 2 and encoding != pb.Image.RAW else (SHAPE[0], SHAPE[1])
    channels = draw(st.sampled_from([0, 3]))
    if draw(st.integers(0, 9)) == 4:
        dims = st.sampled_from([0, 1, 16, 24, 65535, 1 << 31])
        h, w, channels = draw(dims), draw(dims), draw(st.sampled_from([0, 1, 3, 4]))
    return pb.Image(encoding=encoding, data=bytes(data), height=h, width=w, channels=channels)


@pytest.mark.parametrize("name", BACKENDS)
@settings(
    derandomize=True,
    database=None,
    max_examples=200,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(msg=image_messages(), expected=st.sampled_from([SHAPE, None]), small=st.booleans())
def test_decode_image_fuzz(name, msg, expected, small):
    limits = Limits(max_image_bytes=4096, max_image_pixels=1024) if small else codec.DEFAULT_LIMITS
    try:
        out = decode_image(msg, "images.cam", expected, limits, backend=name)
    except CodecError as exc:
        assert exc.field == "images.cam"
        return
    assert isinstance(out, np.ndarray) and out.dtype == np.uint8 and out.ndim == 3 and out.shape[2] == 3
    if expected is not None:
        assert out.shape == expected
    if msg.height and msg.width:
        assert out.shape[:2] == (msg.height, msg.width)
    assert out.shape[0] * out.shape[1] <= limits.max_image_pixels
