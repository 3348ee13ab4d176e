"""What a compressed image may cost to decode, checked from its bytes before a decoder runs.

Why: libpng and libjpeg trust the file. A PNG whose IHDR says 64x64 may carry an IDAT stream
that inflates to gigabytes, and libpng inflates all of it (an 8 MB file took a server 50 s);
a progressive JPEG may repeat its scans thousands of times and libjpeg re-decodes every block
for each one. So before :func:`csp_protos.codec.decode_image` hands bytes to a decoder, this
module walks their structure with bounded work and refuses what a camera would never send:

* PNG: every chunk is walked (at most :data:`MAX_PNG_CHUNKS`), the IDAT stream is inflated
  here with ``max_length`` so at most one byte past what the header's size needs is ever
  produced (``height * (1 + width * pixel_bytes)``, or the Adam7 passes' sum), and it must
  end exactly there; compressed metadata chunks (``zTXt``, ``iTXt``, ``iCCP``: a second
  inflate inside libpng) and unknown critical chunks are refused;
* JPEG: every segment is walked (at most :data:`MAX_JPEG_SEGMENTS`), one frame, at most
  :data:`MAX_JPEG_SCANS` scans, and the file must reach its end-of-image marker.

Every refusal is an :class:`ImageRefused` with the reason; the codec adds the field. The work
is a few passes over the bytes in C (zlib, numpy), never a Python loop per byte.
"""

from __future__ import annotations

import zlib

import numpy as np

__all__ = [
    "MAX_JPEG_FILL",
    "MAX_JPEG_SCANS",
    "MAX_JPEG_SEGMENTS",
    "MAX_PNG_CHUNKS",
    "ImageRefused",
    "check_jpeg",
    "check_png",
    "jpeg_frame",
    "png_idat_bound",
    "png_raw_size",
]

#: Chunks one PNG may have (libpng writes 8 KiB IDAT chunks: 8 MiB of data is ~1,000).
MAX_PNG_CHUNKS = 4096
#: Segments one JPEG may have (a progressive file from libjpeg has ~30, with EXIF ~40).
MAX_JPEG_SEGMENTS = 512
#: Scans one JPEG may have (libjpeg's progressive script has 10, mozjpeg's up to ~20).
MAX_JPEG_SCANS = 64
#: 0xFF fill bytes allowed before one marker (encoders write none).
MAX_JPEG_FILL = 64

_PNG_SIG = b"\x89PNG\r\n\x1a\n"
#: Chunks libpng would inflate a second time (metadata): never sent by a camera.
_PNG_COMPRESSED = {b"zTXt", b"iTXt", b"iCCP"}
_PNG_CRITICAL_OK = {b"PLTE"}
#: Adam7: (x0, y0, dx, dy) of the seven passes.
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))
#: Output asked of zlib per call: what is held in memory at once while counting.
_INFLATE_STEP = 1 << 16

_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_JPEG_SOS = 0xDA
_JPEG_EOI = 0xD9
_JPEG_STANDALONE = {0x01, *range(0xD0, 0xD8)}  # TEM, RST0..7: no length
#: Bytes of entropy-coded data searched for the next marker by the first numpy pass; each
#: further pass doubles it, up to the max (a camera frame's scan is found in the first).
_MARKER_WINDOW = 1 << 12
_MARKER_WINDOW_MAX = 1 << 20


class ImageRefused(ValueError):
    """Bytes a decoder must not be given; the message says why (no field: the codec adds it)."""


# -- PNG ------------------------------------------------------------------------------------
def png_raw_size(height: int, width: int, pixel_bytes: int, interlaced: bool) -> int:
    """Bytes the IDAT stream of such an image inflates to: per row a filter byte and its pixels."""
    if not interlaced:
        return height * (1 + width * pixel_bytes)
    total = 0
    for x0, y0, dx, dy in _ADAM7:
        cols = (width - x0 + dx - 1) // dx
        rows = (height - y0 + dy - 1) // dy
        if cols > 0 and rows > 0:
            total += rows * (1 + cols * pixel_bytes)
    return total


def png_idat_bound(raw: int) -> int:
    """Most compressed bytes an honest encoder writes for ``raw`` inflated bytes: deflate's
    worst case is stored blocks (5 bytes per <= 64 KiB) plus zlib's 6; this allows 0.1 %."""
    return raw + raw // 1024 + 1024


def _inflate(d: zlib._Decompress, data: memoryview, room: int) -> int:
    """Feed ``data`` to ``d``; returns the bytes it gave, refusing once they pass ``room``.

    ``max_length`` is at least 1 (0 would mean unlimited) and at most one step past the room,
    so an inflate bomb costs one step of output, never its size.
    """
    got = 0
    buf: bytes | memoryview = data
    while buf and not d.eof:
        try:
            piece = d.decompress(buf, min(room - got, _INFLATE_STEP) + 1)
        except zlib.error as exc:
            raise ImageRefused(f"corrupt image data (zlib: {exc})") from None
        got += len(piece)
        if got > room:
            raise ImageRefused("image data inflates past what the header's size holds")
        buf = d.unconsumed_tail
    if d.unused_data or buf:
        raise ImageRefused("image data continues after its zlib stream ends")
    return got


def check_png(data: bytes, height: int, width: int, pixel_bytes: int) -> None:
    """Walk a PNG's chunks and inflate its IDAT stream against the IHDR's size (module doc).

    ``height``, ``width`` are the IHDR's (already checked against the spec), ``pixel_bytes``
    what one pixel takes (3 for 8-bit RGB). Raises :class:`ImageRefused`.
    """
    n = len(data)
    if n < 33 or not data.startswith(_PNG_SIG) or data[8:16] != b"\x00\x00\x00\x0dIHDR":
        raise ImageRefused("no 13-byte IHDR chunk first")
    compression, filtering, interlace = data[26], data[27], data[28]
    if compression != 0 or filtering != 0 or interlace > 1:
        raise ImageRefused(
            f"IHDR compression {compression}, filter {filtering}, interlace {interlace} (0, 0, 0/1 exist)"
        )
    raw = png_raw_size(height, width, pixel_bytes, interlace == 1)
    limit = png_idat_bound(raw)
    # first the chunks (cheap: lengths and names), then the inflate, only of what passed
    pos, chunks, compressed = 33, 1, 0
    idat: list[tuple[int, int]] = []
    while True:
        if pos + 12 > n:
            raise ImageRefused("truncated: no IEND chunk")
        length = int.from_bytes(data[pos : pos + 4], "big")
        kind = bytes(data[pos + 4 : pos + 8])
        end = pos + 12 + length
        if end > n:
            raise ImageRefused(f"truncated: the {kind!r} chunk at byte {pos} runs past the end")
        chunks += 1
        if chunks > MAX_PNG_CHUNKS:
            raise ImageRefused(f"more than {MAX_PNG_CHUNKS} chunks")
        if kind == b"IDAT":
            compressed += length
            idat.append((pos + 8, pos + 8 + length))
        elif kind == b"IEND":
            break
        elif kind in _PNG_COMPRESSED:
            raise ImageRefused(f"a {kind.decode('latin-1')} chunk (compressed metadata) is not accepted")
        elif not kind[0] & 0x20 and kind not in _PNG_CRITICAL_OK:
            raise ImageRefused(f"unexpected critical chunk {kind!r}")
        pos = end
    if compressed > limit:
        raise ImageRefused(
            f"{compressed} bytes of compressed image data, more than {limit} for {height}x{width} "
            f"({raw} bytes inflated)"
        )
    view = memoryview(data)
    d = zlib.decompressobj()
    inflated = 0
    for start, stop in idat:
        inflated += _inflate(d, view[start:stop], raw - inflated)
    if inflated != raw or not d.eof:
        raise ImageRefused(
            f"image data inflates to {inflated} bytes{'' if d.eof else ' (stream unfinished)'}, "
            f"{height}x{width} needs {raw}"
        )


# -- JPEG -----------------------------------------------------------------------------------
def _next_marker(data: bytes, start: int) -> int:
    """Offset of the first 0xFF at or after ``start`` that begins a marker in entropy-coded
    data: not stuffing (FF 00), not a restart (FF D0..D7), not fill (FF FF); -1 if none.

    Vectorised over windows, so the cost is the bytes actually walked (a scan of a camera
    frame is a few KiB), never a Python loop per byte (FF 00 repeated would hold the GIL).
    """
    n, window = len(data), _MARKER_WINDOW
    while start < n - 1:
        stop = min(n, start + window + 1)  # one byte of look-ahead past the window
        window = min(window * 2, _MARKER_WINDOW_MAX)
        a = np.frombuffer(data, dtype=np.uint8, count=stop - start, offset=start)
        nxt = a[1:]
        hit = (a[:-1] == 0xFF) & (nxt != 0x00) & (nxt != 0xFF) & ((nxt < 0xD0) | (nxt > 0xD7))
        found = int(hit.argmax())
        if hit[found]:
            return start + found
        start = stop - 1
    return -1


def _jpeg_walk(data: bytes, stop_at_frame: bool) -> tuple[int, int]:
    """``(offset of the frame header's length field, scans)``; with ``stop_at_frame`` it stops
    at the first SOF, else at the end-of-image marker. Raises :class:`ImageRefused`."""
    n = len(data)
    if n < 4 or data[:2] != b"\xff\xd8":
        raise ImageRefused("no start-of-image marker")
    i, segments, scans, frame = 2, 0, 0, -1
    while True:
        j = i
        while j < n and data[j] == 0xFF:
            j += 1
            if j - i > MAX_JPEG_FILL + 1:
                raise ImageRefused(f"more than {MAX_JPEG_FILL} fill bytes at byte {i}")
        if j == i:
            raise ImageRefused(f"no marker at byte {i}")
        if j >= n:
            raise ImageRefused("truncated: no end-of-image marker")
        code, i = data[j], j + 1
        if code == _JPEG_EOI:
            if frame < 0:
                raise ImageRefused("no frame header")
            return frame, scans
        if code in _JPEG_STANDALONE:
            continue
        if code in (0x00, 0xD8):
            raise ImageRefused(f"marker 0x{code:02X} at byte {j}")
        if i + 2 > n:
            raise ImageRefused("truncated: no end-of-image marker")
        length = (data[i] << 8) | data[i + 1]
        end = i + length
        if length < 2 or end > n:
            raise ImageRefused(f"truncated: the segment at byte {j - 1} runs past the end")
        segments += 1
        if segments > MAX_JPEG_SEGMENTS:
            raise ImageRefused(f"more than {MAX_JPEG_SEGMENTS} segments")
        if code in _JPEG_SOF:
            if frame >= 0:
                raise ImageRefused("more than one frame header")
            frame = i
            if stop_at_frame:
                return frame, scans
        elif code == _JPEG_SOS:
            if frame < 0:
                raise ImageRefused("a scan before the frame header")
            scans += 1
            if scans > MAX_JPEG_SCANS:
                raise ImageRefused(f"more than {MAX_JPEG_SCANS} scans")
            end = _next_marker(data, end)
            if end < 0:
                raise ImageRefused("truncated: no end-of-image marker")
        i = end


def jpeg_frame(data: bytes) -> int | None:
    """Offset of the first SOF segment's length field (bounded walk), or None if there is none."""
    try:
        return _jpeg_walk(data, stop_at_frame=True)[0]
    except ImageRefused:
        return None


def check_jpeg(data: bytes) -> int:
    """Walk a whole JPEG (module doc); returns its number of scans. Raises :class:`ImageRefused`."""
    _, scans = _jpeg_walk(data, stop_at_frame=False)
    if scans == 0:
        raise ImageRefused("no scan")
    return scans
