"""Reading a server recording whether it was finished or not (``csp-server --record``).

A server killed with ``kill -9`` (or a power cut) leaves an MCAP file with every flushed chunk
but no summary section and no footer, perhaps with half a chunk at the end. Readers that go
through the summary (mcap's ``SeekingReader``, Rerun's importer) refuse such a file; its
records are all there, read from the start. :func:`iter_messages` does that for
``csp-data replay`` and :func:`finished_copy` writes a finished copy for ``csp-data view``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import IO, Any

__all__ = ["finished_copy", "has_summary", "iter_messages"]


def has_summary(f: IO[bytes]) -> bool:
    """True when the file ends in a summary and footer (it was finished); leaves ``f`` at 0."""
    import struct

    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        found = make_reader(f).get_summary() is not None
    except (McapError, struct.error, OSError, ValueError, EOFError):  # a cut file: any of these
        found = False
    f.seek(0)
    return found


def iter_messages(f: IO[bytes]) -> Iterator[tuple[Any, Any, Any]]:
    """Every ``(schema, channel, message)`` of a recording, finished or not: a finished file is
    read through its summary; one without is read from the start and a half-written tail is
    skipped. A file that is not MCAP at all still raises (``InvalidMagic``)."""
    import struct

    from mcap.exceptions import EndOfFile
    from mcap.reader import NonSeekingReader, make_reader

    if has_summary(f):
        yield from make_reader(f).iter_messages()
        return
    try:
        yield from NonSeekingReader(f).iter_messages(log_time_order=False)
    except (EndOfFile, struct.error):  # cut inside a record, or inside a record's length
        return  # the tail a killed writer left half-written: what came before it is kept


def finished_copy(path: str | os.PathLike[str], out: str | os.PathLike[str]) -> int:
    """Write every readable message of ``path`` into ``out`` as a finished MCAP (schemas,
    channels and metadata kept); the number of messages copied."""
    import struct

    from mcap.exceptions import EndOfFile
    from mcap.reader import NonSeekingReader
    from mcap.writer import CompressionType, Writer

    n = 0
    with open(path, "rb") as src, open(out, "wb") as dst:
        w = Writer(dst, compression=CompressionType.ZSTD)
        w.start(library="csp-data (recovered)")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in iter_messages(src):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                sid = schemas[schema.id] if schema is not None else 0
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, sid, dict(channel.metadata)
                )
            w.add_message(
                channels[channel.id],
                log_time=message.log_time,
                data=message.data,
                publish_time=message.publish_time,
                sequence=message.sequence,
            )
            n += 1
        src.seek(0)
        try:
            for meta in NonSeekingReader(src).iter_metadata():
                w.add_metadata(meta.name, dict(meta.metadata))
        except (EndOfFile, struct.error):  # the half-written tail: the metadata before it is kept
            pass
        w.finish()
    return n
