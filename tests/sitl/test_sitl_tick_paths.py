"""The lockstep tick's two ways through the physics give the same world, logs and mocap.

A quiet tick (nothing link-delayed or injected falls inside it) steps the world once to
all its split points (``SitlServer._step_tick``, ``World.step_to``); otherwise the tick
steps from split to split. Both must give bit-identical truth, events and NatNet frames.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from sitl_harness import HOVER, VEHICLE, LockstepClient, client, client_port, running_sitl

import runlog
from planner.config import PoleConfig
from sitl.config import load_sitl_config
from sitl.server import SitlServer
from sitl.world import PhysicsConfig, World

M = mavutil.mavlink


# --------------------------------------------------------------------------- World.step_to


def _world() -> World:
    w = World(VEHICLE, PoleConfig(), PhysicsConfig(start_position=(0.0, 0.0, 0.4)))
    w.set_held(0, False)
    # tilt the pole and let the vehicle sink: the pole leaves it, then the pole and the vehicle
    # reach the ground within ~0.5 s, so the points below straddle events
    w.set_pole_attached(0, a=0.15, a_dot=1.5)
    w.command(0, (0.4, -0.3, 0.1), VEHICLE.accel_to_thrust(8.0))
    return w


@given(st.lists(st.integers(1, 40), min_size=1, max_size=25))
@settings(max_examples=30, deadline=None)
def test_step_to_equals_stepping_point_to_point(gaps):
    points = list(np.cumsum(gaps).tolist())
    a, b = _world(), _world()
    events_a, samples_a = a.step_to(points)
    events_b, samples_b, k = [], [], 0
    for p in points:
        events_b += b.step((p - k) / b.rate_hz)
        samples_b.append(b.sample())
        k = p
    assert samples_a == samples_b
    assert [(e.t, e.kind, e.text, e.truth) for e in events_a] == [
        (e.t, e.kind, e.text, e.truth) for e in events_b
    ]
    assert a.truth_messages() == b.truth_messages() == a.truth_messages(samples_a[-1])


def test_step_to_crosses_events():
    w = _world()
    events, samples = w.step_to(list(range(5, 801, 5)))
    kinds = {e.kind for e in events}
    assert {"pole_ground", "vehicle_ground"} <= kinds and kinds & {"release", "fell_off"}
    assert len(samples) == 160 and samples[-1].mode == "resting"


def test_step_to_refuses_bad_points():
    w = _world()
    for bad in ([], [0], [5, 5], [7, 3]):
        with pytest.raises(ValueError):
            w.step_to(bad)


# --------------------------------------------------------------------------- the server


INJECT = [{"kind": "pole_push", "t": 0.05, "value": 4.0}]  # the pole leaves, lands


def _script(t, c):
    ms = round(t * 1000)
    if ms == 100:
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    if ms == 1100:
        c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)


def _setpoint(t):
    return (0.2 * math.sin(7 * t), 0.3 * math.sin(5 * t), 0.0), HOVER + 0.05 * math.sin(3 * t)


def _fly(tmp_path, name, monkeypatch, split_always: bool, latency: float):
    calls = {"one_call": 0}
    real = SitlServer._step_tick

    def counted(self, k_end):
        calls["one_call"] += 1
        return real(self, k_end)

    monkeypatch.setattr(SitlServer, "_step_tick", counted)
    if split_always:
        monkeypatch.setattr(SitlServer, "_quiet_until", lambda self, t: False)
    # mocap at 300 Hz and truth at 250 Hz on 1 kHz physics: uneven split grids
    overrides = {
        "seed": 4,
        "clock": {"truth_hz": 250.0},
        "mocap": {
            "port": 0,
            "rate_hz": 300.0,
            "outlier_prob": 0.05,
            "drop_prob": 0.05,
            "latency": latency,
        },
    }
    conn = client()
    path = tmp_path / f"{name}.mcap"
    frames = []
    with running_sitl(
        [client_port(conn)], overrides, inject=INJECT, duration=3.0, log_path=path
    ) as srv:
        ns = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        ns.bind(("127.0.0.1", 0))
        ns.settimeout(0.1)
        ns.sendto(struct.pack("<HH", 0, 0), srv.natnet_address)  # NAT_CONNECT
        stop = threading.Event()

        def receive():
            while not stop.is_set():
                try:
                    frames.append(ns.recv(65536))
                except OSError:
                    pass

        th = threading.Thread(target=receive, daemon=True)
        th.start()
        time.sleep(0.3)
        LockstepClient(conn).run(3.0, _setpoint, _script)
        time.sleep(0.3)
        stop.set()
        th.join()
        ns.close()
    conn.close()
    records = list(runlog.read(path))
    truth = [r for r in records if r[0].startswith("/truth/")]
    events = [(r[1], r[2]["message"]) for r in records if r[0] == "/events"]
    natnet = [f for f in frames if struct.unpack_from("<H", f)[0] == 7]  # NAT_FRAMEOFDATA
    return truth, events, natnet, calls["one_call"]


@pytest.mark.slow
@pytest.mark.parametrize("latency", [0.03, 0.0])  # 0: captures due at once, not put off
def test_one_call_ticks_equal_split_ticks(tmp_path, monkeypatch, latency):
    truth_a, events_a, natnet_a, one_call_a = _fly(tmp_path, "a", monkeypatch, False, latency)
    monkeypatch.undo()
    truth_b, events_b, natnet_b, one_call_b = _fly(tmp_path, "b", monkeypatch, True, latency)
    assert one_call_a >= 290 and one_call_b == 0  # 300 ticks, a few with the injection
    texts = " ".join(text for _, text in events_a)
    assert "pole_ground" in texts and "OFFBOARD" in texts
    assert "release" in texts or "fell_off" in texts
    assert len(truth_a) > 3 * 250 * 2.9
    assert truth_a == truth_b
    assert events_a == events_b
    assert len(natnet_a) > 500 and natnet_a == natnet_b


@given(
    st.sampled_from([500.0, 1000.0, 1200.0, 2000.0]),
    st.sampled_from([50.0, 120.0, 200.0, 300.0, 333.0, 1000.0]),
    st.sampled_from([200.0, 250.0, 300.0, 500.0]),
    st.sampled_from([50.0, 100.0]),
)
@settings(max_examples=25, deadline=None)
def test_split_schedule_memo_equals_the_schedule_worked_out(rate, mocap, truth_hz, tick_hz):
    """The tick's split points and capture instants, taken from the memo of an earlier
    period (whole-number rates), are exactly those worked out from scratch, tick after
    tick, for uneven grids too (captures between substeps, truth on its own grid)."""
    overrides = {
        "physics": {"rate_hz": rate},
        "mocap": {"port": 0, "rate_hz": mocap},
        "clock": {"truth_hz": truth_hz, "tick_hz": tick_hz},
    }
    srv = SitlServer(
        load_sitl_config(None, overrides), VEHICLE, PoleConfig(),
        mavlink_urls=["udpout:127.0.0.1:9"],
    )  # fmt: skip
    try:
        model = srv.mocap.model
        memo_used = 0
        for tick in range(60):
            k_end = (tick + 1) * srv.substeps_per_tick
            memo_used += srv._split_period is not None
            points, captures = srv._split_points(k_end)
            assert (points, captures) == srv._split_points_of(srv._k, k_end, model.next_index)
            assert points[-1] == k_end and np.all(np.diff(points) > 0)
            taken = [tc for c in captures for tc in c]
            if taken:  # what _captures leaves: the next capture after the last taken
                model._k_next = model.index_after(taken[-1])
            srv._k = k_end
        assert memo_used == 60  # whole-number rates: the memo served every tick
    finally:
        srv.close()
