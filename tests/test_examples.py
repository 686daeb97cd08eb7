"""The runnable scripts in examples/: each runs as a user runs it, and says something true.

Every example is started as a subprocess with this interpreter (the venv's), with
short arguments, and its printed result is checked against an independent
computation or a property that could fail.
"""

from __future__ import annotations

import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import runlog
from planner.config import PoleConfig, ThrowConfig, load_spec, resolve_file
from planner.flight import plan_release_state, predict_flight
from planner.models import release_thrust
from planner.plan import load_plan

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
NUMBER = r"[-+]?\d+\.\d+"


def run(script: str, *args: str, cwd: Path, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def ok(script: str, *args: str, cwd: Path) -> str:
    proc = run(script, *args, cwd=cwd)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def _pole() -> PoleConfig:
    return load_spec(PoleConfig, resolve_file(None, "pole.toml"))


@pytest.mark.parametrize(
    "script", ["plan_custom_throw.py", "pole_flight.py", "read_log.py", "listen_mocap.py"]
)
def test_help(script, tmp_path):
    out = ok(script, "--help", cwd=tmp_path)
    assert out.startswith("usage: " + script)


# ----------------------------------------------------------------- plan_custom_throw


def test_plan_custom_throw_writes_a_valid_plan_of_the_requested_duration(tmp_path):
    out = ok("plan_custom_throw.py", "--T", "2.2", "--out", "p.json", cwd=tmp_path)
    plan = load_plan(tmp_path / "p.json")
    assert plan.T == pytest.approx(2.2)
    assert np.all(plan.F_N_per_mass >= -1e-6)
    apex_z = float(re.search(rf"apex: x = {NUMBER} m, z = ({NUMBER}) m", out).group(1))
    expected = predict_flight(plan_release_state(plan), _pole()).apex_position[2]
    assert apex_z == pytest.approx(expected, abs=1e-3)


def test_plan_custom_throw_refuses_a_broken_design_condition_and_fixes_it(tmp_path):
    bad = run("plan_custom_throw.py", "--alpha-dot", "2.4", "--out", "bad.json", cwd=tmp_path)
    assert bad.returncode == 1
    assert "design condition" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "bad.json").exists()

    ok("plan_custom_throw.py", "--alpha-dot", "2.4", "--fix-thrust", "--out", "p.json",
       cwd=tmp_path)  # fmt: skip
    plan = load_plan(tmp_path / "p.json")
    throw = load_spec(ThrowConfig, resolve_file(None, "throw.toml"))
    s_T = list(throw.s_T)
    s_T[6] = 2.4
    assert plan.state[-1, 6] == pytest.approx(2.4, abs=1e-6)
    assert plan.input[-1, 0] == pytest.approx(release_thrust(s_T, plan.L), abs=1e-6)
    assert abs(plan.F_N_per_mass[-1]) < 1e-6


def test_plan_custom_throw_out_of_range_T_is_a_one_line_error(tmp_path):
    proc = run("plan_custom_throw.py", "--T", "0.1", cwd=tmp_path)
    assert proc.returncode == 1
    assert proc.stderr.count("\n") == 1 and "'T' = 0.1" in proc.stderr


# ----------------------------------------------------------------------- pole_flight


def _flight_rows(out: str) -> dict[str, list[float]]:
    rows = {}
    for name in ("no drag", "drag"):
        line = next(ln for ln in out.splitlines() if ln.startswith(f"{name:8s} "))
        rows[name] = [float(v) for v in line[8:].split()]
    return rows


def test_pole_flight_drag_lowers_the_apex(tmp_path):
    rows = _flight_rows(ok("pole_flight.py", cwd=tmp_path))
    apex_z, apex_t = 0, 2
    assert rows["no drag"][apex_z] > rows["drag"][apex_z]
    assert rows["no drag"][apex_t] > rows["drag"][apex_t]
    for r in rows.values():
        assert len(r) == 7  # apex z, x, t; catch x, t; land x, t: all found


def test_pole_flight_zero_drag_scale_gives_the_ballistic_flight_twice(tmp_path):
    rows = _flight_rows(ok("pole_flight.py", "--drag-scale", "0", "--vz", "6.0", cwd=tmp_path))
    assert rows["no drag"] == rows["drag"]
    # Ballistic apex of the centre: z_c + v_cz^2 / 2g, with the centre's state printed.
    out = ok("pole_flight.py", "--drag-scale", "0", "--vz", "6.0", cwd=tmp_path)
    m = re.search(rf"pole centre at release: x = {NUMBER} m, z = ({NUMBER}) m, "
                  rf"v = \({NUMBER}, ({NUMBER})\)", out)  # fmt: skip
    z0, vz0 = float(m.group(1)), float(m.group(2))
    assert rows["drag"][0] == pytest.approx(z0 + vz0**2 / (2 * 9.81), abs=2e-3)


# -------------------------------------------------------------------------- read_log


def test_read_log_table_matches_the_file(tmp_path):
    out = ok("read_log.py", "--out", "pole.mcap", "--rate", "50", "--rows", "5", cwd=tmp_path)
    records = list(runlog.read(tmp_path / "pole.mcap"))
    poles = [msg for topic, _t, msg in records if topic == "/truth/pole"]
    written = int(re.search(r"wrote pole\.mcap: (\d+) samples", out).group(1))
    assert written == len(poles) > 10
    assert f"/truth/pole {len(poles)}" in out
    z_max = max(m["p"][2] for m in poles)
    printed = float(re.search(rf"highest sample: z = ({NUMBER}) m", out).group(1))
    assert printed == pytest.approx(z_max, abs=1e-3)
    table = [ln for ln in out.splitlines() if re.fullmatch(r"(\s+[-+]?\d+\.\d+){6}", ln)]
    assert len(table) == 5
    assert any(m["message"] == "apex" for topic, _t, m in records if topic == "/events")


# ---------------------------------------------------------------------- listen_mocap

FRAME = re.compile(
    rf"frame\s+(\d+) t\s+{NUMBER} s .*vehicle \[({NUMBER}) ({NUMBER}) ({NUMBER})\] m .*"
    rf"pole \[({NUMBER}) ({NUMBER}) ({NUMBER})\] m"
)


def _frames(out: str) -> list[tuple[int, np.ndarray, np.ndarray]]:
    got = []
    for m in FRAME.finditer(out):
        v = np.array([float(m.group(i)) for i in (2, 3, 4)])
        p = np.array([float(m.group(i)) for i in (5, 6, 7)])
        got.append((int(m.group(1)), v, p))
    return got


def test_listen_mocap_self_test_prints_vehicle_and_pole_frames(tmp_path):
    out = ok("listen_mocap.py", "--self-test", "--frames", "4", cwd=tmp_path)
    assert "rigid bodies: vehicle (id 1), pole (id 2)" in out
    got = _frames(out)
    assert len(got) == 4
    numbers = [n for n, _v, _p in got]
    assert numbers == sorted(set(numbers))
    L = _pole().L
    for _n, v, p in got:  # the made-up hover: pole balanced upright on the vehicle at 2 m
        assert v[2] == pytest.approx(2.0, abs=0.01)
        assert p[2] - v[2] == pytest.approx(L, abs=0.01)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_listen_mocap_hears_the_sitl_in_real_time(tmp_path):
    natnet, mav = _free_udp_port(), _free_udp_port()
    sitl = subprocess.Popen(
        [sys.executable, "-m", "sitl", "--realtime", "--natnet", f"127.0.0.1:{natnet}",
         "--mavlink", f"udpout:127.0.0.1:{mav}", "--duration", "20"],
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        proc = run("listen_mocap.py", f"127.0.0.1:{natnet}", "--frames", "3", "--timeout", "15",
                   cwd=tmp_path)  # fmt: skip
        assert proc.returncode == 0, proc.stderr
    finally:
        sitl.terminate()
        try:
            sitl.wait(10)
        except subprocess.TimeoutExpired:
            sitl.kill()
            sitl.wait()
    got = _frames(proc.stdout)
    assert len(got) == 3
    L = _pole().L
    for _n, v, p in got:  # sitl.toml start: hover at (0, 0, 2) with the pole balanced
        assert v == pytest.approx([0.0, 0.0, 2.0], abs=0.02)
        assert p[2] - v[2] == pytest.approx(L, abs=0.02)
