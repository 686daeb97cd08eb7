"""Pole flight after release: ballistic limits, drag, tip crossing, landing."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from planner.config import PoleConfig, load_planner_configs
from planner.errors import PlannerError
from planner.flight import plan_release_state, predict_flight, release_state, tip_point
from planner.models import G, pole_free_energy, pole_free_flight
from planner.throw import plan_throw

POLE = PoleConfig()


def ballistic(s0, t):
    """Exact drag-free motion: parabola for the centre, n turning about constant Omega."""
    p = s0[0:3] + s0[3:6] * t + 0.5 * np.array([0.0, 0.0, -G]) * t**2
    om = s0[9:12]
    w = np.linalg.norm(om)
    n0 = s0[6:9]
    if w == 0:
        return p, n0
    k = om / w
    n = (
        n0 * np.cos(w * t)
        + np.cross(k, n0) * np.sin(w * t)
        + k * np.dot(k, n0) * (1 - np.cos(w * t))
    )
    return p, n


@st.composite
def throws(draw):
    """Release states like the seed's: centre 1..3 m high, moving up, pole tilting."""
    x, z = draw(st.floats(-1, 1)), draw(st.floats(1.0, 3.0))
    vx, vz = draw(st.floats(-2, 2)), draw(st.floats(1.0, 6.0))
    alpha, alpha_dot = draw(st.floats(-0.8, 0.8)), draw(st.floats(-4, 4))
    return release_state(x, z, vx, vz, alpha, alpha_dot, POLE.L)


@settings(max_examples=25, deadline=None)
@given(throws())
def test_no_drag_apex_matches_the_ballistic_formula(s0):
    f = predict_flight(s0, POLE, drag=False)
    vz = max(s0[5], 0.0)  # the centre may already descend (pole turning fast)
    assert f.apex_time == pytest.approx(vz / G, abs=1e-9)
    np.testing.assert_allclose(
        f.apex_position, [s0[0] + s0[3] * vz / G, 0.0, s0[2] + vz**2 / (2 * G)], atol=1e-8
    )


@settings(max_examples=15, deadline=None)
@given(throws(), st.floats(0.3, 3.5))  # catch heights below and above the release
def test_no_drag_tip_crossing_and_landing_match_the_exact_motion(s0, h):
    f = predict_flight(s0, POLE, tip_height=h, drag=False)
    L = POLE.L

    def lowest(t, level):
        p, n = ballistic(s0, t)
        return p[2] - L * abs(n[2]) - level

    t_land = brentq(lambda t: lowest(t, 0.0), f.apex_time, 10.0, xtol=1e-13)
    assert f.landing_time == pytest.approx(t_land, abs=1e-7)
    assert f.landing_position[2] == pytest.approx(0.0, abs=1e-8)
    # the first downward crossing of h after the apex (the pole coming down), also
    # by a tip that starts below h and rises through it first
    ts = np.linspace(f.apex_time, t_land, 4001)
    g = np.array([lowest(t, h) for t in ts])
    down = np.flatnonzero((g[:-1] > 0) & (g[1:] <= 0))
    if not down.size:
        assert f.tip_time is None
    else:
        j = int(down[0])
        t_tip = brentq(lambda t: lowest(t, h), ts[j], ts[j + 1], xtol=1e-13)
        assert f.tip_time == pytest.approx(t_tip, abs=1e-7)
        assert f.tip_position[2] == pytest.approx(h, abs=1e-8)
        p, n = ballistic(s0, t_tip)
        end = p - L * np.sign(n[2]) * n
        np.testing.assert_allclose(f.tip_position, end, atol=1e-6)
        assert f.apex_time <= f.tip_time <= f.landing_time


def test_drag_lowers_the_apex_and_slows_the_pole():
    s0 = release_state(0.0, 2.0, 0.3, 5.5, 0.48, 2.5, POLE.L)
    free = predict_flight(s0, POLE, drag=False)
    heavy = dataclasses.replace(POLE, c_xy=0.02, c_z=0.002, c_rot=0.02)
    for pole in (POLE, heavy):
        dragged = predict_flight(s0, pole)
        assert dragged.apex_position[2] < free.apex_position[2] - 1e-3
        assert dragged.apex_time < free.apex_time
        k = 120  # 0.6 s: the drag torque (15) has slowed the rotation
        assert dragged.states[k, 10] < free.states[k, 10]
        e_drag = pole_free_energy(dragged.states[k], pole.L, pole.mass)
        assert e_drag < pole_free_energy(free.states[k], pole.L, pole.mass) - 1e-4
    assert predict_flight(s0, heavy).apex_position[2] < predict_flight(s0, POLE).apex_position[2]


def test_prediction_with_drag_agrees_with_an_adaptive_integrator():
    s0 = release_state(0.0, 2.0, 0.3, 5.5, 0.48, 2.5, POLE.L)
    f = predict_flight(s0, POLE, tip_height=1.0)
    drag = {"c_z": POLE.c_z, "c_xy": POLE.c_xy, "c_rot": POLE.c_rot}
    sol = solve_ivp(
        lambda t, s: pole_free_flight(s, POLE.L, POLE.mass, **drag),
        (0, f.landing_time), s0, method="DOP853", rtol=1e-11, atol=1e-12, dense_output=True,
    )  # fmt: skip
    np.testing.assert_allclose(f.landing_state, sol.y[:, -1], atol=1e-6)
    np.testing.assert_allclose(f.tip_state, sol.sol(f.tip_time), atol=1e-6)
    assert abs(sol.sol(f.apex_time)[5]) < 1e-6  # v_z = 0 at the apex
    assert np.linalg.norm(f.landing_state[6:9]) == pytest.approx(1.0, abs=1e-8)
    np.testing.assert_allclose(f.states[-1], sol.sol(f.t[-1]), atol=1e-6)


def test_tip_choices_and_ground_height():
    s0 = release_state(0.0, 2.0, 0.3, 5.5, 0.48, 2.5, POLE.L)
    release_end = predict_flight(s0, POLE, tip_height=1.5, tip="release")
    far_end = predict_flight(s0, POLE, tip_height=1.5, tip="far")
    lower = predict_flight(s0, POLE, tip_height=1.5)
    # The pole turns past horizontal: the far end (top at release) comes down first.
    assert far_end.tip_time < release_end.tip_time
    assert lower.tip_time == pytest.approx(far_end.tip_time, abs=1e-9)
    np.testing.assert_allclose(tip_point(far_end.tip_state, POLE.L, "far"), far_end.tip_position)
    high_floor = predict_flight(s0, POLE, ground=0.8)
    assert high_floor.landing_position[2] == pytest.approx(0.8, abs=1e-8)
    assert high_floor.landing_time < lower.landing_time


def test_descending_start_and_bad_input():
    s0 = release_state(0.0, 2.0, 0.0, -1.0, 0.0, 0.0, POLE.L)
    f = predict_flight(s0, POLE, tip_height=5.0)
    assert f.apex_time == 0.0 and f.tip_time is None and f.landing_time is not None
    with pytest.raises(PlannerError, match="tip = 'middle'"):
        predict_flight(s0, POLE, tip="middle")
    with pytest.raises(PlannerError, match="unit vector"):
        predict_flight(np.r_[s0[:6], 0.0, 0.0, 0.1, s0[9:]], POLE)
    with pytest.raises(PlannerError, match="12 finite values"):
        predict_flight(np.zeros(5), POLE)


def test_plan_release_state_is_where_the_plan_leaves_the_pole():
    c = load_planner_configs()
    plan = plan_throw(c.vehicle, c.pole, c.throw)
    s_p = plan_release_state(plan)
    x, z, vx, vz, _th, al, ald = plan.state[-1]
    np.testing.assert_allclose(s_p[0:3], [x + c.pole.L * np.sin(al), 0, z + c.pole.L * np.cos(al)])
    np.testing.assert_allclose(s_p[9:12], [0, ald, 0])
    f = predict_flight(s_p, c.pole)
    assert 3.0 < f.apex_position[2] < 4.5 and f.landing_position[0] > x


@settings(max_examples=10, deadline=None)
@given(throws(), st.floats(0.3, 3.5))
def test_stopping_at_the_tip_predicts_the_same_crossing(s0, h):
    full = predict_flight(s0, POLE, tip_height=h)
    short = predict_flight(s0, POLE, tip_height=h, stop_at_tip=True)
    assert short.tip_time == full.tip_time and short.apex_time == full.apex_time
    if full.tip_time is not None:
        np.testing.assert_array_equal(short.tip_position, full.tip_position)
        assert short.t[-1] <= full.t[-1]
        if full.landing_time is not None and full.landing_time > short.t[-1]:
            assert short.landing_time is None  # not integrated that far


def _tilt_at_release_height(config) -> float:
    """Degrees from vertical at which the planned pole's lower end comes back down
    through its height at the release."""
    c = load_planner_configs(config)
    s = plan_release_state(plan_throw(c.vehicle, c.pole, c.throw))
    height = s[2] - c.pole.L * abs(s[8])
    f = predict_flight(s, c.pole, tip_height=height, stop_at_tip=True)
    assert f.tip_time is not None
    return float(np.degrees(np.arccos(abs(f.tip_state[8]))))


def test_the_catch_throw_brings_the_pole_down_upright_enough_for_a_cup():
    """Fig. 5's throw brings the pole back down through its release height almost flat,
    beyond the cup's limit; configs/catch (more tilt rate at the release, the release
    thrust re-chosen for F_N = 0) well inside it."""
    limit = np.degrees(POLE.cup_tilt_limit)
    root = Path(__file__).resolve().parents[2] / "configs"
    assert _tilt_at_release_height(None) > limit + 20.0
    assert _tilt_at_release_height(root / "catch") < limit - 3.0


@pytest.fixture(scope="module")
def fig5_plan():
    c = load_planner_configs(None)
    return plan_throw(c.vehicle, c.pole, c.throw)


@settings(max_examples=8, deadline=None)
@given(
    heading=st.floats(-np.pi, np.pi),
    origin=st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(0.5, 3)),
)
def test_a_throw_turned_and_moved_in_the_room_flies_the_same_path_turned_and_moved(
    fig5_plan, heading, origin
):
    """plan_release_state(plan, origin, heading) places the release in the room; the
    flight (drag acts the same in every horizontal direction) is the plane's flight
    turned by the heading about z and moved to the origin: apex, catch point and time."""
    s0 = plan_release_state(fig5_plan)
    s = plan_release_state(fig5_plan, origin, heading)
    h0 = s0[2] - POLE.L * abs(s0[8])
    plane = predict_flight(s0, POLE, tip_height=h0, stop_at_tip=True)
    room = predict_flight(s, POLE, tip_height=h0 + origin[2], stop_at_tip=True)
    c, si = np.cos(heading), np.sin(heading)
    rot = np.array([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]])
    assert room.tip_time == pytest.approx(plane.tip_time, abs=1e-9)
    np.testing.assert_allclose(room.tip_position, rot @ plane.tip_position + origin, atol=1e-9)
    np.testing.assert_allclose(room.apex_position, rot @ plane.apex_position + origin, atol=1e-9)
