"""Read runlog MCAP files, finished or not.

A file whose writer was killed has no summary and no footer, and its last record
may be cut short. :class:`LogReader` reads records in file order with the
``mcap`` stream reader, checks every chunk's CRC, and stops quietly at the first
record it cannot read, so everything before it is returned; ``complete`` tells
whether the footer was reached.
"""

from __future__ import annotations

import json
import logging
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import orjson
from mcap.exceptions import InvalidMagic, McapError
from mcap.records import Channel, Chunk, Footer, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk

from runlog.errors import LogReadError

try:
    from zstandard import ZstdError
except ImportError:  # pragma: no cover - zstandard is a dependency of mcap's writer
    ZstdError = ValueError  # type: ignore[assignment,misc]

_log = logging.getLogger(__name__)

# Everything a truncated or torn tail can raise while being parsed.
_TAIL_ERRORS = (McapError, struct.error, ValueError, EOFError, ZstdError, RuntimeError, KeyError)


# orjson decodes a message ~5x faster than json.loads and gives the same objects,
# except for an integer beyond 64 bits, which it silently turns into a float. Such
# an integer is a run of >= 19 digits that starts a token (after "[", ":", ",",
# "-", whitespace or at the start): with digits mapped to "0", ".eE" (fraction,
# exponent) to "." and everything else to " ", it shows as " 000...0". A string or
# a float that only looks like one merely takes the json.loads path.
_DIGIT_CLASSES = bytes(
    ord("0") if c in b"0123456789" else ord(".") if c in b".eE" else ord(" ") for c in range(256)
)
_LONG_RUN = b"0" * 19


def _loads(data: bytes) -> Any:
    """``json.loads(data)``, the same objects, faster (orjson where it agrees).

    What orjson refuses (NaN/Infinity, 1e400, lone surrogates, a BOM, UTF-16/32)
    and possibly big integers go to ``json.loads``, so results and errors
    (``ValueError``) are json.loads's.
    """
    classes = data.translate(_DIGIT_CLASSES)
    if b" " + _LONG_RUN not in classes and not classes.startswith(_LONG_RUN):
        try:
            return orjson.loads(data)
        except orjson.JSONDecodeError:
            pass
    return json.loads(data)


@dataclass(frozen=True)
class Record:
    """One decoded message: topic, log time (ns), JSON data and its schema name."""

    topic: str
    log_time_ns: int
    data: dict[str, Any]
    schema_name: str
    sequence: int


class LogReader:
    """Iterate over the messages of one MCAP file, tolerating an unfinished file.

    After iteration: ``metadata`` (name -> dict of str; records of the same name
    merged), ``schemas`` (topic ->
    (schema name, JSON schema)), ``complete`` (footer reached), ``malformed``
    (messages whose JSON could not be decoded; skipped).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise LogReadError(f"{self.path}: no such log file")
        if self.path.stat().st_size == 0:
            raise LogReadError(f"{self.path}: empty log file (the writer never started)")
        self.metadata: dict[str, dict[str, str]] = {}
        self.schemas: dict[str, tuple[str, dict[str, Any] | None]] = {}
        self.complete = False
        self.malformed = 0
        self.messages_read = 0

    def __iter__(self) -> Iterator[Record]:
        return self.records()

    def records(self, topics: Iterable[str] | None = None) -> Iterator[Record]:
        """Yield the messages (optionally only of ``topics``) in file order."""
        wanted = set(topics) if topics is not None else None
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        skip_chunks = wanted is not None and not wanted  # metadata only
        with open(self.path, "rb") as f:
            for record in self._raw(f):
                if skip_chunks and isinstance(record, Chunk):
                    continue
                for inner in self._expand(record):
                    if isinstance(inner, McapMessage):
                        out = self._decode(inner, channels, schemas, wanted)
                        if out is not None:
                            yield out
                    elif isinstance(inner, Schema):
                        schemas[inner.id] = inner
                    elif isinstance(inner, Channel):
                        channels[inner.id] = inner
                        self._note_schema(inner, schemas)
                    elif isinstance(inner, Metadata):
                        # Records of one name merge (later keys win): a writer may add
                        # to "clock" or "run" at the end without hiding the first record.
                        self.metadata.setdefault(inner.name, {}).update(inner.metadata)
                    elif isinstance(inner, Footer):
                        self.complete = True

    def _raw(self, f: Any) -> Iterator[Any]:
        """Top-level records until the footer or the first torn record."""
        it = StreamReader(f, emit_chunks=True, record_size_limit=self.path.stat().st_size).records
        try:
            first = next(it)
        except StopIteration:
            return
        except InvalidMagic as exc:
            raise LogReadError(f"{self.path}: not an MCAP file ({exc})") from exc
        except _TAIL_ERRORS:
            raise LogReadError(f"{self.path}: not an MCAP file (no complete header)") from None
        yield first
        while True:
            try:
                record = next(it)
            except StopIteration:
                return
            except _TAIL_ERRORS as exc:
                _log.info("%s: unfinished log, stopped at a torn record (%s)", self.path, exc)
                return
            yield record

    def _expand(self, record: Any) -> list[Any]:
        if not isinstance(record, Chunk):
            return [record]
        try:
            return breakup_chunk(record, validate_crc=True)
        except _TAIL_ERRORS as exc:
            _log.info("%s: dropped a torn chunk (%s)", self.path, exc)
            return []

    def _note_schema(self, channel: Channel, schemas: dict[int, Schema]) -> None:
        schema = schemas.get(channel.schema_id)
        if schema is None:
            self.schemas[channel.topic] = ("", None)
            return
        try:
            parsed = json.loads(schema.data) if schema.data else None
        except ValueError:
            parsed = None
        self.schemas[channel.topic] = (schema.name, parsed)

    def _decode(
        self,
        msg: McapMessage,
        channels: dict[int, Channel],
        schemas: dict[int, Schema],
        wanted: set[str] | None,
    ) -> Record | None:
        channel = channels.get(msg.channel_id)
        if channel is None:
            self.malformed += 1
            return None
        if wanted is not None and channel.topic not in wanted:
            return None
        try:
            data = _loads(msg.data)
        except ValueError:
            self.malformed += 1
            return None
        self.messages_read += 1
        schema = schemas.get(channel.schema_id)
        return Record(
            topic=channel.topic,
            log_time_ns=msg.log_time,
            data=data,
            schema_name=schema.name if schema else "",
            sequence=msg.sequence,
        )


def read(
    path: str | os.PathLike[str], topics: Iterable[str] | None = None
) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Yield ``(topic, log_time_ns, data)`` for every message, in file order."""
    for r in LogReader(path).records(topics):
        yield r.topic, r.log_time_ns, r.data


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """All metadata records of a file (name -> raw string dict)."""
    reader = LogReader(path)
    for _ in reader.records(topics=()):
        pass
    return reader.metadata


def decode_metadata(record: dict[str, str]) -> dict[str, Any]:
    """A runlog metadata record with its JSON-text values decoded."""
    out: dict[str, Any] = {}
    for key, text in record.items():
        try:
            out[key] = json.loads(text)
        except ValueError:
            out[key] = text
    return out


def read_run(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The decoded `run` record (config, seed, version, git_commit, clock, ...)."""
    meta = read_metadata(path)
    if "run" not in meta:
        raise LogReadError(f"{path}: no 'run' metadata record")
    return decode_metadata(meta["run"])
