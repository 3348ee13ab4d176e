"""Hostile images for tests and benchmarks: inflate bombs and repeated-scan JPEGs, built fast.

One place for the attack inputs of issue 23 finding 2, so the tests (tests/test_decode_budget*.py)
and the figure (bench/bench_decode_bombs.py) send the same bytes.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

__all__ = ["MIB", "png", "png_chunk", "raw_rows", "repeat_last_scan", "zero_stream"]

MIB = 1 << 20


def png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def png(height: int, width: int, stream: bytes, *, interlace: int = 0, extra: bytes = b"") -> bytes:
    """A PNG of 8-bit RGB with ``stream`` as its IDAT data (split in 8 KiB chunks, like libpng)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, interlace)
    idat = b"".join(png_chunk(b"IDAT", stream[i : i + 8192]) for i in range(0, len(stream), 8192))
    return b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + extra + idat + png_chunk(b"IEND", b"")


def zero_stream(total: int) -> bytes:
    """A valid zlib stream inflating to ``total`` zero bytes (a multiple of 1 MiB), built from
    one fully flushed 1 MiB segment repeated: a 1 GiB bomb in ~1 MB, in well under a second."""
    c = zlib.compressobj(9)
    block = bytes(MIB)
    head = c.compress(block) + c.flush(zlib.Z_FULL_FLUSH)
    seg = c.compress(block) + c.flush(zlib.Z_FULL_FLUSH)
    tail = c.flush()[:-4]  # the final empty block; its checksum is for 2 MiB, recomputed below
    adler = 1
    for _ in range(total // MIB):
        adler = zlib.adler32(block, adler)
    return head + seg * (total // MIB - 1) + tail + struct.pack(">I", adler)


def raw_rows(img: np.ndarray) -> bytes:
    """Scanlines with filter byte 0, as PNG stores them."""
    h, w, _ = img.shape
    return np.concatenate([np.zeros((h, 1), np.uint8), img.reshape(h, w * 3)], axis=1).tobytes()


def repeat_last_scan(jpeg: bytes, times: int) -> bytes:
    """The last scan (its DHT, if any, and SOS + data) repeated ``times`` more times: libjpeg
    warns about the bogus progression and decodes every one of them."""
    eoi = jpeg.rindex(b"\xff\xd9")
    last = jpeg.rindex(b"\xff\xda", 0, eoi)
    dht = jpeg.rfind(b"\xff\xc4", 0, last)
    start = dht if dht > jpeg.rfind(b"\xff\xda", 0, last) else last
    return jpeg[:eoi] + jpeg[start:eoi] * times + jpeg[eoi:]
