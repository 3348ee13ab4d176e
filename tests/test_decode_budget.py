"""Images whose decoding would cost far more than their size: refused before a decoder runs.

Real attack inputs, built here: a PNG with an honest 64x64 header whose IDAT inflates to
1 GiB (a ~1 MB file), the same against a large spec where the compressed size alone does not
give it away, headers that lie about the size, a progressive JPEG with its scans repeated,
truncated files. Each test forbids the decoders (cv2.imdecode, simplejpeg) so a refusal that
came from libpng/libjpeg after the damage would fail it, and the inflate test counts what
zlib actually produced.
"""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest
from support.bombs import MIB, png_chunk, raw_rows, repeat_last_scan, zero_stream
from support.bombs import png as _png

from csp_protos import image_budget
from csp_protos.codec import CodecError, decode_image, pb, read_image_header

cv2.setNumThreads(1)

FIELD = "images.cam"


def _image(h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


@pytest.fixture
def forbid(monkeypatch):
    """No decoder may see an image the budget refuses."""

    def boom(*a, **k):
        raise AssertionError("a decoder was handed an image the budget should have refused")

    monkeypatch.setattr(cv2, "imdecode", boom)
    simplejpeg = pytest.importorskip("simplejpeg")
    monkeypatch.setattr(simplejpeg, "decode_jpeg", boom)


_REAL_DECOMPRESSOBJ = zlib.decompressobj


class _CountingInflate:
    """The real zlib decompressor, counting what it produced (the bomb must not be inflated)."""

    produced = 0

    def __init__(self) -> None:
        self._d = _REAL_DECOMPRESSOBJ()

    def decompress(self, data, max_length=0):
        if max_length == 0:
            raise AssertionError("an unbounded inflate of untrusted data")
        out = self._d.decompress(data, max_length)
        _CountingInflate.produced += len(out)
        return out

    def __getattr__(self, name):
        return getattr(self._d, name)


@pytest.fixture
def counted(monkeypatch):
    _CountingInflate.produced = 0
    monkeypatch.setattr(image_budget.zlib, "decompressobj", _CountingInflate)
    return _CountingInflate


def _refused(data: bytes, encoding: int, shape: tuple[int, int, int], match: str) -> CodecError:
    with pytest.raises(CodecError, match=match) as err:
        decode_image(pb.Image(encoding=encoding, data=data), FIELD, shape)
    assert err.value.field == FIELD and err.value.code == "INVALID_ARGUMENT"
    return err.value


# ------------------------------------------------------------------ the attack inputs work
def test_the_zero_stream_is_a_real_zlib_stream():
    """The bomb builder makes what it says (checked on 8 MiB: the 1 GiB one has the same form)."""
    assert zlib.decompress(zero_stream(8 * MIB)) == bytes(8 * MIB)


def test_honest_pngs_pass_including_hand_built_and_interlaced_ones():
    img = _image(37, 53)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    assert ok
    np.testing.assert_array_equal(
        decode_image(pb.Image(encoding=pb.Image.PNG, data=buf.tobytes()), FIELD), img
    )
    plain = _png(37, 53, zlib.compress(raw_rows(img)))
    np.testing.assert_array_equal(decode_image(pb.Image(encoding=pb.Image.PNG, data=plain), FIELD), img)
    # Adam7: the seven passes' scanlines, one after the other: libpng decodes exactly this size
    passes = b"".join(
        raw_rows(np.ascontiguousarray(img[y0::dy, x0::dx]))
        for x0, y0, dx, dy in image_budget._ADAM7
        if img[y0::dy, x0::dx].size
    )
    assert len(passes) == image_budget.png_raw_size(37, 53, 3, interlaced=True)
    laced = _png(37, 53, zlib.compress(passes), interlace=1)
    np.testing.assert_array_equal(decode_image(pb.Image(encoding=pb.Image.PNG, data=laced), FIELD), img)


# ------------------------------------------------------------------ PNG bombs
def test_a_64x64_png_inflating_to_1_gib_is_refused_from_its_compressed_size(counted, forbid):
    bomb = _png(64, 64, zero_stream(1024 * MIB))
    assert len(bomb) < 2 * MIB and read_image_header(bomb, pb.Image.PNG).height == 64
    _refused(
        bomb, pb.Image.PNG, (64, 64, 3), r"\d+ bytes of compressed image data, more than 13388 for 64x64"
    )
    assert counted.produced == 0  # refused from the chunk lengths alone


def test_a_png_bomb_under_the_compressed_bound_is_refused_one_step_past_the_header_size(counted, forbid):
    """1024x1024 RGB holds 3 MiB, so a 1 GiB bomb (~1 MB compressed) is not given away by its
    size: the bounded inflate stops it one step past 3 MiB, having produced no more."""
    bomb = _png(1024, 1024, zero_stream(1024 * MIB))
    raw = 1024 * (1 + 1024 * 3)
    assert len(bomb) < image_budget.png_idat_bound(raw)
    _refused(bomb, pb.Image.PNG, (1024, 1024, 3), "inflates past what the header's size holds")
    assert raw < counted.produced <= raw + (1 << 16) + 1


def test_a_header_smaller_than_its_data_is_refused(counted, forbid):
    """The IHDR says 16x16, the data is a real 64x64 image: the inflate bound catches the lie."""
    img = _image(64, 64)
    lying = _png(16, 16, zlib.compress(raw_rows(img), 1))
    _refused(lying, pb.Image.PNG, (16, 16, 3), "compressed image data|inflates past")
    assert counted.produced <= 16 * (1 + 16 * 3) + (1 << 16) + 1


def test_short_or_unfinished_image_data_is_refused(forbid):
    img = _image(16, 16)
    raw = raw_rows(img)
    _refused(
        _png(16, 16, zlib.compress(raw[:-10])),
        pb.Image.PNG,
        (16, 16, 3),
        "inflates to 774 bytes, 16x16 needs 784",
    )
    c = zlib.compressobj()
    unfinished = c.compress(raw) + c.flush(zlib.Z_SYNC_FLUSH)  # no final block
    _refused(_png(16, 16, unfinished), pb.Image.PNG, (16, 16, 3), r"stream unfinished")
    after = zlib.compress(raw) + b"\x00" * 8
    _refused(_png(16, 16, after), pb.Image.PNG, (16, 16, 3), "continues after its zlib stream ends")
    _refused(_png(16, 16, b"\x78\x9c\xff\xff" + raw), pb.Image.PNG, (16, 16, 3), "corrupt image data")


def test_wrong_header_dims_are_refused_before_anything_is_inflated(counted, forbid):
    ok, buf = cv2.imencode(".png", _image(64, 64))
    assert ok
    _refused(buf.tobytes(), pb.Image.PNG, (32, 32, 3), "image is 64x64, expected 32x32")
    _refused(buf.tobytes(), pb.Image.PNG, (64, 32, 3), "image is 64x64, expected 64x32")
    assert counted.produced == 0


def test_truncated_pngs_are_refused(forbid):
    data = cv2.imencode(".png", _image(64, 64))[1].tobytes()
    _refused(data[: len(data) // 2], pb.Image.PNG, (64, 64, 3), r"truncated: the b'IDAT' chunk at byte \d+")
    _refused(data[:-12], pb.Image.PNG, (64, 64, 3), "truncated: no IEND chunk")


def test_metadata_and_chunk_count_bombs_are_refused(forbid):
    raw = zlib.compress(raw_rows(_image(8, 8)))
    ztxt = png_chunk(b"zTXt", b"k\x00\x00" + zlib.compress(bytes(64 * MIB)))
    _refused(_png(8, 8, raw, extra=ztxt), pb.Image.PNG, (8, 8, 3), r"zTXt chunk \(compressed metadata\)")
    iccp = png_chunk(b"iCCP", b"p\x00\x00" + zlib.compress(bytes(MIB)))
    _refused(_png(8, 8, raw, extra=iccp), pb.Image.PNG, (8, 8, 3), "iCCP chunk")
    _refused(
        _png(8, 8, raw, extra=png_chunk(b"ABCD", b"")), pb.Image.PNG, (8, 8, 3), "unexpected critical chunk"
    )
    many = png_chunk(b"tEXt", b"a\x00b") * image_budget.MAX_PNG_CHUNKS
    _refused(_png(8, 8, raw, extra=many), pb.Image.PNG, (8, 8, 3), "more than 4096 chunks")
    bad_ihdr = bytearray(_png(8, 8, raw))
    bad_ihdr[28] = 2  # interlace method 2 does not exist
    _refused(bytes(bad_ihdr), pb.Image.PNG, (8, 8, 3), "interlace 2")


def test_a_few_uncompressed_text_chunks_are_fine():
    img = _image(8, 8)
    extra = png_chunk(b"tEXt", b"Software\x00cam") * 3 + png_chunk(b"pHYs", bytes(9))
    data = _png(8, 8, zlib.compress(raw_rows(img)), extra=extra)
    np.testing.assert_array_equal(decode_image(pb.Image(encoding=pb.Image.PNG, data=data), FIELD), img)


# ------------------------------------------------------------------ JPEG bombs
def _progressive(h: int = 64, w: int = 64) -> bytes:
    ok, buf = cv2.imencode(".jpg", _image(h, w), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert ok
    return buf.tobytes()


def test_a_progressive_jpeg_of_many_repeated_scans_is_refused(forbid):
    good = _progressive()
    assert image_budget.check_jpeg(good) == 10
    bomb = repeat_last_scan(good, 2000)
    assert read_image_header(bomb, pb.Image.JPEG).height == 64
    _refused(bomb, pb.Image.JPEG, (64, 64, 3), "more than 64 scans")


def test_a_jpeg_at_the_scan_limit_still_decodes():
    good = _progressive()
    at_limit = repeat_last_scan(good, image_budget.MAX_JPEG_SCANS - 10)
    assert image_budget.check_jpeg(at_limit) == image_budget.MAX_JPEG_SCANS
    # the repeated refinements change the pixels (libjpeg applies each); the budget lets it by
    got = decode_image(pb.Image(encoding=pb.Image.JPEG, data=at_limit), FIELD, (64, 64, 3), backend="opencv")
    assert got.shape == (64, 64, 3)


def test_segment_and_fill_bombs_are_refused_and_the_header_read_stays_bounded(forbid):
    good = _progressive()
    com = b"\xff\xfe\x00\x02" * 600_000  # 2.4 MB of empty comments before the frame
    many = good[:2] + com + good[2:]
    assert read_image_header(many, pb.Image.JPEG) is None  # gives up after 512 segments
    _refused(many, pb.Image.JPEG, (64, 64, 3), r"no JPEG header")
    fill = good[:2] + b"\xff" * 100 + good[2:]
    _refused(fill, pb.Image.JPEG, (64, 64, 3), r"no JPEG header")
    sof = good.index(b"\xff\xc2")
    (length,) = struct.unpack(">H", good[sof + 2 : sof + 4])
    two_frames = good[: sof + 2 + length] + good[sof : sof + 2 + length] + good[sof + 2 + length :]
    _refused(two_frames, pb.Image.JPEG, (64, 64, 3), "more than one frame header")


def test_truncated_and_scanless_jpegs_are_refused(forbid):
    good = _progressive()
    _refused(good[: len(good) // 2], pb.Image.JPEG, (64, 64, 3), r"truncated")
    _refused(good[:-2], pb.Image.JPEG, (64, 64, 3), r"truncated: no end-of-image marker")
    sos = good.index(b"\xff\xda")
    _refused(good[:sos] + b"\xff\xd9", pb.Image.JPEG, (64, 64, 3), r"\(no scan\)")


def test_the_next_marker_is_found_wherever_the_search_windows_split_the_scan():
    """Markers are searched for in growing numpy windows: one split across a window edge, or
    after megabytes of FF 00 stuffing, is still found; a restart marker is not an end."""
    good = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    sos = good.index(b"\xff\xda")
    head = good[: sos + 2 + ((good[sos + 2] << 8) | good[sos + 3])]
    edge = image_budget._MARKER_WINDOW
    for pad in (0, 1, edge - 2, edge - 1, edge, edge + 1, 3 * edge - 1, 3 * edge):
        assert image_budget.check_jpeg(head + bytes(pad) + b"\xff\xd9") == 1, pad
    assert image_budget.check_jpeg(head + b"\xff\x00" * (2 * MIB) + b"\xff\xd0\xff\xd9") == 1
    with pytest.raises(image_budget.ImageRefused, match="no end-of-image marker"):
        image_budget.check_jpeg(head + b"\xff\x00" * edge + b"\xff\xd7")
