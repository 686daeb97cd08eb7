"""End-to-end runs: `flightstack demo` exactly as a user runs it (the console script).

``demo_run``, the session's one plain ``flightstack demo``, lives in
``tests/conftest.py`` (every directory shares it). ``run_demo`` runs a variant
(faults, configs, backend) of its own.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

from tests.conftest import DEMO_TIMEOUT_S, FLIGHTSTACK, DemoRun


def run_demo(
    out: Path, *extra: str, timeout: float = DEMO_TIMEOUT_S, analysis: bool = True
) -> DemoRun:
    """``flightstack demo --out OUT --quiet --no-plots EXTRA...`` as a subprocess
    (``analysis=False``: ``--no-analysis``, for tests that read only the logs)."""
    cmd = [FLIGHTSTACK, "demo", "--out", str(out), "--quiet", *extra]
    if not analysis:
        cmd.append("--no-analysis")
    if "--plots" in extra:
        cmd.remove("--plots")
    else:
        cmd.append("--no-plots")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    return DemoRun(out, proc.returncode, proc.stdout, proc.stderr)


def config_dir(tmp: Path, experiment_toml: str) -> Path:
    """A --config directory with only an experiment.toml (the rest: defaults)."""
    d = tmp / "config"
    d.mkdir(parents=True, exist_ok=True)
    (d / "experiment.toml").write_text(experiment_toml)
    return d
