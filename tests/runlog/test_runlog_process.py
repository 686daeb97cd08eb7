"""RunLogger(writer="process"): the file made by a writer process (runlog.sink) — when
the logging process dies, when the writer process dies, Ctrl-C, bad use."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
from logging_child import kill_a_logging_child
from runlog_types import TruthPole

import runlog
from runlog import RunlogError, RunLogger


def _pole(k: int) -> TruthPole:
    return TruthPole(k * 0.001, [0.0, 0.0, 1.0], [0.1], [0.0], [0.0], True)


def _until(done, timeout_s: float = 10.0) -> bool:
    """Poll ``done()`` until true (a slow machine's child takes its time to start)."""
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def _gone(pid: int, timeout_s: float = 10.0) -> bool:
    """The process ``pid`` (not our child: nobody else reaps those) has ended."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        try:  # exited, not yet reaped by whoever adopted it (a container's init may not)
            if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                return True
        except (OSError, IndexError):
            pass
        time.sleep(0.01)
    return False


def test_sigkill_of_the_logging_process_leaves_a_finished_file(tmp_path: Path) -> None:
    """The writer process sees its pipe end and finishes the file: summary included,
    everything handed to it (older than the hand-over interval) in it."""
    path = tmp_path / "killed.mcap"
    progress, writer_pid = kill_a_logging_child(
        tmp_path, path, run_s=1.5, writer="process", write_pending=True
    )
    assert _gone(writer_pid), "the writer process outlived its logger's process"
    reader = runlog.LogReader(path)
    seqs = [r.log_time_ns for r in reader]
    assert reader.complete  # summary and footer: the writer process finished it
    assert reader.metadata["run"]["seed"] == "1"
    assert seqs == list(range(len(seqs)))  # an unbroken prefix
    # everything handed over more than 0.2 s before the kill (hand-over every 20
    # messages, shipped at most 10 ms later)
    last_elapsed = progress[-1][1]
    handed = [k for k, e in progress if e <= last_elapsed - 0.2]
    assert handed and seqs[-1] >= handed[-1]


def test_a_dead_writer_process_is_counted_and_the_logger_still_closes(tmp_path: Path) -> None:
    path = tmp_path / "orphan.mcap"
    log = RunLogger(path, writer="process", flush_interval_s=0.05)
    for k in range(200):
        log.write("/truth/pole", _pole(k), k)
    log.write_pending(1000)
    log._out.flush()
    # the writer process has written and flushed them
    assert _until(lambda: path.stat().st_size > 0 and len(list(runlog.read(path))) == 200)
    os.kill(log._out.pid, signal.SIGKILL)
    assert log._out._proc.wait(5) == -signal.SIGKILL
    for k in range(200, 400):
        log.write("/truth/pole", _pole(k), k)
    t0 = time.monotonic()
    log.close()
    assert time.monotonic() - t0 < 5.0
    assert log.errors >= 1  # the broken pipe, not silence
    reader = runlog.LogReader(path)
    seqs = [r.log_time_ns for r in reader]
    assert not reader.complete
    assert seqs == list(range(200))  # what it had flushed before it died


def test_ctrl_c_is_the_logging_processs_to_handle(tmp_path: Path) -> None:
    """SIGINT (the terminal sends it to the whole group) does not end the writer
    process; the file is finished when the logger closes."""
    path = tmp_path / "sigint.mcap"
    log = RunLogger(path, writer="process")
    for k in range(50):
        log.write("/truth/pole", _pole(k), k)
    # the child has started (its signal handling set before it writes the file's header)
    assert _until(lambda: path.stat().st_size > 0)
    os.kill(log._out.pid, signal.SIGINT)
    time.sleep(0.1)
    for k in range(50, 100):
        log.write("/truth/pole", _pole(k), k)
    log.close()
    assert log.errors == 0
    assert log._out._proc.returncode == 0  # it ended when its pipe did, not by the signal
    reader = runlog.LogReader(path)
    assert [r.log_time_ns for r in reader] == list(range(100))
    assert reader.complete
    assert reader.metadata["runlog_stats"]["written"] == "100"


def test_the_writer_is_checked(tmp_path: Path) -> None:
    with pytest.raises(RunlogError, match="writer must be one of .*'process'.*got 'fork'"):
        RunLogger(tmp_path / "a.mcap", writer="fork")
    (tmp_path / "file").write_text("")  # a file where the log's directory should be
    with pytest.raises(RunlogError, match="cannot open log file"):
        RunLogger(tmp_path / "file" / "b.mcap", writer="process")
