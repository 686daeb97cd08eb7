"""``flightstack check`` against the SITL as a lab would run it: the console script, a
real-time SITL process, real MAVLink (PARAM_REQUEST_READ, TIMESYNC, ODOMETRY) and NatNet."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from flightstack.commands.demo import SitlProcess, free_udp_port
from tests.conftest import FLIGHTSTACK

pytestmark = pytest.mark.slow
NUM = r"-?\d+\.\d+"


def _sitl(tmp: Path, sitl_config: Path | None = None) -> tuple[SitlProcess, int, str]:
    """A real-time SITL sending MAVLink to a free port: (process, port, NatNet address)."""
    port = free_udp_port()
    argv = ["--mavlink", f"udpout:127.0.0.1:{port}", "--natnet", "127.0.0.1:0", "--realtime"]
    if sitl_config is not None:
        argv += ["--config", str(sitl_config)]
    sitl = SitlProcess(argv, tmp / "sitl.log")
    try:
        host, natnet = sitl.wait_ready(60.0)
    except BaseException:
        sitl.stop()
        raise
    return sitl, port, f"{host}:{natnet}"


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """One default real-time SITL for the checks that need no SITL config of their own
    (each ``check`` binds the port it sends to in turn)."""
    sitl, port, natnet = _sitl(tmp_path_factory.mktemp("lab"))
    yield port, natnet
    sitl.stop()


def _run_check(port: int, natnet: str, config: Path | None = None, listen: float = 1.0,
               extra: tuple[str, ...] = ()):  # fmt: skip
    """``flightstack check`` at a SITL: (exit code, {name: line}, process)."""
    cmd = [FLIGHTSTACK, "check", "--connect", f"udpin:127.0.0.1:{port}", "--natnet", natnet,
           "--listen", str(listen)]  # fmt: skip
    if config is not None:
        cmd += ["--config", str(config)]
    cmd += list(extra)
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    return proc.returncode, _lines(proc), proc


def _lines(proc) -> dict[str, str]:
    out = {}
    for line in proc.stdout.splitlines():
        status, _, rest = line.partition("  ")
        if status in ("PASS", "WARN", "FAIL", "SKIP"):
            name = rest[:18].strip()
            out[name] = f"{status} {rest[18:].strip()}"
    return out


def _config(tmp: Path, name: str, files: dict[str, str]) -> Path:
    d = tmp / name
    d.mkdir()
    for fname, text in files.items():
        (d / fname).write_text(text)
    return d


def _plan(tmp: Path) -> Path:
    from planner.config import load_planner_configs
    from planner.plan import save_plan
    from planner.throw import plan_throw

    pc = load_planner_configs(None)
    return save_plan(plan_throw(pc.vehicle, pc.pole, pc.throw), tmp / "plan.json")


def test_check_passes_on_the_simulated_lab(tmp_path, lab):
    rc, lines, proc = _run_check(*lab, extra=("--plan", str(_plan(tmp_path))))
    assert rc == 0, proc.stdout + proc.stderr
    assert proc.stdout.splitlines()[-1].startswith("check: ready to fly")
    for name in ("vehicle", "MPC_THR_HOVER", "COM_OF_LOSS_T", "link round trip",
                 "motion capture", "rigid bodies", "mocap frames", "tracking", "mocap latency",
                 "mocap noise", "vehicle position", "pole on vehicle", "plan inner loop",
                 "throw in geofence", "external vision", "ATTITUDE rate", "battery",
                 "safety pilot RC"):  # fmt: skip
        assert lines.get(name, "").startswith("PASS"), (name, proc.stdout)
    assert "disarmed" in lines["vehicle"]
    assert lines["battery"] == "PASS 100 %, 16.80 V (least 30 %)"  # the SITL's full 4S pack
    # the SITL's parameters as read over MAVLink, the int one decoded byte-wise
    assert "1 s without setpoints, then holds" in lines["COM_OF_LOSS_T"]
    assert "200 Hz" in lines["mocap frames"]
    # the SITL's vehicle faces +x, the default throw's heading: no turn
    position = lines["vehicle position"]
    facing = re.search(r"facing (-?\d+) deg, the throw's heading 0 deg", position)
    assert facing and abs(int(facing[1])) <= 3, position  # 0, give or take the mocap's noise
    assert "turns it" not in position
    # where the plan's pole comes back down, from there: downrange along +x, 1.1 s after
    # the release, nearly flat (Fig. 5's throw is no catch for an upright cup)
    pattern = rf"PASS \(({NUM}), ({NUM}), ({NUM})\) m, ({NUM}) s after the release, (\d+) deg"
    catch = re.search(pattern, lines["catch point"])
    assert catch, lines["catch point"]
    x, y, z, t, tilt = (float(g) for g in catch.groups())
    assert 3.0 < x < 6.0 and abs(y) < 0.05 and 3.5 < z < 4.5 and 0.8 < t < 1.4 and tilt > 70
    # the balance starts the throw from the SITL's hover at 2 m: up past 6 m
    room = lines["throw in geofence"].replace("-0.00", "0.00")
    assert "from (0.00, 0.00, 2.00) m: up to z = 6." in room, room
    latency_ms = float(lines["mocap latency"].split()[1])
    assert 29.5 <= latency_ms <= 40.0  # the SITL's configured 30 ms, plus the hop here


def test_check_fails_a_throw_that_leaves_the_geofence(tmp_path, lab):
    """A 3.5 m ceiling: fly would abort at the balance's start; check says so first. And
    vehicle.toml's rate loop is not the one the plan was made for: a warning."""
    cfg = _config(tmp_path, "cfg", {"experiment.toml": "[safety]\nfence_max = [8.0, 5.0, 3.5]\n"
                                                      "[throw]\nheading_deg = -90.0\n",
                                    "vehicle.toml": "rate_tau = 0.05\n"})  # fmt: skip
    rc, lines, proc = _run_check(*lab, config=cfg, extra=("--plan", str(_plan(tmp_path))))
    assert rc == 1, proc.stdout + proc.stderr
    room = lines["throw in geofence"]
    assert room.startswith("FAIL") and "the vehicle reaches z = " in room, room
    assert "beyond fence_max 3.50 m" in room and "the pole reaches z = " in room
    assert lines["vehicle position"].startswith("PASS")  # it stands inside the fence
    turn = re.search(r"the balance turns it ([+-]\d+) deg first", lines["vehicle position"])
    assert turn and abs(int(turn[1]) + 90) <= 3, lines["vehicle position"]
    loop = lines["plan inner loop"]
    assert loop.startswith("WARN") and "rate_tau 20 ms (vehicle.toml 50)" in loop, loop


def test_check_fails_on_a_body_motive_does_not_stream(tmp_path, lab):
    cfg = _config(tmp_path, "cfg", {"experiment.toml": '[estimator]\npole_body = "stick"\n'})
    rc, lines, proc = _run_check(*lab, config=cfg)
    assert rc == 1, proc.stdout + proc.stderr
    assert lines["rigid bodies"].startswith("FAIL")
    assert "'stick'" in lines["rigid bodies"] and "seen: pole, vehicle" in lines["rigid bodies"]
    assert lines["pole on vehicle"].startswith("SKIP")
    assert lines["vehicle"].startswith("PASS")  # the vehicle's side is judged all the same
    assert "NOT ready to fly: 1 failed (rigid bodies)" in proc.stdout


def test_check_warns_of_a_wrong_thrust_mapping_and_noisy_mocap_and_fails_a_low_battery(
    tmp_path,
):
    """vehicle.toml's thrust curve is not the vehicle's (MPC_THR_HOVER says so), and the
    mocap is 3x noisier than the estimator assumes, and no safety pilot's RC: three
    warnings; and the pack is at 25 %, below [safety] battery_min_pct: not ready."""
    cfg = _config(tmp_path, "cfg", {"vehicle.toml": "thrust_full = 26.0\n"})
    sitl_toml = ("[mocap]\nnoise_pos = 0.003\n[autopilot]\nbattery_start_pct = 25.0\n"
                 "rc_receiver = false\n")  # fmt: skip
    noisy = _config(tmp_path, "noisy", {"sitl.toml": sitl_toml})
    sitl, port, natnet = _sitl(tmp_path, noisy)
    try:
        rc, lines, proc = _run_check(port, natnet, config=cfg)
    finally:
        sitl.stop()
    assert rc == 1, proc.stdout + proc.stderr
    assert lines["MPC_THR_HOVER"].startswith("WARN"), lines["MPC_THR_HOVER"]
    assert "0.521 on the vehicle" in lines["MPC_THR_HOVER"]
    assert lines["mocap noise"].startswith("WARN") and "3." in lines["mocap noise"]
    assert lines["safety pilot RC"].startswith("WARN no RC receiver with a transmitter")
    assert sum(v.startswith("WARN") for v in lines.values()) == 3, lines
    battery = lines["battery"]
    volts = 4 * (3.5 + 0.7 * 0.25)  # the SITL's 4S pack, linear from 3.5 V to 4.2 V a cell
    expect = f"FAIL 25 %, {volts:.2f} V: below [safety] battery_min_pct = 30 %"
    assert battery.startswith(expect), battery
    assert proc.stdout.splitlines()[-1] == "check: NOT ready to fly: 1 failed (battery)"


def test_check_fails_without_vehicle_or_motion_capture(tmp_path):
    """Nothing listening: both connects fail after --timeout, everything else is skipped."""
    cmd = [FLIGHTSTACK, "check", "--connect", f"udpin:127.0.0.1:{free_udp_port()}",
           "--natnet", f"127.0.0.1:{free_udp_port()}", "--timeout", "0.5"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    lines = _lines(proc)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert lines["vehicle"].startswith("FAIL") and "no vehicle heartbeat" in lines["vehicle"]
    assert lines["motion capture"].startswith("FAIL")
    assert all(v.startswith("SKIP") for k, v in lines.items()
               if k not in ("vehicle", "motion capture")), lines  # fmt: skip
    assert "2 failed (vehicle, motion capture)" in proc.stdout
