"""Reading unfinished files: truncated at any byte, and after SIGKILL of a real writer."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from runlog_types import TruthPole

import runlog
from runlog import LogReadError, RunLogger, to_ns

REPO = Path(__file__).resolve().parents[2]


def _write_log(path: Path, n: int, chunk_size: int) -> list[int]:
    times = [to_ns(k * 0.01) for k in range(n)]
    with RunLogger(path, run={"seed": 1}, chunk_size=chunk_size) as log:
        for k, t in enumerate(times):
            log.write("/truth/pole", TruthPole(t * 1e-9, [0.0, 1.0, 2.0], [], [], [], True), t)
            if k % 50 == 0:
                log.event(f"tick {t}", t)
    return times


@pytest.mark.parametrize("chunk_size", [512, 1 << 20])
def test_truncated_anywhere_reads_a_prefix(tmp_path: Path, chunk_size: int) -> None:
    full = tmp_path / "full.mcap"
    times = _write_log(full, 300, chunk_size)
    data = full.read_bytes()
    expected = [(topic, t) for topic, t, _ in runlog.read(full)]
    assert len(expected) == len(times) + 6
    cut_path = tmp_path / "cut.mcap"
    seen_lengths = set()
    seed_at = data.index(b"seed")  # the run record follows the header
    run_end = data.index(b"clock", seed_at)  # ... and the clock record follows it
    for cut in range(1, len(data), max(1, len(data) // 400)):
        cut_path.write_bytes(data[:cut])
        reader = runlog.LogReader(cut_path)
        try:
            got = [(r.topic, r.log_time_ns) for r in reader]
        except LogReadError:  # only a torn header: the writer died inside its constructor
            assert cut < seed_at
            continue
        assert got == expected[: len(got)], f"cut at {cut} is not a prefix"
        assert reader.complete is (cut >= len(data) - 8)  # footer read, only magic cut
        if cut > run_end:
            assert "run" in reader.metadata  # written first, survives any later cut
        seen_lengths.add(len(got))
    if chunk_size < len(data) // 4:  # small chunks: partial files keep partial data
        assert len(seen_lengths) > 3


def test_not_mcap_or_empty_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "text.mcap").write_text("hello world, not an mcap file")
    with pytest.raises(LogReadError, match="empty"):
        list(runlog.read(tmp_path / "empty.mcap"))
    with pytest.raises(LogReadError, match="not an MCAP"):
        list(runlog.read(tmp_path / "text.mcap"))
    with pytest.raises(LogReadError, match="no such"):
        list(runlog.read(tmp_path / "missing.mcap"))


CHILD = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {tests!r})
    from runlog_types import TruthPole
    from runlog import RunLogger
    log = RunLogger(sys.argv[1], run={{"seed": 1}}, flush_interval_s=0.1)
    k = 0
    start = time.monotonic()
    while True:
        log.write("/truth/pole", TruthPole(k * 0.001, [0.0, 0.0, 1.0], [], [], [], True), k)
        if k % 20 == 0:
            print(k, time.monotonic() - start, flush=True)
        k += 1
        time.sleep(0.001)
    """
)


def test_sigkill_keeps_everything_older_than_one_second(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    script = tmp_path / "child.py"
    script.write_text(CHILD.format(tests=str(Path(__file__).parent)))
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, str(script), str(path)], stdout=subprocess.PIPE, text=True, env=env
    )
    progress: list[tuple[int, float]] = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            k, elapsed = line.split()
            progress.append((int(k), float(elapsed)))
            if float(elapsed) > 2.5:
                break
        kill_time = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    # The last progress line was printed just before the kill; everything written
    # by one second before it must be on disk.
    last_elapsed = progress[-1][1]
    old_enough = [k for k, e in progress if e <= last_elapsed - 1.0]
    assert old_enough, "the child made no progress"
    assert time.monotonic() - kill_time < 5.0
    reader = runlog.LogReader(path)
    seqs = [r.log_time_ns for r in reader]
    assert not reader.complete
    assert reader.metadata["run"]["seed"] == "1"
    assert seqs == list(range(len(seqs)))  # an unbroken prefix
    assert seqs[-1] >= old_enough[-1]
