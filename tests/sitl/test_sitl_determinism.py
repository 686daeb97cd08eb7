"""Lockstep determinism: same seed + same client traffic -> identical truth logs (faults on)."""

from __future__ import annotations

import math

import pytest
from pymavlink import mavutil
from sitl_harness import HOVER, LockstepClient, client, client_port, running_sitl

import runlog

M = mavutil.mavlink
pytestmark = pytest.mark.slow

FAULTS = {"loss": 0.05, "delay_s": 0.004, "jitter_s": 0.003, "duplicate": 0.03, "corrupt": 0.02}
INJECT = [
    {"kind": "pole_push", "t": 0.3, "value": 0.4},
    {"kind": "thrust_loss", "t": 0.6, "dur": 0.2, "value": 0.8},
    {"kind": "link_loss", "t": 0.9, "dur": 0.1},
]


def script(t, c):
    ms = round(t * 1000)
    if 100 <= ms <= 500 and ms % 100 == 0:  # repeated: the lossy link drops some
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    if 1200 <= ms <= 1600 and ms % 100 == 0:
        c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)


def setpoint(t):
    return (0.3 * math.sin(7 * t), 0.8 * math.sin(5 * t), 0.0), HOVER + 0.05 * math.sin(3 * t)


def fly(tmp_path, name, seed, writer="thread"):
    conn = client()
    path = tmp_path / f"{name}.mcap"
    overrides = {
        "seed": seed,
        "links": {"offboard": {"up": FAULTS, "down": FAULTS}},
        "log": {"writer": writer},
    }
    with running_sitl(
        [client_port(conn)], overrides, inject=INJECT, duration=2.5, log_path=path
    ) as srv:
        LockstepClient(conn).run(2.5, setpoint, script)
        links = srv.summary()["vehicles"][0]["links"]["offboard1"]
    records = [(topic, t, data) for topic, t, data in runlog.read(path)]
    return records, links


def truth(records):
    return [r for r in records if r[0].startswith("/truth/")]


def test_same_seed_same_truth(tmp_path):
    a, links = fly(tmp_path, "a", seed=7)
    b, _ = fly(tmp_path, "b", seed=7)
    assert links["up"]["lost"] > 0 and links["up"]["duplicated"] > 0
    assert links["endpoint"]["bad_crc"] > 0  # corrupted datagrams reached the parser
    ta, tb = truth(a), truth(b)
    assert len(ta) > 3 * 200 * 2  # three topics at 200 Hz for > 2 s
    assert ta == tb
    events = lambda recs: [d["message"] for topic, _, d in recs if topic == "/events"]  # noqa: E731
    assert events(a) == events(b)
    texts = " ".join(events(a))
    for kind in ("pole_push", "thrust_loss", "link_loss", "OFFBOARD"):
        assert kind in texts
    c, _ = fly(tmp_path, "c", seed=8)  # other faults hit other setpoints
    assert truth(c) != ta


def test_a_writer_process_writes_the_same_truth_log(tmp_path):
    # [log] writer = "process": the records made in another process, the same file content
    a, _ = fly(tmp_path, "thread", seed=7)
    b, _ = fly(tmp_path, "process", seed=7, writer="process")
    assert len(truth(a)) > 3 * 200 * 2
    # every topic: truth, telemetry, events (events go to the file before the queued
    # records, whenever the writer drains: the interleaving of topics is the writer's)
    by_topic = lambda recs: sorted(recs, key=lambda r: r[0])  # noqa: E731  (stable)
    assert by_topic(a) == by_topic(b)
    reader = runlog.LogReader(tmp_path / "process.mcap")
    assert len(list(reader)) == len(b) and reader.complete  # footer reached


def test_uplink_delay_shifts_the_response_in_sim_time(tmp_path):
    """A 50 ms up-link delay (sim time) moves the vehicle's response 50 ms later, exactly."""

    def pulse(t):
        return (0.0, 0.6 if 1.5 <= t < 1.6 else 0.0, 0.0), HOVER

    def onset(delay):
        conn = client()
        path = tmp_path / f"d{delay}.mcap"
        faults = {"links": {"offboard": {"up": {"delay_s": delay}}}}
        with running_sitl([client_port(conn)], faults, duration=2.0, log_path=path):
            LockstepClient(conn).run(2.0, pulse, script)
        for topic, t, d in runlog.read(path):
            if topic == "/truth/vehicle" and abs(d["omega"][1]) > 0.05:
                return t / 1e9
        raise AssertionError("no response")

    base, late = onset(0.0), onset(0.05)
    assert late - base == pytest.approx(0.05, abs=0.0051)  # resolved to a 5 ms segment
