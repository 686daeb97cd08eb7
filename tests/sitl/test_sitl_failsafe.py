"""Offboard loss: no setpoints for COM_OF_LOSS_T -> the vehicle leaves OFFBOARD, holds or lands."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink import mavutil
from sitl_harness import HOVER, LockstepClient, client, client_port, running_sitl

from sitl.autopilot import custom_mode
from sitl.config import load_sitl_config

M = mavutil.mavlink
pytestmark = pytest.mark.slow
T_STOP = 2.0  # setpoints stop here
FAST_TIMEOUT = {"clock": {"lockstep_timeout_s": 0.002}}  # no setpoints: run on quickly


def script(t, c):
    if math.isclose(t, 0.10):
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    if math.isclose(t, 1.20):
        c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)


def script_with_vision(t, c):
    """As a mocap bridge does: ODOMETRY at 50 Hz, on even after the setpoints stop."""
    script(t, c)
    if round(t * 100) % 2 == 0:
        nan3 = [math.nan] * 3
        c.conn.mav.odometry_send(
            round(t * 1e6), M.MAV_FRAME_LOCAL_FRD, M.MAV_FRAME_BODY_FRD, 0.0, 0.0, -2.0,
            [1, 0, 0, 0], *nan3, *nan3, [math.nan] + [0.0] * 20, [math.nan] + [0.0] * 20,
        )  # fmt: skip


def setpoint(t):
    if t >= T_STOP:
        return None
    # a short nose-up pulse, so the hold has some motion to stop
    q = 0.6 if 1.5 <= t < 1.6 else (-0.6 if 1.6 <= t < 1.7 else 0.0)
    return (0.0, q, 0.0), HOVER


def run(overrides, until, script=script):
    conn = client()
    with running_sitl([client_port(conn)], {**FAST_TIMEOUT, **overrides}) as srv:
        c = LockstepClient(conn)
        c.run(until, setpoint, script, keep=("HEARTBEAT", "LOCAL_POSITION_NED", "SYSTEM_TIME"))
        return c, srv


def timeline(c):
    """(sim time, message) pairs: a tick's messages precede its marker, so each gets the next."""
    out, pending = [], []
    for m in c.received:
        if m.get_type() == "SYSTEM_TIME":
            out += [(m.time_boot_ms / 1000, p) for p in pending]
            pending = []
        else:
            pending.append(m)
    return out


def test_offboard_loss_holds_position():
    c, srv = run({}, 6.0, script_with_vision)
    tl = timeline(c)
    modes = [(t, m.custom_mode) for t, m in tl if m.get_type() == "HEARTBEAT"]
    t_hold = next(t for t, cm in modes if cm == custom_mode(4, 3))
    assert all(cm == custom_mode(6, 0) for t, cm in modes if 1.3 <= t < T_STOP + 1.0)
    assert T_STOP + 1.0 - 0.02 <= t_hold <= T_STOP + 1.0 + 0.05
    pos = [(t, np.array([m.x, m.y, m.z])) for t, m in tl if m.get_type() == "LOCAL_POSITION_NED"]
    p_hold = next(p for t, p in pos if t >= t_hold)
    late = [p for t, p in pos if t >= 5.0]
    assert late, "no telemetry after the failsafe"
    for p in late:  # holds where it was when the failsafe hit (NED)
        assert np.linalg.norm(p - p_hold) < 0.3
    v = [m for t, m in tl if m.get_type() == "LOCAL_POSITION_NED" and t >= 5.5]
    assert all(math.hypot(m.vx, m.vy, m.vz) < 0.2 for m in v)
    assert srv.vehicles[0].ap.armed
    assert srv.waiter.timeouts > 50  # the sim ran on without setpoints


def test_offboard_loss_without_vision_lands():
    """No external vision = no position: the hold the failsafe wants becomes a landing."""
    c, srv = run({}, T_STOP + 1.5)
    tl = timeline(c)
    modes = [m.custom_mode for t, m in tl if m.get_type() == "HEARTBEAT"]
    assert custom_mode(4, 6) in modes and custom_mode(4, 3) not in modes
    assert srv.vehicles[0].ap.mode_name == "AUTO.LAND"


def test_offboard_loss_lands_and_disarms():
    z0 = load_sitl_config(None).physics.start_position[2]
    until = T_STOP + 1.0 + z0 / 0.6 + 2.5  # descent at land_speed, then auto-disarm after 1 s
    c, srv = run({"autopilot": {"offboard_loss_action": "land", "land_speed": 0.6}}, until)
    tl = timeline(c)
    modes = [(t, m.custom_mode, m.base_mode) for t, m in tl if m.get_type() == "HEARTBEAT"]
    t_land = next(t for t, cm, _ in modes if cm == custom_mode(4, 6))
    assert T_STOP + 1.0 - 0.02 <= t_land <= T_STOP + 1.0 + 0.05
    pos = [(t, m) for t, m in tl if m.get_type() == "LOCAL_POSITION_NED"]
    descending = [m.vz for t, m in pos if t_land + 0.8 < t < t_land + 1.2]
    assert descending and all(vz > 0.3 for vz in descending)  # NED: down is positive
    assert abs(pos[-1][1].z) < 0.05  # on the ground (z = 0)
    final = modes[-1]
    assert not final[2] & M.MAV_MODE_FLAG_SAFETY_ARMED  # auto-disarmed after landing
    assert not srv.vehicles[0].ap.armed
