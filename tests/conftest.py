"""Shared by every test directory: ``demo_run``, the one `flightstack demo` of a session.

``demo_run`` (session scope) runs exactly what the README says, ``flightstack demo``
with no arguments in a fresh directory (lockstep, default seed 1, plots), once per
session, and shares its run directory: every part's assertions on a real run
(e2e, estimation, analysis, ...) read the same logs: ``DemoRun.dir / "run.mcap"``,
``"sitl.mcap"``, ``"plan.json"``, ``"report/summary.json"``. Tests using it are
``slow``. Variants (faults, configs, backend): ``tests/e2e/conftest.py``'s ``run_demo``.

Hypothesis runs derandomized (profile ``ci``): CI is one run on a fresh machine, and
a red build must fail the same way again on the developer's. ``HYPOTHESIS_PROFILE=
explore`` draws new examples every run, for hunting bugs (a failure found there goes
into the test as an ``@example``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from hypothesis import settings

import runlog

settings.register_profile("ci", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

FLIGHTSTACK = shutil.which("flightstack", path=str(Path(sys.executable).parent)) or "flightstack"
DEMO_TIMEOUT_S = 240


@dataclass
class DemoRun:
    """One finished `flightstack demo`: its directory, exit status and output."""

    dir: Path
    returncode: int
    stdout: str
    stderr: str
    _logs: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return json.loads((self.dir / "report" / "summary.json").read_text())

    def topics(self, log: str = "run.mcap") -> dict[str, list[tuple[float, dict]]]:
        """All records of a log by topic: [(log time s, message dict)]."""
        if log not in self._logs:
            out: dict[str, list] = defaultdict(list)
            for topic, t_ns, msg in runlog.read(self.dir / log):
                out[topic].append((t_ns / 1e9, msg))
            self._logs[log] = dict(out)
        return self._logs[log]

    def events(self, log: str = "run.mcap") -> list[tuple[float, str]]:
        return [(t, m["message"]) for t, m in self.topics(log).get("/events", [])]

    def event_time(self, prefix: str, log: str = "run.mcap") -> float | None:
        return next((t for t, text in self.events(log) if text.startswith(prefix)), None)


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory) -> DemoRun:
    """Exactly what the README says: ``flightstack demo``, no arguments, in a fresh
    directory (lockstep, default seed, plots); run once per session."""
    cwd = tmp_path_factory.mktemp("demo")
    proc = subprocess.run(
        [FLIGHTSTACK, "demo"], cwd=cwd, capture_output=True, text=True, timeout=DEMO_TIMEOUT_S
    )
    if proc.returncode != 0:
        pytest.fail(f"flightstack demo exited {proc.returncode}: {proc.stderr.strip()[-500:]}")
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("run directory: "))
    run_dir = cwd / line.split(": ", 1)[1].strip()
    assert run_dir.parent == cwd / "runs"  # the default runs/<timestamp>
    return DemoRun(run_dir, proc.returncode, proc.stdout, proc.stderr)
