"""Each safety monitor: quiet on nominal input, a Violation naming it on a fault."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.config import SafetyConfig
from flightstack.estimation.estimator import Divergence
from flightstack.safety import (
    PILOT_MODES,
    EstimatorMonitor,
    GeofenceMonitor,
    LinkLossMonitor,
    MocapSilenceMonitor,
    ModeMonitor,
    Monitors,
    PoleLostMonitor,
    SaturationMonitor,
    TiltMonitor,
)
from planner.config import PoleConfig
from planner.models import rotation_from_vector

POLE = PoleConfig()


@settings(max_examples=100, deadline=None)
@given(p=st.tuples(*[st.floats(-20, 20)] * 3))
def test_geofence_flags_exactly_the_points_outside(p):
    m = GeofenceMonitor((-1, -2, 0), (3, 2, 5))
    inside = -1 <= p[0] <= 3 and -2 <= p[1] <= 2 and 0 <= p[2] <= 5
    v = m.check(1.0, p)
    assert (v is None) == inside
    if v is not None:
        assert v.monitor == "geofence" and "fence" in v.reason and v.t == 1.0
    assert m.check(1.0, [math.nan] * 3) is None


@settings(max_examples=100, deadline=None)
@given(phi=st.tuples(*[st.floats(-2.0, 2.0)] * 3))
def test_tilt_against_the_thrust_axis_angle(phi):
    R = rotation_from_vector(phi)
    tilt = math.acos(np.clip(R[2, 2], -1, 1))
    v = TiltMonitor(0.8).check(0.0, R)
    assert (v is not None) == (tilt > 0.8)


def _one_frame(m: PoleLostMonitor, *frame) -> str | None:
    """The verdict of one frame alone (confirm_s = 0: at once)."""
    m.reset()
    m.frame(0.0, *frame)
    v = m.check(0.0, "attached")
    return None if v is None else v.reason


def test_pole_lost_by_tilt_gap_height_and_mode():
    m = PoleLostMonitor(POLE, 0.0, low_m=0.15, gap_m=0.1)
    assert m.tilt_max == POLE.cup_tilt_limit  # 0 = the cup's own limit
    pv = np.array([0.0, 0.0, 2.0])
    n = np.array([math.sin(0.3), 0.0, math.cos(0.3)])
    assert _one_frame(m, n, pv + POLE.L * n, pv) is None
    tilted = np.array([math.sin(1.0), 0.0, math.cos(1.0)])
    assert "tilt" in _one_frame(m, tilted)
    assert "tip" in _one_frame(m, n, pv + POLE.L * n + [0.2, 0, 0], pv)
    low = pv + POLE.L * n - [0, 0, 0.09]
    # 9 cm low with the tip 9 cm off: the gap test (10 cm) passes, the height (15 cm) too
    assert _one_frame(m, n, low, pv) is None
    narrow = PoleLostMonitor(POLE, 0.0, low_m=0.05, gap_m=0.5)
    assert "above the vehicle" in _one_frame(narrow, n, low, pv)
    assert "free" in m.check(0.0, "free").reason
    assert _one_frame(m, [math.nan] * 3) is None


def test_pole_lost_needs_every_frame_for_confirm_s():
    """An outlier frame (or a few) is not a lost pole; a run of bad frames for confirm_s
    of capture time is, and a good frame in between starts the count again; a frame
    with nothing to judge neither breaks nor extends the run."""
    m = PoleLostMonitor(POLE, 0.0, low_m=0.15, gap_m=0.1, confirm_s=0.03)
    pv = np.array([0.0, 0.0, 2.0])
    n = np.array([0.0, 0.0, 1.0])
    good, off = pv + POLE.L * n, pv + POLE.L * n + [0.3, 0, 0]
    t = [k * 0.005 for k in range(40)]
    m.frame(t[0], n, off, pv)
    assert m.check(t[0], "attached") is None  # one outlier
    m.frame(t[1], n, good, pv)
    for k in range(2, 8):  # bad from t[2]: 25 ms at t[7], not yet
        m.frame(t[k], n, off, pv)
        assert m.check(t[k], "attached") is None
    m.frame(t[8], [math.nan] * 3)  # no pole body in this frame
    assert m.check(t[8], "attached") is None
    m.frame(t[9], n, off, pv)  # 35 ms of bad frames
    v = m.check(t[9], "attached")
    assert v is not None and "tip" in v.reason
    m.frame(t[10], n, good, pv)
    assert m.check(t[10], "attached") is None


def test_estimator_monitor_passes_the_reason_through():
    m = EstimatorMonitor()
    assert m.check(0.0, Divergence(False)) is None
    v = m.check(0.0, Divergence(True, "pole estimate reset"))
    assert v.monitor == "estimator divergence" and v.reason == "pole estimate reset"


@settings(max_examples=50, deadline=None)
@given(gaps=st.lists(st.floats(0.001, 0.2), min_size=1, max_size=50))
def test_mocap_silence_is_the_largest_gap(gaps):
    m = MocapSilenceMonitor(0.05)
    t = last = 0.0
    assert m.check(t) is None  # silence counts from the first check
    for g in gaps:
        t += g
        v = m.check(t)  # just before the frame arrives
        assert (v is not None) == (t - last > 0.05)
        m.frame(t)
        last = t


def test_link_loss_uses_the_newest_message():
    m = LinkLossMonitor(1.0)
    assert m.check(0.0, heartbeat_age=1.5, telemetry_age=0.02) is None  # one late heartbeat
    v = m.check(0.0, heartbeat_age=1.5, telemetry_age=1.2)
    assert v.monitor == "link loss" and "1.20 s" in v.reason
    assert m.check(0.0, heartbeat_age=math.inf) is not None


@settings(max_examples=50, deadline=None)
@given(pattern=st.lists(st.booleans(), min_size=1, max_size=200))
def test_saturation_trips_on_runs_longer_than_the_limit(pattern):
    dt, limit = 0.01, 0.1
    m = SaturationMonitor(limit)
    since = None
    for k, sat in enumerate(pattern):
        since = (since if since is not None else k * dt) if sat else None
        v = m.check(k * dt, sat)
        assert (v is not None) == (since is not None and k * dt - since > limit)
    m.reset()
    assert m.check(10.0, True) is None


def test_monitors_from_config():
    m = Monitors.from_config(SafetyConfig(), POLE, 1.0)
    assert m.link.timeout == 1.0 and m.mocap.max_gap == 0.05
    assert m.pole.tilt_max == POLE.cup_tilt_limit


def test_mocap_silence_restarts_after_a_stall_of_the_loop():
    m = MocapSilenceMonitor(0.05)
    m.frame(0.0)
    m.resume(0.2)  # the loop did not run from 0.0 to 0.2: no verdict over that time
    assert m.check(0.24) is None
    v = m.check(0.26)  # 60 ms of looking without a frame is silence again
    assert v is not None and "60 ms" in v.reason
    m.frame(0.27)
    m.resume(0.1)  # a resume never moves the window back
    assert m.check(0.31) is None and m.check(0.33) is not None


MODES = sorted(PILOT_MODES | {"OFFBOARD", "AUTO.LOITER", "AUTO.LAND", "AUTO.RTL"})


@settings(max_examples=60, deadline=None)
@given(
    before=st.lists(st.tuples(st.sampled_from(MODES), st.booleans()), max_size=4),
    after=st.tuples(st.sampled_from(MODES), st.booleans()),
)
def test_mode_monitor_judges_only_heartbeats_after_the_confirmation(before, after):
    """Heartbeats between our switch and its confirmation may be older than the switch
    (PX4 sends one a second; a late one shows the mode before): they never count as a
    takeover. After OFFBOARD is confirmed, every other report does, each as what it is."""
    m = ModeMonitor(confirm_s=3.0)
    assert m.check(0.0, "MANUAL", False, 0.0) is None  # nothing expected yet
    m.expect(1.0, "OFFBOARD")
    t = 1.0
    for mode, armed in before:
        if mode == "OFFBOARD" and armed:
            continue  # that one would confirm (below)
        t += 0.5
        assert m.check(t, mode, armed, t) is None or t - 1.0 > 3.0
    assert m.check(1.9, "OFFBOARD", True, 0.5) is None and not m.confirmed  # sent before
    assert m.check(2.0, "OFFBOARD", True, 2.0) is None and m.confirmed
    mode, armed = after
    v = m.check(2.5, mode, armed, 2.5)
    if armed and mode == "OFFBOARD":
        assert v is None
        return
    assert v is not None and v.monitor == "mode" and v.t == 2.5
    # hands off exactly when a pilot (or the kill switch) has the vehicle
    assert v.hands_off == ((not armed) or mode in PILOT_MODES)
    assert ("disarmed" in v.reason) if not armed else (mode in v.reason)


def test_mode_monitor_flags_a_switch_the_vehicle_never_confirms():
    m = ModeMonitor(confirm_s=3.0)
    m.expect(10.0, "OFFBOARD")
    assert m.check(12.9, "AUTO.LOITER", True, 12.5) is None  # not yet: heartbeats may be late
    v = m.check(13.1, "AUTO.LOITER", True, 13.0)
    assert v is not None and not v.hands_off
    assert "acknowledged OFFBOARD but reports AUTO.LOITER 3.1 s later" in v.reason
    # a pilot's mode is the pilot's vehicle, whether we ever saw OFFBOARD or not
    v = m.check(13.1, "POSCTL", True, 13.0)
    assert v.hands_off and v.reason.endswith("reports POSCTL 3.1 s later: hands off")
    assert m.check(13.1, "OFFBOARD", False, 13.0).hands_off  # disarmed
    m.expect(20.0, "AUTO.LAND")  # a new expectation starts over
    assert m.check(20.5, "OFFBOARD", True, 20.4) is None and not m.confirmed
