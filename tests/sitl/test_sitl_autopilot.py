"""The commander and its internal position controller, against the real world physics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav

from planner import frames
from planner.config import PoleConfig, VehicleConfig
from sitl.autopilot import (
    MAIN_AUTO,
    MAIN_OFFBOARD,
    SUB_AUTO_LAND,
    SUB_AUTO_LOITER,
    Autopilot,
    _clip,
    cross,
)
from sitl.config import AutopilotConfig, load_sitl_config
from sitl.params import default_params, encode_int
from sitl.world import World

VEH = VehicleConfig()
PHYS = load_sitl_config(None, {"physics": {"start": "ground"}}).physics
WORLD = World(VEH, PoleConfig(), PHYS, 1, 0)


def autopilot(cfg: AutopilotConfig | None = None, held: bool = False) -> Autopilot:
    cfg = cfg or AutopilotConfig()
    params = default_params(
        sysid=1,
        com_of_loss_t=cfg.com_of_loss_t,
        loss_action=cfg.offboard_loss_action,
        hover_thrust=VEH.hover_thrust,
    )
    return Autopilot(1, cfg, VEH, params, held=held)


def fly(ap: Autopilot, seconds: float, t0: float = 0.0, dt: float = 0.01) -> list:
    WORLD.set_armed(0, ap.armed)
    out = []
    for k in range(round(seconds / dt)):
        t = t0 + k * dt
        cmd = ap.update(t, WORLD.vehicle(0))
        WORLD.set_armed(0, ap.armed)
        WORLD.command(0, cmd.rates_flu, cmd.thrust)
        WORLD.step(dt)
        out.append(WORLD.vehicle(0))
    return out


def test_offboard_needs_a_stream_and_times_out():
    ap = autopilot()
    assert ap.request_mode(0.0, MAIN_OFFBOARD, 0) == mav.MAV_RESULT_DENIED
    for k in range(50):  # 0.5 s of setpoints: not yet
        ap.on_setpoint(k * 0.01, np.zeros(3), 0.5)
    assert ap.request_mode(0.5, MAIN_OFFBOARD, 0) == mav.MAV_RESULT_DENIED
    for k in range(50, 100):
        ap.on_setpoint(k * 0.01, np.zeros(3), 0.5)
    assert ap.request_mode(0.99, MAIN_OFFBOARD, 0) == mav.MAV_RESULT_ACCEPTED
    ap.on_vision(1.9, "ODOMETRY")  # a position: the failsafe can hold
    truth = WORLD.vehicle(0)
    ap.update(1.0, truth)
    assert ap.mode_name == "OFFBOARD"
    ap.update(0.99 + 0.99, truth)  # within COM_OF_LOSS_T of the last setpoint
    assert ap.mode_name == "OFFBOARD"
    ap.update(0.99 + 1.01, truth)
    assert ap.mode == (MAIN_AUTO, SUB_AUTO_LOITER) and ap.in_failsafe
    kinds = [e.kind for e in ap.drain_events()]
    assert kinds.count("failsafe") == 1 and "mode" in kinds


def test_failsafe_hold_without_vision_lands():
    ap = autopilot()
    for k in range(100):
        ap.on_setpoint(k * 0.01, np.zeros(3), 0.5)
    assert ap.request_mode(0.99, MAIN_OFFBOARD, 0) == mav.MAV_RESULT_ACCEPTED
    ap.update(2.5, WORLD.vehicle(0))
    assert ap.mode == (MAIN_AUTO, SUB_AUTO_LAND)
    assert any("no position" in e.text for e in ap.drain_events())
    relaxed = autopilot(AutopilotConfig(hold_needs_vision=False))
    for k in range(100):
        relaxed.on_setpoint(k * 0.01, np.zeros(3), 0.5)
    relaxed.request_mode(0.99, MAIN_OFFBOARD, 0)
    relaxed.update(2.5, WORLD.vehicle(0))
    assert relaxed.mode == (MAIN_AUTO, SUB_AUTO_LOITER)


def test_com_of_loss_t_and_action_are_live_parameters():
    ap = autopilot()
    ap.params.set("COM_OF_LOSS_T", 0.3, mav.MAV_PARAM_TYPE_REAL32)
    ap.params.set("COM_OBL_ACT", encode_int(0), mav.MAV_PARAM_TYPE_INT32)
    for k in range(120):
        ap.on_setpoint(k * 0.01, np.zeros(3), 0.5)
    assert ap.request_mode(1.19, MAIN_OFFBOARD, 0) == mav.MAV_RESULT_ACCEPTED
    truth = WORLD.vehicle(0)
    ap.update(1.19 + 0.29, truth)
    assert ap.mode_name == "OFFBOARD"
    ap.update(1.19 + 0.31, truth)
    assert ap.mode == (MAIN_AUTO, SUB_AUTO_LAND)


def test_disarm_in_the_air_needs_force():
    ap = autopilot()
    ap.request_arm(0.0, True, False, on_ground=True)
    assert ap.request_arm(1.0, False, False, on_ground=False) == mav.MAV_RESULT_DENIED
    assert ap.armed
    assert ap.request_arm(1.0, False, True, on_ground=False) == mav.MAV_RESULT_ACCEPTED
    assert not ap.armed


def test_hover_start_is_released_only_armed_in_offboard_with_setpoints():
    ap = autopilot(held=True)
    truth = WORLD.vehicle(0)
    for k in range(110):
        ap.on_setpoint(k * 0.01, np.zeros(3), 0.5)
        ap.update(k * 0.01, truth)
    assert ap.held  # not armed
    ap.request_mode(1.1, MAIN_OFFBOARD, 0)
    ap.update(1.1, truth)
    assert ap.held  # in OFFBOARD but not armed
    ap.request_arm(1.1, True, False, on_ground=False)
    ap.update(1.11, truth)
    assert not ap.held


@settings(max_examples=8, deadline=None)
@given(
    v=st.tuples(*[st.floats(-1.5, 1.5)] * 3),
    tilt=st.floats(0.0, 0.4),
    heading=st.floats(-math.pi, math.pi),
    yaw=st.floats(-1.0, 1.0),
)
def test_hold_stops_and_returns_to_where_it_was(v, tilt, heading, yaw):
    """AUTO.LOITER from a moving, tilted state: the position where hold began is regained."""
    p0 = np.array([0.0, 0.0, 3.0])
    axis = [math.cos(heading), math.sin(heading), 0.0]
    q = frames.quat_multiply(
        frames.quat_from_axis_angle([0, 0, 1], yaw), frames.quat_from_axis_angle(axis, tilt)
    )
    WORLD.set_vehicle_state(0, p0, v, q)
    ap = autopilot()
    ap.request_arm(0.0, True, False, on_ground=False)
    assert ap.request_mode(0.0, MAIN_AUTO, SUB_AUTO_LOITER, WORLD.vehicle(0)) == 0
    traj = fly(ap, 6.0)
    end = traj[-1]
    assert np.linalg.norm(end.p - p0) < 0.1
    assert np.linalg.norm(end.v) < 0.1
    _, _, yaw_end = frames.euler_zyx_from_rotmat(frames.quat_to_rotmat(end.q))
    assert abs(yaw_end - yaw) < 0.1  # holds its heading
    assert all(not tr.on_ground for tr in traj)


def test_land_descends_at_land_speed_and_disarms():
    WORLD.set_vehicle_state(0, [0.5, -0.5, 1.5])
    cfg = AutopilotConfig()
    ap = autopilot(cfg)
    ap.request_arm(0.0, True, False, on_ground=False)
    ap.request_mode(0.0, MAIN_AUTO, SUB_AUTO_LAND, WORLD.vehicle(0))
    traj = fly(ap, 5.0)
    mid = [tr.v[2] for tr in traj if 0.6 < tr.p[2] < 1.0]
    assert mid and np.allclose(mid, -cfg.land_speed, atol=0.1)
    assert traj[-1].on_ground
    assert np.linalg.norm(traj[-1].p[:2] - [0.5, -0.5]) < 0.1
    assert not ap.armed  # auto-disarm after auto_disarm_s on the ground


@pytest.mark.parametrize("mismatch", [0.9, 1.1])
def test_hold_absorbs_a_thrust_mismatch(mismatch):
    phys = load_sitl_config(None, {"physics": {"start": "ground", "thrust_mismatch": mismatch}})
    world = World(VEH, PoleConfig(), phys.physics, 1, 0)
    world.set_vehicle_state(0, [0.0, 0.0, 2.0])
    ap = autopilot()
    ap.request_arm(0.0, True, False, on_ground=False)
    ap.request_mode(0.0, MAIN_AUTO, SUB_AUTO_LOITER, world.vehicle(0))
    world.set_armed(0, True)
    for k in range(800):
        cmd = ap.update(k * 0.01, world.vehicle(0))
        world.command(0, cmd.rates_flu, cmd.thrust)
        world.step(0.01)
    assert abs(world.vehicle(0).p[2] - 2.0) < 0.05  # the height integral took it out


@pytest.mark.parametrize("mismatch", [0.85, 1.3])
def test_land_lands_with_a_thrust_mismatch(mismatch):
    """A P-only descent-rate loop would stop short (at 1.3 the vehicle would even climb);
    the descent-rate integral brings it down at land speed and it disarms."""
    phys = load_sitl_config(None, {"physics": {"start": "ground", "thrust_mismatch": mismatch}})
    world = World(VEH, PoleConfig(), phys.physics, 1, 0)
    world.set_vehicle_state(0, [0.0, 0.0, 2.0])
    cfg = AutopilotConfig()
    ap = autopilot(cfg)
    ap.request_arm(0.0, True, False, on_ground=False)
    ap.request_mode(0.0, MAIN_AUTO, SUB_AUTO_LAND, world.vehicle(0))
    world.set_armed(0, True)
    vz, landed_at = [], None
    for k in range(1500):
        tr = world.vehicle(0)
        cmd = ap.update(k * 0.01, tr)
        world.set_armed(0, ap.armed)
        world.command(0, cmd.rates_flu, cmd.thrust)
        world.step(0.01)
        if 0.3 < tr.p[2] < 0.8:
            vz.append(tr.v[2])
        if landed_at is None and world.vehicle(0).on_ground:
            landed_at = k * 0.01
    assert landed_at is not None and landed_at < 2.0 / cfg.land_speed + 3.0
    assert vz and abs(np.mean(vz) + cfg.land_speed) < 0.15  # the integral took it out
    assert not ap.armed
    assert ap.thrust_scale == pytest.approx(mismatch, abs=0.05)


def test_land_without_thrust_estimate_or_integral_stalls_with_too_much_thrust():
    """The reason for ``hte_tau_s`` and ``land_ki``: without either, 30 % too much thrust
    keeps the vehicle up."""
    phys = load_sitl_config(None, {"physics": {"start": "ground", "thrust_mismatch": 1.3}})
    world = World(VEH, PoleConfig(), phys.physics, 1, 0)
    world.set_vehicle_state(0, [0.0, 0.0, 2.0])
    ap = autopilot(AutopilotConfig(land_ki=0.0, hte_tau_s=0.0))
    ap.request_arm(0.0, True, False, on_ground=False)
    ap.request_mode(0.0, MAIN_AUTO, SUB_AUTO_LAND, world.vehicle(0))
    world.set_armed(0, True)
    for k in range(1000):
        cmd = ap.update(k * 0.01, world.vehicle(0))
        world.command(0, cmd.rates_flu, cmd.thrust)
        world.step(0.01)
    assert world.vehicle(0).p[2] > 1.9 and ap.armed


_f = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)


@given(st.lists(_f, min_size=3, max_size=3), st.lists(_f, min_size=3, max_size=3))
@settings(max_examples=300, deadline=None)
def test_cross_is_numpy_cross_bit_for_bit(a, b):
    a, b = np.array(a), np.array(b)
    assert np.array_equal(cross(a, b), np.cross(a, b))


@given(st.floats(allow_nan=True), _f, _f)
@settings(max_examples=300, deadline=None)
def test_clip_is_numpy_clip(x, lo, hi):
    lo, hi = min(lo, hi), max(lo, hi)
    ours, ref = _clip(x, lo, hi), float(np.clip(x, lo, hi))
    assert ours == ref or (math.isnan(ours) and math.isnan(ref))


def test_the_battery_drains_with_the_thrust_while_armed():
    """battery_hover_min of hover empties it; 1.5x the hover thrust, 1.5x as fast;
    disarmed, nothing. SYS_STATUS's voltage follows the charge."""
    cfg = AutopilotConfig(battery_start_pct=80.0, battery_hover_min=10.0, battery_cells=4)
    ap = autopilot(cfg)
    truth = WORLD.vehicle(0)
    for k in range(600):  # 6 s disarmed
        ap.update(k * 0.01, truth)
    assert ap.battery_pct == 80.0
    ap.request_arm(6.0, True, False, True)
    hover = VEH.hover_thrust
    for k in range(101):  # 1 s of setpoints, then OFFBOARD
        ap.on_setpoint(6.0 + k * 0.01, np.zeros(3), hover)
    assert ap.request_mode(7.0, MAIN_OFFBOARD, 0) == mav.MAV_RESULT_ACCEPTED
    ap.update(7.0, truth)
    start = ap.battery_pct
    for k in range(1, 6001):  # 60 s at hover thrust: a tenth of 10 min
        t = 7.0 + k * 0.01
        ap.on_setpoint(t, np.zeros(3), hover)
        ap.update(t, truth)
    assert start - ap.battery_pct == pytest.approx(10.0, rel=1e-6)
    mid = ap.battery_pct
    for k in range(1, 4001):  # 40 s at 1.5x the hover thrust: another tenth
        t = 67.0 + k * 0.01
        ap.on_setpoint(t, np.zeros(3), 1.5 * hover)
        ap.update(t, truth)
    assert mid - ap.battery_pct == pytest.approx(10.0, rel=1e-6)
    assert ap.battery_mv == round(4000 * (3.5 + 0.7 * ap.battery_pct / 100))
