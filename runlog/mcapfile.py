"""The MCAP file itself: schemas, channels, messages, metadata, summary, one writer.

:class:`McapFile` is what :class:`runlog.RunLogger` writes to, in its own process
(a writer thread) or in a writer process (:mod:`runlog.sink`, which drives one of
these from the records it reads). The rest is the ``mcap`` library's Writer with
cheaper per-message work: chunks compressed outside the GIL, messages packed in one
go, message indexes packed in one call.
"""

from __future__ import annotations

import itertools
import struct
import threading
from typing import IO, Any

from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}

#: a Message record's head: opcode, record length, channel id, sequence, log, publish time
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")


class _ChunkCompressor:
    """What ``mcap.writer`` calls as ``zstandard.compress`` to compress a chunk: a
    compressor made once per thread, at level 1. The module function makes a new
    context per call, holds the GIL for much of its ~1.5 ms per 256 KiB chunk (the
    writer thread compressing stalled the control loop, ~20 times a flight) and at
    level 3 made larger chunks of our records than level 1 does in ~0.9 ms. Everything
    else of ``zstandard`` passes through; the output is an ordinary zstd frame."""

    def __init__(self, module: Any) -> None:
        self._module = module
        self._local = threading.local()

    def compress(self, data: bytes) -> bytes:
        compressor = getattr(self._local, "compressor", None)
        if compressor is None:  # a ZstdCompressor is not for two threads at once
            compressor = self._local.compressor = self._module.ZstdCompressor(level=1)
        return compressor.compress(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._module, name)


def _install_chunk_compressor() -> None:
    import mcap.writer as mcap_writer

    module = getattr(mcap_writer, "zstandard", None)
    if module is not None and not isinstance(module, _ChunkCompressor):
        mcap_writer.zstandard = _ChunkCompressor(module)


_install_chunk_compressor()


class _PackedMessageIndex(MessageIndex):
    """A MessageIndex record written with one ``struct.pack`` for all its entries
    (the library's ``write`` makes two calls per entry: ~1 us a message, at every
    chunk's end). The same bytes: little-endian (log time, offset) pairs."""

    def write(self, stream: Any) -> None:
        n = len(self.records)
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(n * 16)
        stream.write(struct.pack(f"<{2 * n}Q", *itertools.chain.from_iterable(self.records)))
        stream.finish_record()


class _McapWriter(Writer):
    """mcap's Writer with a cheaper :meth:`add_message` for chunked files.

    mcap 1.x's ``add_message`` builds a record object and packs it field by field,
    about half of the writer thread's time per message. This packs the same Message
    record in one go and keeps the same statistics and chunk index, in the Writer's
    own state; if that state is not as expected (another mcap version), the
    library's method is used.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        builder = getattr(self, "_Writer__chunk_builder", None)
        record_writer = getattr(builder, "record_writer", None)
        self._fast = (
            builder is not None
            and hasattr(self, "_Writer__statistics")
            and hasattr(self, "_Writer__finalize_chunk")
            and hasattr(self, "_Writer__chunk_size")
            and hasattr(builder, "message_indices")
            and hasattr(record_writer, "_buffer")
            and hasattr(record_writer, "start_record")
        )

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        if not self._fast:
            super().add_message(channel_id, log_time, data, publish_time, sequence)
            return
        # Writer.add_message's statistics ...
        stats = self._Writer__statistics
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1
        # ... ChunkBuilder.add_message's chunk times and message index ...
        chunk = self._Writer__chunk_builder
        if chunk.num_messages == 0 or log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        index = chunk.message_indices.get(channel_id)
        if index is None:
            index = chunk.message_indices[channel_id] = _PackedMessageIndex(channel_id, [])
        buf = chunk.record_writer._buffer
        index.records.append((log_time, buf.tell()))
        chunk.num_messages += 1
        # ... and Message.write's bytes
        head = _MESSAGE_HEAD.pack(
            Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time
        )
        buf.write(head)
        buf.write(data)
        if buf.tell() > self._Writer__chunk_size:  # Writer.__maybe_finalize_chunk
            self._Writer__finalize_chunk()


class McapFile:
    """One MCAP file being written: JSON-schema channels of JSON messages, metadata,
    the summary at :meth:`finish`. Not thread-safe (its owner serialises the calls)."""

    def __init__(self, file: IO[bytes], chunk_size: int, compression: str, library: str) -> None:
        self.file = file
        self._writer = _McapWriter(
            file, chunk_size=chunk_size, compression=COMPRESSION[compression]
        )
        self._writer.start(profile="", library=library)

    def channel(self, topic: str, schema_name: str, schema: bytes) -> int:
        """A channel (and its schema) for ``topic``: the id :meth:`message` takes."""
        schema_id = self._writer.register_schema(
            name=schema_name, encoding=SchemaEncoding.JSONSchema, data=schema
        )
        return self._writer.register_channel(
            topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_id
        )

    def message(self, channel: int, log_time: int, data: bytes, sequence: int) -> None:
        self._writer.add_message(channel, log_time, data, log_time, sequence)

    def metadata(self, name: str, record: dict[str, str]) -> None:
        self._writer.add_metadata(name, record)

    def ship(self) -> None:
        """(Records go to the file as they come: nothing waits.)"""

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS (crash safety)."""
        self._writer.flush()

    def finish(self) -> None:
        """The summary and footer; the file is closed."""
        try:
            self._writer.finish()
        finally:
            self.file.close()
