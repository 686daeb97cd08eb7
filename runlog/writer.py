"""RunLogger: MCAP (JSON encoding) written by a thread fed from a bounded queue.

The control loop's ``write`` only appends a reference to a bounded deque (no lock,
~1 us) and never blocks; the writer thread wakes every 50 ms, encodes and writes,
in slices of 0.1 ms after each of which it lets a waiting thread (the loop) have the
GIL. A message is ~10 us of writer CPU, mostly the C JSON encoder's float formatting.
If the queue is full the message is dropped and counted (``dropped``,
``dropped_by_topic``), and the writer thread reports drops in-band as a WARNING on
`/events` and in the final ``runlog_stats`` metadata record — never silently.

Crash safety: the writer closes the current MCAP chunk and flushes the file at
least every ``flush_interval_s`` of wall time (default 0.25 s), so after
``kill -9`` everything written more than about that long ago is on disk (the
kernel's page cache survives the process; no fsync is needed for that), and
:func:`runlog.read` reads a file without footer or with a truncated last record.

``writer="process"``: the thread (and ``write_pending``) only encode; the MCAP
records, compression and summary are made by a writer process (:mod:`runlog.sink`),
off this process's GIL and CPU, which also finishes the file if this process dies.
"""

from __future__ import annotations

import atexit
import collections
import dataclasses
import enum
import importlib.metadata
import json
import logging
import operator
import os
import platform
import subprocess
import sys
import threading
import time
import weakref
from pathlib import Path
from typing import Any

from runlog import foxglove
from runlog.errors import LoggerClosedError, RunlogError, TopicError
from runlog.mcapfile import COMPRESSION, McapFile
from runlog.message import (
    JSON_SCHEMA_DIALECT,
    Message,
    encode_json,
    schema_document,
    viewer_problems,
)
from runlog.sink import WriterProcess

_log = logging.getLogger(__name__)

CLOCKS = ("sim", "unix")
#: where the file is written: a thread of the logging process, or a process of its own
WRITERS = ("thread", "process")
EVENTS_TOPIC = "/events"
PACKAGE = "pole-acrobatics"
_META = object()


def to_ns(t_s: float) -> int:
    """Seconds (sim or Unix time) to integer nanoseconds, the MCAP log time."""
    return round(t_s * 1e9)


def unix_ns() -> int:
    """Current Unix time in nanoseconds (log time of files with clock="unix")."""
    return time.time_ns()


_LEVELS = {
    "UNKNOWN": 0,
    "DEBUG": 1,
    "INFO": 2,
    "WARN": 3,
    "WARNING": 3,
    "ERROR": 4,
    "FATAL": 5,
    "CRITICAL": 5,
}


def log_level(level: str | int) -> int:
    """foxglove.LogLevel value of a level name ("INFO", "WARNING", ...) or int 0..5."""
    if isinstance(level, str):
        value = _LEVELS.get(level.upper())
        if value is None:
            raise RunlogError(f"unknown log level {level!r}; use one of {sorted(_LEVELS)}")
        return value
    value = int(level)
    if not 0 <= value <= 5:
        raise RunlogError(f"log level {level!r} out of range 0..5")
    return value


def _ns(log_time_ns: int, topic: str) -> int:
    """Validate a log time: an integer (numpy ints too) >= 0, in nanoseconds."""
    try:
        t = operator.index(log_time_ns)
    except TypeError:
        raise RunlogError(
            f"log_time_ns on {topic!r} must be an integer of nanoseconds, got "
            f"{log_time_ns!r}; use runlog.to_ns(seconds)"
        ) from None
    if t < 0:
        raise RunlogError(f"log_time_ns must be >= 0, got {t} on {topic!r}")
    return t


@dataclasses.dataclass
class _Topic:
    schema_name: str
    schema: bytes
    cls: type | None
    channel_id: int | None = None
    sequence: int = 0


def _json_config_default(obj: Any) -> Any:
    """Make configs JSON: dataclasses, paths, numpy, enums; anything else as str."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, enum.Enum):
        return obj.value
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, set | frozenset | tuple):
        return list(obj)
    return str(obj)


def _git_commit() -> str | None:
    """The commit of the source tree this package runs from, if it is a git checkout."""
    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=2.0,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=2.0,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{out}-dirty" if dirty else out or None


def _package_version() -> str:
    try:
        return importlib.metadata.version(PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


#: The writer thread encodes for at most this long (s) before it lets other threads run.
_SLICE_S = 0.0001
_YIELD_S = 0.00002

#: Niceness of the writer thread: the loop that logs (a control loop, the SITL's step)
#: must win a contended core; the writer catches up when it is idle (lockstep demo on
#: 2 cores: ~+18 % real-time factor). Its queue still bounds what a starved writer drops.
_WRITER_NICE = 10


def _lower_thread_priority(nice: int) -> None:
    """Raise this thread's niceness (Linux: per thread); a no-op where not possible."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, max(os.getpriority(os.PRIO_PROCESS, tid), nice))
    except (AttributeError, OSError):
        pass


_open_loggers: weakref.WeakSet[RunLogger] = weakref.WeakSet()


@atexit.register
def _close_open_loggers() -> None:
    for logger in list(_open_loggers):
        logger.close()


class RunLogger:
    """Write one MCAP log file: typed messages, events and the `run` record.

    ``clock`` names the time base of every ``log_time_ns`` in the file: "sim"
    (lockstep: SITL sim time) or "unix" (real time). ``run`` is the run's
    description (resolved config, seed, ...); package version, git commit, clock,
    host and command line are added to it, and it is written as the `run`
    metadata record, every value as JSON text (the file's first record, by the writer
    thread, which looks up the git commit meanwhile: ``self.run["git_commit"]`` is
    None for the first ~10 ms).

    ``write`` and ``event`` are thread-safe and never block; a message object
    must not be mutated after it was passed to ``write``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        clock: str = "sim",
        run: dict[str, Any] | None = None,
        *,
        queue_size: int = 50_000,
        chunk_size: int = 256 * 1024,
        flush_interval_s: float = 0.25,
        compression: str = "zstd",
        writer: str = "thread",
    ) -> None:
        if clock not in CLOCKS:
            raise RunlogError(f"clock must be one of {CLOCKS}, got {clock!r}")
        if queue_size < 1:
            raise RunlogError(f"queue_size must be >= 1, got {queue_size}")
        if not flush_interval_s > 0:
            raise RunlogError(f"flush_interval_s must be > 0, got {flush_interval_s}")
        if compression not in COMPRESSION:
            raise RunlogError(
                f"compression must be one of {sorted(COMPRESSION)}, got {compression!r}"
            )
        if writer not in WRITERS:
            raise RunlogError(f"writer must be one of {WRITERS}, got {writer!r}")
        self.path = Path(path)
        self.clock = clock
        self.writer = writer
        self.flush_interval_s = float(flush_interval_s)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            file = open(self.path, "wb")  # owned until close() (or by the writer process)
        except OSError as exc:
            raise RunlogError(f"cannot open log file {self.path}: {exc.strerror or exc}") from exc
        library = f"runlog ({PACKAGE} {_package_version()})"
        # where the MCAP records are made: here (the writer thread and write_pending),
        # or in a writer process fed the encoded messages (runlog.sink)
        if writer == "process":
            self._out: McapFile | WriterProcess = WriterProcess(
                file, chunk_size, compression, library, self.flush_interval_s
            )
        else:
            self._out = McapFile(file, chunk_size, compression, library)
        # the run record, its git commit (two git commands: ~10 ms in a big process)
        # filled in by the writer thread first thing, while the caller goes on; it holds
        # the io lock from here until the record is written, so it comes first
        self.run = self._run_record(run or {})

        # deque append/popleft are atomic under the GIL: no lock on the hot path.
        self._buffer: collections.deque[Any] = collections.deque()
        self._queue_size = queue_size
        self._poll_s = min(0.05, self.flush_interval_s / 2)
        self._stop = threading.Event()
        # Events survive a full queue: a small side buffer drained first.
        self._priority: collections.deque[Any] = collections.deque()
        self._priority_max = 1000
        self._topics: dict[str, _Topic] = {}
        self._topics_lock = threading.Lock()
        self._closed = False
        self._close_lock = threading.Lock()
        # held by whoever encodes and writes: the writer thread or write_pending's caller
        self._io_lock = threading.Lock()
        self._dirty = False
        self._finished = False  # close() has written the summary (under _io_lock)
        self._drop_lock = threading.Lock()
        self.dropped = 0
        self.dropped_by_topic: collections.Counter[str] = collections.Counter()
        self.written = 0
        self.errors = 0
        self.writer_cpu_s = 0.0
        self._dropped_reported = 0
        self._last_log_time = 0
        self._thread = threading.Thread(target=self._run, name=f"runlog:{self.path.name}")
        self._thread.daemon = True
        self._io_lock.acquire()  # the writer thread releases it once the run record is out
        try:
            self._thread.start()
        except BaseException:
            self._io_lock.release()
            raise
        _open_loggers.add(self)

    def _write_run_record(self) -> None:
        """(Writer thread, holding the io lock from __init__.) The git commit into the
        run record, then the `run` and `clock` metadata: the file's first records."""
        try:
            self.run["git_commit"] = _git_commit()
            self._out.metadata(
                "run",
                {k: json.dumps(v, default=_json_config_default) for k, v in self.run.items()},
            )
            self._out.metadata("clock", {"name": self.clock, "unit": "ns"})
            self._out.flush()
        except OSError as exc:
            self.errors += 1
            _log.error("runlog cannot write %s: %s", self.path, exc)
        finally:
            self._io_lock.release()

    def _run_record(self, run: dict[str, Any]) -> dict[str, Any]:
        record: dict[str, Any] = {
            "version": _package_version(),
            "git_commit": None,  # the writer thread's first job (_write_run_record)
            "clock": self.clock,
            "start_unix_ns": time.time_ns(),
            "host": platform.node(),
            "python": platform.python_version(),
            "argv": list(sys.argv),
        }
        record.update(run)
        record["clock"] = self.clock
        return record

    # ------------------------------------------------------------------ API

    def register(self, topic: str, schema_name: str, schema: dict[str, Any]) -> None:
        """Declare a topic whose messages are plain dicts with the given JSON schema.

        A draft-07 (or undeclared) schema that Foxglove could not read (type lists,
        unions, free-form objects) is wrapped like Message schemas: exact behind
        ``$ref``, a viewer projection at the root.
        """
        problems = viewer_problems(schema)
        if problems:
            if schema.get("$schema", JSON_SCHEMA_DIALECT) == JSON_SCHEMA_DIALECT:
                exact = {k: v for k, v in schema.items() if k != "$schema"}
                schema = schema_document(exact, schema_name)
            else:
                _log.warning(
                    "schema %s of %s is not viewer-readable: %s",
                    schema_name,
                    topic,
                    "; ".join(problems),
                )
        with self._topics_lock:
            if topic in self._topics:
                known = self._topics[topic]
                if known.schema_name != schema_name:
                    raise TopicError(
                        f"topic {topic!r} already registered with schema {known.schema_name!r}"
                    )
                return
            self._topics[topic] = _Topic(schema_name, json.dumps(schema).encode(), None)

    def write(self, topic: str, msg: Message | dict[str, Any], log_time_ns: int) -> bool:
        """Queue one message; returns False (and counts it) if it was dropped.

        ``msg`` is a :class:`Message` instance, or a dict on a topic declared with
        :meth:`register`. ``log_time_ns`` is on the file's clock (see ``to_ns``).
        """
        if self._closed:
            raise LoggerClosedError(f"write to {topic!r} after {self.path} was closed")
        spec = self._topics.get(topic)
        if spec is None:
            spec = self._add_topic(topic, msg)
        elif spec.cls is not None and type(msg) is not spec.cls and not isinstance(msg, dict):
            raise TopicError(
                f"topic {topic!r} carries {spec.cls.__qualname__}, got {type(msg).__qualname__}"
            )
        t = _ns(log_time_ns, topic)
        if len(self._buffer) >= self._queue_size:
            self._count_drop(topic)
            return False
        self._buffer.append((spec, topic, msg, t))
        return True

    def event(
        self,
        text: str,
        log_time_ns: int,
        level: str | int = "INFO",
        name: str = "",
        *,
        file: str | None = None,
        line: int | None = None,
    ) -> bool:
        """Log an `/events` entry (foxglove.Log); file and line default to the caller's."""
        if file is None or line is None:
            caller = sys._getframe(1)
            file = caller.f_code.co_filename if file is None else file
            line = caller.f_lineno if line is None else line
        t = _ns(log_time_ns, EVENTS_TOPIC)
        msg = foxglove.Log(
            timestamp=foxglove.Time.from_ns(t),
            level=log_level(level),
            message=str(text),
            name=name,
            file=file,
            line=int(line),
        )
        if self._closed:
            raise LoggerClosedError(f"event {text!r} after {self.path} was closed")
        spec = self._topics.get(EVENTS_TOPIC) or self._add_topic(EVENTS_TOPIC, msg)
        if len(self._priority) >= self._priority_max:
            self._count_drop(EVENTS_TOPIC)
            return False
        self._priority.append((spec, EVENTS_TOPIC, msg, t))
        return True

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """Add a metadata record (values stored as JSON text), e.g. the plan's summary."""
        if self._closed:
            raise LoggerClosedError(f"metadata {name!r} after {self.path} was closed")
        record = {k: json.dumps(v, default=_json_config_default) for k, v in data.items()}
        self._priority.append((_META, name, record))

    def write_pending(self, limit: int = 4) -> int:
        """Write up to ``limit`` queued messages now, on the calling thread; their number.

        For a loop that waits anyway, as a lockstep loop spins for its peer's next
        datagram: the encoding then runs in time that loop would spend idle, not on
        the writer thread, which would contend with it for the GIL and a core when it
        wakes. Never blocks: 0 if the writer thread is writing or nothing is queued.
        The order in the file stays the order of ``write`` (the thread flushes as usual).
        """
        buf, priority = self._buffer, self._priority
        if not (buf or priority) or self._closed or not self._io_lock.acquire(blocking=False):
            return 0
        n = 0
        try:
            while n < limit and (buf or priority):
                self._write_one(priority.popleft() if priority else buf.popleft())
                n += 1
            self._out.ship()  # the writer process's records: into the pipe now and then
        except OSError as exc:  # as the writer thread: count, the caller goes on
            self.errors += 1
            if self.errors <= 10:
                _log.error("runlog cannot write %s: %s", self.path, exc)
        finally:
            self._io_lock.release()
        return n

    def _count_drop(self, topic: str) -> None:
        with self._drop_lock:  # rare path: exact counts even with several producers
            self.dropped += 1
            self.dropped_by_topic[topic] += 1

    @property
    def queue_depth(self) -> int:
        return len(self._buffer)

    def stats(self) -> dict[str, Any]:
        return {
            "written": self.written,
            "dropped": self.dropped,
            "dropped_by_topic": dict(self.dropped_by_topic),
            "errors": self.errors,
            "writer_cpu_s": round(self.writer_cpu_s, 6),
        }

    def close(self, timeout_s: float = 10.0) -> None:
        """Write everything queued, the statistics and the MCAP summary; close the file."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        # All of it here, not left to the writer thread: the thread runs niced, and on
        # a busy machine it took 0.1-0.25 s to write a demo's last messages, and tens
        # of ms more only to be scheduled and exit.
        with self._io_lock:
            try:
                while self._priority or self._buffer:
                    q = self._priority if self._priority else self._buffer
                    self._write_one(q.popleft())
                self._report_drops()
            except OSError as exc:  # as the writer thread: counted, the close goes on
                self.errors += 1
                _log.error("runlog cannot write %s: %s", self.path, exc)
            self._finished = True  # the writer thread writes nothing more
            while self._buffer:  # a write racing with close() is counted, not lost silently
                self._count_drop(self._buffer.popleft()[1])
            try:
                self._out.metadata(
                    "runlog_stats", {k: json.dumps(v) for k, v in self.stats().items()}
                )
            except OSError as exc:
                _log.error("runlog could not finish %s: %s", self.path, exc)
            try:
                self._out.finish()  # closes the file (the writer process: once it has)
            except (OSError, ValueError) as exc:
                self.errors += 1
                _log.error("runlog could not finish %s: %s", self.path, exc)
            finally:
                _open_loggers.discard(self)
        self._thread.join(timeout_s)  # it exits at its next look (nothing left for it)
        if self._thread.is_alive():
            _log.error("runlog writer of %s did not exit in %.1f s", self.path, timeout_s)
        if self.dropped:
            _log.warning(
                "runlog dropped %d messages in %s (queue full): %s",
                self.dropped,
                self.path,
                dict(self.dropped_by_topic),
            )

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -------------------------------------------------------- writer thread

    def _add_topic(self, topic: str, msg: Any) -> _Topic:
        if not isinstance(msg, Message):
            raise TopicError(
                f"topic {topic!r} is not registered: write a Message dataclass, "
                f"or call register(topic, schema_name, schema) before writing dicts"
            )
        cls = type(msg)
        with self._topics_lock:
            spec = self._topics.get(topic)
            if spec is None:
                schema = json.dumps(cls.json_schema()).encode()
                spec = _Topic(cls.schema_name(), schema, cls)
                self._topics[topic] = spec
        return spec

    def _channel(self, spec: _Topic, topic: str) -> int:
        spec.channel_id = self._out.channel(topic, spec.schema_name, spec.schema)
        return spec.channel_id

    def _write_one(self, item: tuple[Any, ...]) -> None:
        if item[0] is _META:
            self._out.metadata(item[1], item[2])
            return
        spec, topic, msg, t = item
        try:
            data = encode_json(msg)
        except (TypeError, ValueError) as exc:
            self.errors += 1
            if self.errors <= 10:
                _log.error("runlog cannot encode a message on %s: %s", topic, exc)
            return
        channel = spec.channel_id if spec.channel_id is not None else self._channel(spec, topic)
        if self._out.message(channel, t, data, spec.sequence) is False:
            self._count_drop(topic)  # the writer process's backlog is full
            return
        spec.sequence += 1
        self.written += 1
        self._dirty = True
        if t > self._last_log_time:
            self._last_log_time = t

    def _report_drops(self) -> None:
        """Drops are reported in-band: a WARNING on /events at the latest log time."""
        if self.dropped == self._dropped_reported:
            return
        new = self.dropped - self._dropped_reported
        self._dropped_reported = self.dropped
        msg = foxglove.Log(
            timestamp=foxglove.Time.from_ns(self._last_log_time),
            level=foxglove.LogLevel.WARNING,
            message=f"runlog dropped {new} messages (total {self.dropped}): queue full",
            name="runlog",
            file=__file__,
            line=0,
        )
        spec = self._topics.get(EVENTS_TOPIC) or self._add_topic(EVENTS_TOPIC, msg)
        self._write_one((spec, EVENTS_TOPIC, msg, self._last_log_time))

    def _run(self) -> None:
        # Polling instead of waking on every put: at the demo's ~1000 msg/s this
        # keeps the thread at 1/poll_s wake-ups per second, whatever the message rate.
        self._write_run_record()  # before the niceness: the caller may be waiting for it
        _lower_thread_priority(_WRITER_NICE)
        cpu0 = time.thread_time()
        last_flush = time.monotonic()
        buf = self._buffer
        priority = self._priority
        io_lock = self._io_lock
        while True:
            stopping = self._stop.wait(self._poll_s)
            try:
                while buf or priority:
                    with io_lock:  # write_pending may be writing: one writer at a time
                        if self._finished:  # close() wrote the rest and the summary
                            return
                        slice_end = time.monotonic() + _SLICE_S
                        while (buf or priority) and time.monotonic() < slice_end:
                            while priority:
                                self._write_one(priority.popleft())
                            if buf:
                                self._write_one(buf.popleft())
                        now = time.monotonic()
                        if now - last_flush >= self.flush_interval_s:
                            self._out.flush()
                            last_flush = now = time.monotonic()
                            self._dirty = False
                        else:
                            self._out.ship()
                    if buf or priority:
                        # A thread waiting for the GIL (the control loop, woken by its
                        # socket) gets it from CPython only after the 5 ms switch
                        # interval; a short real sleep hands it over at once.
                        time.sleep(_YIELD_S)
                with io_lock:
                    if self._finished:
                        return
                    self._report_drops()
                    now = time.monotonic()
                    if self._dirty and (stopping or now - last_flush >= self.flush_interval_s):
                        self._out.flush()
                        last_flush = now
                        self._dirty = False
            except OSError as exc:  # disk full, file gone: count, keep draining
                self.errors += 1
                if self.errors <= 10:
                    _log.error("runlog cannot write %s: %s", self.path, exc)
            self.writer_cpu_s = time.thread_time() - cpu0
            if stopping and not buf and not priority:
                return
