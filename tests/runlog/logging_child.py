"""A real logging process killed with SIGKILL mid-run (the runlog tests' crash harness).

:func:`kill_a_logging_child` starts a child that writes one `/truth/pole` message a
millisecond (log time = its index) and prints its progress, kills it once it has run
``run_s`` seconds, and returns what it printed.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

CHILD = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {tests!r})
    from runlog_types import TruthPole
    from runlog import RunLogger
    log = RunLogger(sys.argv[1], run={{"seed": 1}}, flush_interval_s=0.1, writer={writer!r})
    print("writer", log._out.pid if {writer!r} == "process" else 0, flush=True)
    k = 0
    start = time.monotonic()
    while True:
        log.write("/truth/pole", TruthPole(k * 0.001, [0.0, 0.0, 1.0], [], [], [], True), k)
        if k % 20 == 0:
            {pending}
            print(k, time.monotonic() - start, flush=True)
        k += 1
        time.sleep(0.001)
    """
)


def kill_a_logging_child(
    tmp_path: Path, path: Path, run_s: float, writer: str = "thread", write_pending: bool = False
) -> tuple[list[tuple[int, float]], int]:
    """(progress lines (message index, seconds since the start), the writer process's
    pid or 0) of a child logging to ``path``, SIGKILLed after ``run_s`` seconds;
    ``write_pending``: it encodes in its own loop every 20 messages, as a lockstep
    loop's waits do."""
    script = tmp_path / "child.py"
    pending = "log.write_pending(100)" if write_pending else "pass"
    script.write_text(
        CHILD.format(tests=str(Path(__file__).parent), writer=writer, pending=pending)
    )
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, str(script), str(path)], stdout=subprocess.PIPE, text=True, env=env
    )
    progress: list[tuple[int, float]] = []
    try:
        assert proc.stdout is not None
        writer_pid = int(proc.stdout.readline().split()[1])
        for line in proc.stdout:
            k, elapsed = line.split()
            progress.append((int(k), float(elapsed)))
            if float(elapsed) > run_s:
                break
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    assert progress, "the child made no progress"
    return progress, writer_pid
