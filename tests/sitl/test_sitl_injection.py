"""Fault injections end to end: each acts on the world, the link or the mocap, and is logged."""

from __future__ import annotations

import math

import pytest
from pymavlink import mavutil
from sitl_harness import HOVER, LockstepClient, client, client_port, running_sitl

import runlog

M = mavutil.mavlink
pytestmark = pytest.mark.slow
T_OFF = 1.2  # OFFBOARD entry; injection times count from here


def script(t, c):
    if math.isclose(t, 0.10):
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    if math.isclose(t, T_OFF):
        c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)


def hover(_t):
    return (0.0, 0.0, 0.0), HOVER


def fly(tmp_path, inject, until, name="run"):
    conn = client()
    path = tmp_path / f"{name}.mcap"
    with running_sitl([client_port(conn)], inject=inject, duration=until, log_path=path) as srv:
        LockstepClient(conn).run(until, hover, script)
        summary = srv.summary()
    records = list(runlog.read(path))
    events = [(t / 1e9, d["message"]) for topic, t, d in records if topic == "/events"]
    return summary, records, events


def z_at(records, t_s):
    return next(
        d["p"][2] for topic, t, d in records if topic == "/truth/vehicle" and t >= t_s * 1e9
    )


def test_link_loss_triggers_the_failsafe(tmp_path):
    inject = [{"kind": "link_loss", "t": 0.5, "dur": 1.5}]
    summary, _, events = fly(tmp_path, inject, T_OFF + 2.5)
    texts = [e for _, e in events]
    t_start = next(t for t, e in events if "injection link_loss" in e)
    t_fail = next(t for t, e in events if "failsafe" in e)
    t_end = next(t for t, e in events if "link_loss ended" in e)
    assert t_start == pytest.approx(T_OFF + 0.5, abs=0.006)  # the request acts at its tick
    assert t_fail == pytest.approx(t_start + 1.0, abs=0.02)  # COM_OF_LOSS_T after the last one
    assert t_end == pytest.approx(t_start + 1.5, abs=0.006)
    # ODOMETRY (the position source) is cut with the link: no position, so it lands
    assert any("AUTO.LAND (no position" in e for e in texts)
    up = summary["vehicles"][0]["links"]["offboard1"]["up"]
    assert up["forced_loss"] >= 145  # 1.5 s of 100 Hz setpoints
    assert summary["vehicles"][0]["mode"] == "AUTO.LAND"  # no way back to OFFBOARD by itself
    assert summary["lockstep_timeouts"] == 0  # dropped setpoints still count for lockstep


def test_thrust_loss_sinks_and_mocap_silence_counts(tmp_path):
    inject = [
        {"kind": "thrust_loss", "t": 0.3, "dur": 0.4, "value": 0.7},
        {"kind": "mocap_silence", "t": 0.3, "dur": 0.5},
        {"kind": "mocap_offset", "t": 0.3, "dur": 0.2, "value": 0.25},
    ]
    summary, records, events = fly(tmp_path, inject, T_OFF + 1.2)
    t0 = T_OFF
    dz = z_at(records, t0 + 0.7) - z_at(records, t0 + 0.3)
    # 30 % less thrust for 0.4 s under open-loop hover thrust: ~0.5 * 0.3 g * 0.4^2 = 0.24 m
    assert -0.35 < dz < -0.12
    assert summary["natnet"]["frames_silenced"] == pytest.approx(100, abs=1)  # 0.5 s at 200 Hz
    kinds = " ".join(e for _, e in events)
    for k in ("thrust_loss value 0.7", "mocap_silence", "mocap_offset value 0.25"):
        assert k in kinds
    assert kinds.count("ended") == 3


def test_pole_push_tilts_the_pole(tmp_path):
    _, calm, _ = fly(tmp_path, [], T_OFF + 0.6, "calm")
    _, pushed, events = fly(tmp_path, [{"kind": "pole_push", "t": 0.2, "value": 0.5}], T_OFF + 0.6)
    assert any("injection pole_push value 0.5" in e for _, e in events)

    def tilt_x(records):
        return [d["n"][0] for topic, t, d in records if topic == "/truth/pole" and t >= 1.6e9]

    assert max(abs(x) for x in tilt_x(calm)) < 1e-3
    assert tilt_x(pushed)[0] > 0.01  # +omega_y tips the pole toward +x


def test_a_pilot_takeover_ignores_the_offboard_stream_then_lands(tmp_path):
    """The RC switch to POSCTL wins over a streaming client; after DUR the pilot lands."""
    inject = [{"kind": "pilot_takeover", "t": 0.3, "dur": 0.5}]

    def climb_after_takeover(t):  # full thrust: flown only if OFFBOARD still ruled
        return ((0.0, 0.0, 0.0), 1.0 if t > T_OFF + 0.3 else HOVER)

    conn = client()
    path = tmp_path / "takeover.mcap"
    with running_sitl([client_port(conn)], inject=inject, duration=T_OFF + 1.6, log_path=path):
        c = LockstepClient(conn)
        c.run(T_OFF + 1.6, climb_after_takeover, script, keep=("HEARTBEAT",))
    records = list(runlog.read(path))
    events = [(t / 1e9, d["message"]) for topic, t, d in records if topic == "/events"]
    t_switch = next(t for t, e in events if "OFFBOARD -> POSCTL (pilot's RC switch)" in e)
    t_land = next(t for t, e in events if "POSCTL -> AUTO.LAND (pilot's RC switch)" in e)
    assert t_switch == pytest.approx(T_OFF + 0.3, abs=0.006)
    assert t_land == pytest.approx(t_switch + 0.5, abs=0.006)
    # the hold flew, not the client's full thrust (which climbs ~2 m in 0.5 s)
    assert abs(z_at(records, t_land) - z_at(records, t_switch)) < 0.05
    assert z_at(records, T_OFF + 1.6) < z_at(records, t_land) - 0.1  # descending
    modes = [(m.custom_mode >> 16) & 0xFF for m in c.received if m.get_type() == "HEARTBEAT"]
    assert 3 in modes and modes[-1] == 4  # POSCTL reported, then AUTO (LAND)


def test_the_kill_switch_disarms_in_the_air(tmp_path):
    summary, records, events = fly(tmp_path, [{"kind": "kill", "t": 0.3}], T_OFF + 0.8)
    t_kill = next(t for t, e in events if "disarmed by the kill switch" in e)
    assert t_kill == pytest.approx(T_OFF + 0.3, abs=0.006)
    assert summary["vehicles"][0]["armed"] is False
    fall = z_at(records, t_kill) - z_at(records, t_kill + 0.4)
    assert fall == pytest.approx(0.5 * 9.81 * 0.4**2, rel=0.15)  # motors off: free fall
