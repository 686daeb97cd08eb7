"""`python -m sitl` / `flightstack sitl` as a process: runs, stops on SIGINT or --duration, logs."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time

import pytest
from sitl_harness import HOVER, LockstepClient, client, client_port, free_udp_port, wait_for

import runlog

pytestmark = pytest.mark.slow


def start(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "sitl", "--natnet", "127.0.0.1:0", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_sigint_finishes_the_log(tmp_path):
    path = tmp_path / "sitl.mcap"
    port = free_udp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", port))
        proc = start("--realtime", "--mavlink", f"udpout:127.0.0.1:{port}", "--log", str(path))
        sink.settimeout(20)
        sink.recv(65536)  # it is up and talking
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    meta = runlog.read_run(path)
    assert meta["clock"] == "unix" and meta["seed"] == 0
    records = list(runlog.read(path))
    truth = [r for r in records if r[0] == "/truth/vehicle"]
    assert len(truth) > 100  # ~1 s at 200 Hz
    events = [d["message"] for topic, _, d in records if topic == "/events"]
    assert events[-1] == "sitl stopped"


def test_duration_in_lockstep_and_sim_time_log(tmp_path):
    path = tmp_path / "sitl.mcap"
    conn = client()
    proc = start(
        "--lockstep", "--duration", "1.0", "--seed", "4",
        "--mavlink", f"udpout:127.0.0.1:{client_port(conn)}", "--log", str(path),
        "--inject", "pole_push@0.1:0:0.2",
    )  # fmt: skip
    LockstepClient(conn).run(1.0, lambda t: ((0.0, 0.0, 0.0), HOVER))
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    meta = runlog.read_run(path)
    assert meta["clock"] == "sim" and meta["seed"] == 4
    assert meta["config"]["inject"][0]["kind"] == "pole_push"
    times = [t for topic, t, _ in runlog.read(path) if topic == "/truth/pole"]
    assert times[0] == 0 and times[-1] == 1_000_000_000  # sim time, ns, 200 Hz
    assert len(times) == 201


@pytest.mark.parametrize(
    "args, words",
    [
        (["--config", "/no/such/dir"], ["no such config"]),
        (["--inject", "meteor@1"], ["--inject", "meteor"]),
        (["--mavlink", "tcp:1.2.3.4:5"], ["MAVLink URL"]),
        (["--link-loss", "2"], ["loss", "2"]),
        (["--duration", "-1"], ["--duration"]),
    ],
)
def test_user_errors_are_one_line(args, words):
    proc = subprocess.run(
        [sys.executable, "-m", "flightstack.cli", "sitl", "--natnet", "127.0.0.1:0", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for w in words:
        assert w in lines[0]


def test_port_in_use_is_a_user_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        proc = subprocess.run(
            [sys.executable, "-m", "sitl", "--natnet", f"127.0.0.1:{port}"],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert proc.returncode == 2
    assert "NatNet" in proc.stderr and "Traceback" not in proc.stderr


def test_gcs_link_gets_telemetry_too():
    conn, gcs = client(), client(sysid=255, compid=190)
    proc = start(
        "--lockstep", "--duration", "0.5",
        "--mavlink", f"udpout:127.0.0.1:{client_port(conn)}",
        "--gcs", f"udpout:127.0.0.1:{client_port(gcs)}",
    )  # fmt: skip
    hb = wait_for(gcs, "HEARTBEAT", timeout=20)
    assert hb.get_srcSystem() == 1
    LockstepClient(conn).run(0.5, lambda t: ((0.0, 0.0, 0.0), HOVER))
    att = wait_for(gcs, "ATTITUDE", timeout=5)
    assert att.time_boot_ms <= 500
    proc.communicate(timeout=30)
    assert proc.returncode == 0
