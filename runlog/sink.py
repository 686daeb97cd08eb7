"""The run log written by a process of its own: ``RunLogger(..., writer="process")``.

The logging process encodes its messages (orjson, ~1-2 us each) and hands them
through a pipe to ``python -m runlog.sink``, which does the rest: MCAP records, chunk
indexes, compression, the summary. That work then runs on another CPU, not in the
logging process, whose writer thread held the GIL for it (~3-5 us a message, the
control loop waiting) and whose ``close`` wrote what had piled up.

Crash safety gets better too: if the logging process dies (even ``kill -9``), the
writer process sees the pipe's end and finishes the file, summary included, with
everything it had been handed. Ctrl-C is the logging process's to handle: the writer
process ignores SIGINT (the terminal sends it to the whole process group) and ends
when its pipe does.

The pipe's records, each ``<kind u8><length u32>`` and ``length`` bytes:

- MESSAGE: ``<channel u16><sequence u32><log_time u64>`` and the message's JSON,
- CHANNEL: ``<channel u16><topic length u16>`` topic, ``<name length u16>`` schema
  name, then the schema's JSON,
- METADATA: JSON ``{"name": ..., "data": {str: str}}``.

The logging process ships what it has encoded at most every ``SHIP_INTERVAL_S`` (a
write to a pipe whose reader sleeps wakes it: on a VM ~20 us for the writer).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from runlog.errors import RunlogError
from runlog.mcapfile import COMPRESSION, McapFile

MESSAGE, CHANNEL, METADATA = 1, 2, 3
_HEAD = struct.Struct("<BI")
#: a MESSAGE record's head: kind, length, channel, sequence, log time
_MESSAGE = struct.Struct("<BIHIQ")
_MESSAGE_FIELDS = struct.Struct("<HIQ")
_U16 = struct.Struct("<H")

#: the logging process writes to the pipe at most this often (or when this much waits)
SHIP_INTERVAL_S = 0.01
SHIP_BYTES = 256 * 1024
#: encoded bytes the logging process holds back while the pipe is full; beyond it,
#: messages are dropped (and counted) as with a full queue
MAX_BACKLOG_BYTES = 64 * 1024 * 1024
#: the pipe's capacity asked for (Linux allows unprivileged processes up to 1 MiB)
PIPE_BYTES = 1024 * 1024
#: the writer process's niceness: the loops that log win a contended core
NICE = 10

_ROOT = str(Path(__file__).resolve().parent.parent)
#: the child's program (not ``-m runlog.sink``: runlog's package imports this module)
_CHILD = "import sys; from runlog.sink import main; sys.exit(main())"


class WriterProcess:
    """The logging process's end: the records of one MCAP file, shipped to a child.

    The same calls as :class:`runlog.mcapfile.McapFile` (channel, message, metadata,
    flush, finish) plus :meth:`ship`; a pipe that broke (the child died) raises
    ``OSError`` from then on, which the logger counts as write errors.
    """

    def __init__(
        self,
        file: Any,
        chunk_size: int,
        compression: str,
        library: str,
        flush_interval_s: float,
    ) -> None:
        fd = file.fileno()
        env = dict(os.environ)
        # the child imports this very runlog, wherever the parent found it
        env["PYTHONPATH"] = os.pathsep.join(p for p in (_ROOT, env.get("PYTHONPATH")) if p)
        argv = [
            sys.executable, "-c", _CHILD, str(fd), "--chunk-size", str(chunk_size),
            "--compression", compression, "--flush-interval", repr(flush_interval_s),
            "--library", library,
        ]  # fmt: skip
        try:
            self._proc = subprocess.Popen(
                argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, pass_fds=(fd,), env=env
            )
        except OSError as exc:
            raise RunlogError(f"cannot start the log writer process: {exc}") from exc
        finally:
            file.close()  # the child has its own descriptor of the file
        assert self._proc.stdin is not None
        self._pipe = self._proc.stdin.fileno()
        try:
            fcntl.fcntl(self._pipe, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        except (AttributeError, OSError):
            pass  # the default 64 KiB: more is held back here while the child catches up
        os.set_blocking(self._pipe, False)
        self._out = bytearray()
        self._last_ship = time.monotonic()
        self._channels = 0
        self._broken: str | None = None
        self.report: dict[str, Any] = {}

    @property
    def pid(self) -> int:
        return self._proc.pid

    def channel(self, topic: str, schema_name: str, schema: bytes) -> int:
        channel = self._channels
        self._channels += 1
        t, n = topic.encode(), schema_name.encode()
        body = _U16.pack(channel) + _U16.pack(len(t)) + t + _U16.pack(len(n)) + n + schema
        self._record(CHANNEL, body)
        return channel

    def message(self, channel: int, log_time: int, data: bytes, sequence: int) -> bool:
        """Queue one message's record; False (not queued) while the backlog is full."""
        if self._broken is not None:
            raise BrokenPipeError(self._broken)
        out = self._out
        if len(out) > MAX_BACKLOG_BYTES:
            self.ship()
            if len(out) > MAX_BACKLOG_BYTES:
                return False
        out += _MESSAGE.pack(MESSAGE, 14 + len(data), channel, sequence, log_time)
        out += data
        return True

    def metadata(self, name: str, record: dict[str, str]) -> None:
        self._record(METADATA, json.dumps({"name": name, "data": record}).encode())

    def _record(self, kind: int, body: bytes) -> None:
        if self._broken is not None:
            raise BrokenPipeError(self._broken)
        self._out += _HEAD.pack(kind, len(body))
        self._out += body

    def ship(self, force: bool = False) -> None:
        """Write what waits into the pipe, as much as fits, if it is time (``force``:
        now); never blocks."""
        out = self._out
        if not out or self._broken is not None:
            return
        now = time.monotonic()
        if not force and now - self._last_ship < SHIP_INTERVAL_S and len(out) < SHIP_BYTES:
            return
        self._last_ship = now
        try:
            n = os.write(self._pipe, out)
        except BlockingIOError:
            return  # the pipe is full: held here until the child has read
        except OSError as exc:
            self._broke(exc)
            raise
        del out[:n]

    def flush(self) -> None:
        self.ship(force=True)

    def _broke(self, exc: OSError) -> None:
        code = self._proc.poll()
        self._broken = (
            f"the log writer process (pid {self._proc.pid}) is gone"
            + (f" (exit status {code})" if code is not None else "")
            + f": {exc.strerror or exc}"
        )
        self._out.clear()

    def finish(self, timeout_s: float = 10.0) -> None:
        """Everything to the child, the pipe closed; waits until the child has finished
        the file. Raises OSError if it could not (its reason from its report)."""
        if self._broken is None and self._out:
            os.set_blocking(self._pipe, True)
            try:
                self._write_all()
            except OSError as exc:
                self._broke(exc)
        try:  # closes the pipe (the child's end of input), reads the child's report
            out, _ = self._proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.communicate()
            raise OSError(
                f"the log writer process did not finish the file in {timeout_s:g} s"
            ) from None
        try:
            self.report = json.loads(out.decode().strip().splitlines()[-1])
        except (ValueError, IndexError, UnicodeDecodeError):
            self.report = {}
        if self._broken is not None:
            raise OSError(self._broken)
        if self._proc.returncode != 0:
            raise OSError(
                f"the log writer process failed (exit status {self._proc.returncode}): "
                f"{self.report.get('error', 'no report')}"
            )

    def _write_all(self) -> None:
        view = memoryview(self._out)
        try:
            while view:
                n = os.write(self._pipe, view)
                view = view[n:]
        finally:
            view.release()
        self._out.clear()


# ---------------------------------------------------------------------- the child


class _Records:
    """Parses the pipe's records and writes them into the file."""

    def __init__(self, out: McapFile) -> None:
        self.out = out
        self.pending = bytearray()
        self.channels: dict[int, int] = {}  # the logger's channel id -> the file's
        self.messages = 0

    def feed(self, data: bytes) -> None:
        buf = self.pending
        buf += data
        view = memoryview(buf)
        pos, end = 0, len(buf)
        head = _HEAD.size
        try:
            while end - pos >= head:
                kind, length = _HEAD.unpack_from(view, pos)
                if end - pos - head < length:
                    break  # the rest of this record is still in the pipe
                body = pos + head
                if kind == MESSAGE:
                    channel, sequence, log_time = _MESSAGE_FIELDS.unpack_from(view, body)
                    data_start = body + _MESSAGE_FIELDS.size
                    self.out.message(
                        self.channels[channel], log_time, bytes(view[data_start : body + length]),
                        sequence,
                    )  # fmt: skip
                    self.messages += 1
                elif kind == CHANNEL:
                    self._channel(bytes(view[body : body + length]))
                elif kind == METADATA:
                    record = json.loads(bytes(view[body : body + length]))
                    self.out.metadata(record["name"], record["data"])
                else:
                    raise ValueError(f"unknown record kind {kind} at byte {pos} of the pipe")
                pos = body + length
        finally:
            view.release()
            del buf[:pos]

    def _channel(self, body: bytes) -> None:
        (channel,) = _U16.unpack_from(body, 0)
        (n,) = _U16.unpack_from(body, 2)
        topic = body[4 : 4 + n].decode()
        (m,) = _U16.unpack_from(body, 4 + n)
        name = body[6 + n : 6 + n + m].decode()
        self.channels[channel] = self.out.channel(topic, name, body[6 + n + m :])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m runlog.sink",
        description="Write one MCAP file from the records a RunLogger sends on stdin.",
    )
    ap.add_argument("fd", type=int, help="the open file descriptor of the MCAP file")
    ap.add_argument("--chunk-size", type=int, default=256 * 1024)
    ap.add_argument("--compression", choices=sorted(COMPRESSION), default="zstd")
    ap.add_argument("--flush-interval", type=float, default=0.25)
    ap.add_argument("--library", default="runlog")
    args = ap.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the logging process ends us
    try:
        os.setpriority(os.PRIO_PROCESS, 0, max(os.getpriority(os.PRIO_PROCESS, 0), NICE))
    except (AttributeError, OSError):
        pass
    report: dict[str, Any] = {"messages": 0, "errors": 0}
    status = 0
    out = McapFile(os.fdopen(args.fd, "wb"), args.chunk_size, args.compression, args.library)
    records = _Records(out)
    stdin = sys.stdin.fileno()
    last_flush = time.monotonic()
    dirty = failed = False
    while True:
        timeout = max(0.0, last_flush + args.flush_interval - time.monotonic()) if dirty else None
        readable = select.select([stdin], [], [], timeout)[0]
        if readable:
            data = os.read(stdin, PIPE_BYTES)
            if not data:
                break  # the logger closed it, or its process died
            if failed:
                continue  # drain: the logging process must never block on us
            try:
                records.feed(data)
                dirty = True
            except (OSError, ValueError, KeyError) as exc:
                failed, status = True, 1
                report["errors"] += 1
                report["error"] = f"{type(exc).__name__}: {exc}"
                print(f"runlog.sink: {report['error']}", file=sys.stderr)
        if dirty and time.monotonic() - last_flush >= args.flush_interval:
            try:
                out.flush()
            except OSError as exc:
                failed, status = True, 1
                report["errors"] += 1
                report["error"] = f"cannot write the log: {exc.strerror or exc}"
            last_flush = time.monotonic()
            dirty = False
    if records.pending:  # the logging process died in the middle of a record
        report["truncated_bytes"] = len(records.pending)
    try:
        out.finish()
    except (OSError, ValueError) as exc:
        status = 1
        report["errors"] += 1
        report["error"] = f"cannot finish the log: {exc}"
    report["messages"] = records.messages
    try:
        print(json.dumps(report), flush=True)
    except OSError:
        pass  # nobody is listening: the logging process is gone
    return status


if __name__ == "__main__":
    sys.exit(main())
