"""Property tests of the SITL world (sitl/world.py, sitl/dynamics.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner import frames, models
from planner.config import PoleConfig, VehicleConfig, load_spec
from planner.errors import ConfigError
from sitl import dynamics as dyn
from sitl.world import PhysicsConfig, World, real_thrust_accel

VEH = VehicleConfig()
POLE = PoleConfig()
G = models.G


def make_world(start="hover", vehicle=VEH, pole=POLE, n_vehicles=1, **physics) -> World:
    return World(vehicle, pole, PhysicsConfig(start=start, **physics), n_vehicles=n_vehicles)


def hovering(**kw) -> World:
    """Hover start, released from the hand, hover thrust commanded."""
    w = make_world(**kw)
    for i in range(w.n_vehicles):
        w.set_held(i, False)
        w.command(i, (0.0, 0.0, 0.0), VEH.accel_to_thrust(G / w.physics.thrust_mismatch))
    return w


def run_until(w: World, kind: str, t_max: float, dt: float = 0.01):
    while w.t < t_max:
        for ev in w.step(dt):
            if ev.kind == kind:
                return ev
    return None


# --------------------------------------------------------------------------- vehicle


def test_hover_with_thrust_g_stays_put():
    w = hovering()
    p0 = w.vehicle(0).p
    w.step(2.0)
    veh, pole = w.vehicle(0), w.pole()
    assert np.allclose(veh.p, p0, atol=1e-9)
    assert np.allclose(veh.v, 0.0, atol=1e-9)
    assert pole.attached and np.allclose(pole.n, (0.0, 0.0, 1.0), atol=1e-9)
    assert pole.F_N == pytest.approx(POLE.mass * G, rel=1e-9)


@given(rate=st.floats(0.2, 3.0))
@settings(max_examples=10, deadline=None)
def test_positive_pitch_rate_tilts_thrust_to_plus_x(rate):
    """Sign pin: a positive FLU pitch rate Omega_y tilts thrust toward +x (DESIGN.md)."""
    w = hovering()
    w.command(0, (0.0, rate, 0.0), VEH.hover_thrust)
    w.step(0.2)
    veh = w.vehicle(0)
    R = frames.quat_to_rotmat(veh.q)
    assert R[0, 2] > 0.0 and abs(R[1, 2]) < 1e-9
    assert veh.v[0] > 0.0 and veh.acc[0] > 0.0
    assert veh.omega[1] > 0.0


@given(rate=st.floats(-3.0, 3.0).filter(lambda r: abs(r) > 0.1), axis=st.integers(0, 2))
@settings(max_examples=10, deadline=None)
def test_rate_lag_reaches_63_percent_at_tau(rate, axis):
    """Below the angular-acceleration limit the rate loop is first order: 1 - 1/e at tau."""
    w = hovering()
    cmd = np.zeros(3)
    cmd[axis] = rate
    w.command(0, cmd, VEH.hover_thrust)
    w.step(VEH.rate_tau)
    assert w.vehicle(0).omega[axis] / rate == pytest.approx(1 - math.exp(-1), abs=1e-4)


def test_angular_acceleration_limit():
    w = hovering()
    w.command(0, (0.0, 0.0, 10.0), VEH.hover_thrust)
    w.step(0.01)
    # unlimited, 10 (1 - e^-0.5) = 3.9 rad/s; limited, at most 200 rad/s^2 * 0.01 s
    assert w.vehicle(0).omega[2] == pytest.approx(VEH.ang_accel_max * 0.01, rel=1e-6)


# u <= 0.7: mismatch * thrust_to_accel(u) <= 1.4 * 14.0 stays inside [a_q_min, a_q_max],
# so the saturation (next tests) does not act
@given(mismatch=st.floats(0.6, 1.4), u=st.floats(0.55, 0.7))
@settings(max_examples=10, deadline=None)
def test_thrust_mismatch_scales_vertical_acceleration(mismatch, u):
    accs = []
    for mm in (1.0, mismatch):
        w = hovering(thrust_mismatch=mm)
        w.command(0, (0.0, 0.0, 0.0), u)
        w.step(0.3)  # 15 thrust time constants
        accs.append(w.vehicle(0).acc[2] + G)
    assert accs[1] / accs[0] == pytest.approx(mismatch, rel=1e-5)
    assert accs[0] == pytest.approx(VEH.thrust_to_accel(u), rel=1e-5)


def _settled_thrust(u: float, mismatch: float = 1.0, scale: float = 1.0) -> tuple[float, float]:
    """(truth a_q, truth vertical acceleration + g) after 30 thrust time constants at
    thrust command u, level and high above the ground."""
    w = make_world(thrust_mismatch=mismatch, start_position=(0.0, 0.0, 50.0))
    w.set_held(0, False)
    w.set_thrust_scale(0, scale)
    w.command(0, (0.0, 0.0, 0.0), u)
    w.step(30 * VEH.thrust_tau)
    veh = w.vehicle(0)
    assert not veh.on_ground
    return veh.a_q, veh.acc[2] + G


@pytest.mark.parametrize("mismatch", [1.0, 1.3, 1.5])
def test_thrust_beyond_a_q_max_saturates_at_a_q_max(mismatch):
    """Full thrust asks for thrust_full * mismatch = 22-33 m/s^2; the motors give a_q_max."""
    assert mismatch * VEH.thrust_to_accel(1.0) > VEH.a_q_max
    a_q, acc = _settled_thrust(1.0, mismatch)
    assert a_q == pytest.approx(VEH.a_q_max, rel=1e-9)
    assert acc == pytest.approx(VEH.a_q_max, rel=1e-9)


@pytest.mark.parametrize("mismatch", [0.5, 1.0, 1.5])
def test_thrust_below_a_q_min_saturates_at_a_q_min(mismatch):
    """Zero thrust while armed: the motors idle at a_q_min (not 0, not free fall)."""
    u = 0.02  # thrust_to_accel(0.02) = 0.31 m/s^2, below a_q_min = 1 even at mismatch 1.5
    assert mismatch * VEH.thrust_to_accel(u) < VEH.a_q_min
    for cmd in (0.0, u):
        a_q, acc = _settled_thrust(cmd, mismatch)
        assert a_q == pytest.approx(VEH.a_q_min, rel=1e-9)
        assert acc == pytest.approx(VEH.a_q_min, rel=1e-9)


def test_weak_thrust_curve_cannot_reach_a_q_max():
    """A mismatch below 1 narrows the range: u = 1 gives thrust_full * 0.6 < a_q_max."""
    a_q, _ = _settled_thrust(1.0, 0.6)
    assert a_q == pytest.approx(0.6 * VEH.thrust_full, rel=1e-9)
    assert a_q < VEH.a_q_max


def test_thrust_loss_scales_the_saturated_thrust():
    """An injected thrust loss is physical: it scales the limits too (0.5 a_q_max at u = 1)."""
    a_q, _ = _settled_thrust(1.0, 1.3, scale=0.5)
    assert a_q == pytest.approx(0.5 * VEH.a_q_max, rel=1e-9)
    a_q, _ = _settled_thrust(0.0, 1.0, scale=0.0)
    assert abs(a_q) < 1e-9


@given(u=st.floats(0.0, 1.0), mismatch=st.floats(0.5, 1.5), scale=st.floats(0.0, 1.0))
@settings(max_examples=200, deadline=None)
def test_real_thrust_stays_in_the_scaled_bounds_and_follows_the_curve_inside(u, mismatch, scale):
    a = real_thrust_accel(VEH, u, mismatch, scale)
    lo, hi = scale * VEH.a_q_min, scale * VEH.a_q_max
    assert lo - 1e-12 <= a <= hi + 1e-12
    wanted = mismatch * VEH.thrust_to_accel(u)
    if VEH.a_q_min <= wanted <= VEH.a_q_max:
        assert a == pytest.approx(scale * wanted, rel=1e-12, abs=1e-12)
    # monotone in the command
    assert real_thrust_accel(VEH, min(u + 0.01, 1.0), mismatch, scale) >= a - 1e-12


def test_thrust_scale_fault_and_disarm():
    w = hovering()
    w.set_thrust_scale(0, 0.5)
    w.step(0.3)
    assert w.vehicle(0).acc[2] == pytest.approx(0.5 * G - G, rel=1e-5)
    w.set_thrust_scale(0, 1.0)
    w.set_armed(0, False)
    w.step(0.3)
    assert w.vehicle(0).a_q < 1e-4 * G


# --------------------------------------------------------------------------- ground


def test_ground_start_stays_put_below_weight_and_lifts_off_above():
    w = make_world(start="ground")
    veh = w.vehicle(0)
    assert veh.on_ground and veh.p[2] == 0.0
    pole = w.pole()
    assert pole.resting and not pole.attached and pole.p[2] == 0.0
    w.set_armed(0, True)
    w.command(0, (0.0, 0.5, 0.0), VEH.accel_to_thrust(0.9 * G))
    assert w.step(1.0) == []
    veh = w.vehicle(0)
    assert veh.on_ground and np.allclose(veh.p, (0, 0, 0)) and np.allclose(veh.q, (1, 0, 0, 0))
    w.command(0, (0.0, 0.0, 0.0), VEH.accel_to_thrust(1.2 * G))
    events = w.step(0.5)
    assert [e.kind for e in events] == ["vehicle_liftoff"]
    assert not w.vehicle(0).on_ground and w.vehicle(0).p[2] > 0.1


@given(z0=st.floats(0.2, 3.0), vx=st.floats(-2.0, 2.0))
@settings(max_examples=10, deadline=None)
def test_falling_vehicle_touches_down_and_rests(z0, vx):
    w = make_world(start="ground")
    w.set_vehicle_state(0, (0.0, 0.0, z0), v=(vx, 0.0, 0.0), a_q=0.0)
    ev = run_until(w, "vehicle_ground", 2.0)
    assert ev is not None
    speed = math.hypot(vx, math.sqrt(2 * G * z0))
    assert ("hard" in ev.text) == (speed > w.physics.hard_landing_speed)
    # found within one substep of the analytic touchdown time
    assert ev.t == pytest.approx(math.sqrt(2 * z0 / G), abs=1.5 * w.h)
    w.step(0.5)
    veh = w.vehicle(0)
    assert veh.on_ground and veh.p[2] == 0.0 and np.allclose(veh.v, 0.0)
    assert veh.p[0] == pytest.approx(vx * ev.t, abs=abs(vx) * 2 * w.h + 1e-9)


# --------------------------------------------------------------------------- pole


def test_attached_pole_agrees_with_planner_2d_model():
    """Pole on an accelerating, pitching vehicle vs throw_dynamics_2d (b = 0, in the plane)."""
    fast = dataclasses.replace(VEH, rate_tau=0.0, thrust_tau=0.0, ang_accel_max=2000.0)
    w = make_world(vehicle=fast)
    w.set_held(0, False)
    alpha0, alpha_dot0 = 0.1, -0.3
    w.set_pole_attached(
        0, a=POLE.L * math.sin(alpha0), a_dot=POLE.L * math.cos(alpha0) * alpha_dot0
    )
    a_q, omega_y = 12.0, 0.8
    # the world's inner loop lags by one step even at tau = 0: start it at the target
    w.set_vehicle_state(0, (0.0, 0.0, 1.0), omega=(0.0, omega_y, 0.0), a_q=a_q)
    w.command(0, (0.0, omega_y, 0.0), VEH.accel_to_thrust(a_q))
    s = np.array([0.0, 1.0, 0.0, 0.0, 0.0, alpha0, alpha_dot0])
    u = np.array([a_q, omega_y])
    h = w.h
    for _ in range(300):
        k1 = models.throw_dynamics_2d(s, u, POLE.L)
        k2 = models.throw_dynamics_2d(s + h / 2 * k1, u, POLE.L)
        k3 = models.throw_dynamics_2d(s + h / 2 * k2, u, POLE.L)
        k4 = models.throw_dynamics_2d(s + h * k3, u, POLE.L)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        assert w.step(h) == []
    veh, pole = w.vehicle(0), w.pole()
    assert veh.p[[0, 2]] == pytest.approx(s[0:2], abs=1e-6)
    assert veh.v[[0, 2]] == pytest.approx(s[2:4], abs=1e-6)
    R = frames.quat_to_rotmat(veh.q)
    assert math.atan2(R[0, 2], R[2, 2]) == pytest.approx(s[4], abs=1e-9)
    assert pole.a == pytest.approx(POLE.L * math.sin(s[5]), abs=1e-6)
    assert pole.a_dot == pytest.approx(POLE.L * math.cos(s[5]) * s[6], abs=1e-6)
    assert abs(pole.b) < 1e-12 and abs(pole.b_dot) < 1e-12
    F_N_2d = models.normal_force_2d(s, u, POLE.L, POLE.mass)
    assert pole.F_N == pytest.approx(F_N_2d, rel=1e-5)


@given(
    v=st.lists(st.floats(-5, 5), min_size=3, max_size=3),
    w_xy=st.lists(st.floats(-8, 8), min_size=2, max_size=2),
    tilt=st.floats(0.0, 1.4),
)
@settings(max_examples=15, deadline=None)
def test_free_pole_without_drag_conserves_energy_and_momentum(v, w_xy, tilt):
    w = make_world(drag_mismatch=0.0)
    n = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
    omega = np.array([w_xy[0], w_xy[1], 0.0])
    omega -= np.dot(omega, n) * n
    s0 = np.concatenate([(0.0, 0.0, 50.0), v, n, omega])
    w.set_pole_free(s0)
    e0 = models.pole_free_energy(s0, POLE.L, POLE.mass)
    w.step(0.5)
    pole = w.pole()
    s1 = np.concatenate([pole.p, pole.v, pole.n, pole.omega])
    e1 = models.pole_free_energy(s1, POLE.L, POLE.mass)
    assert e1 == pytest.approx(e0, rel=1e-7, abs=1e-9)
    # angular momentum about the centre is conserved without drag (22)
    H0 = models.pole_inertia(POLE.mass, POLE.L) * omega
    H1 = models.pole_inertia(POLE.mass, POLE.L) * (pole.omega - np.dot(pole.omega, pole.n) * pole.n)
    assert H1 == pytest.approx(H0, abs=1e-9)


def test_free_pole_drag_slows_it():
    speeds = []
    for dm in (0.0, 1.0, 3.0):
        w = make_world(drag_mismatch=dm)
        w.set_pole_free(np.concatenate([(0, 0, 50.0), (8.0, 0, 0), (0, 0, 1.0), (0, 0, 0)]))
        w.step(0.5)
        speeds.append(w.pole().v[0])
    assert speeds[0] == pytest.approx(8.0) and speeds[0] > speeds[1] > speeds[2]


def _pole_vector(w: World) -> np.ndarray:
    p = w.pole()
    return np.concatenate([p.p, p.v, p.n, p.omega])


def _assert_continuous_across(w: World, kind: str, t_max: float):
    """Step one substep at a time through ``kind``: no jump beyond the neighbours' steps."""
    hist = [_pole_vector(w)]
    ev = None
    while w.t < t_max and ev is None:
        events = w.step(w.h)
        hist.append(_pole_vector(w))
        ev = next((e for e in events if e.kind == kind), None)
    assert ev is not None, f"no {kind} before {t_max} s"
    for _ in range(5):
        w.step(w.h)
        hist.append(_pole_vector(w))
    d = np.abs(np.diff(np.array(hist), axis=0))
    k = len(hist) - 7  # the step that ended with the event
    before, across = d[k - 5 : k].max(axis=0), d[k]
    after = d[k + 1 :].max(axis=0)
    assert np.all(across <= 2.0 * np.maximum(before, after) + 1e-9), (across, before, after)
    return ev


@given(push=st.floats(2.9, 3.6), direction=st.sampled_from([-1.0, 1.0]))
@settings(max_examples=5, deadline=None)
def test_release_is_continuous_hover_push(push, direction):
    """A pushed pole tips over on a hovering vehicle; F_N (64) turns negative before 50 deg."""
    w = hovering()
    w.push_pole(direction * push)
    ev = _assert_continuous_across(w, "release", 2.0)
    pole = w.pole()
    assert not pole.attached and pole.F_N == 0.0
    assert 0.0 < math.degrees(math.acos(pole.n[2])) < 50.0
    assert np.sign(pole.n[0]) == direction
    assert ev.vehicle == 0


@pytest.fixture(scope="module")
def throw_plan():
    from planner.config import load_planner_configs
    from planner.throw import plan_throw

    c = load_planner_configs(None)
    return plan_throw(c.vehicle, c.pole, c.throw)


def test_throw_plan_open_loop_releases_near_T(throw_plan):
    """Fly the planner's throw (65) open loop with a near-ideal inner loop: the pole leaves
    near T with the planned release state, and its state is continuous across the release."""
    plan = throw_plan
    fast = dataclasses.replace(VEH, rate_tau=0.0, thrust_tau=0.0, ang_accel_max=2000.0)
    w = make_world(vehicle=fast, start_position=(0.0, 0.0, 3.0))  # the plan dips by 1 m
    w.set_held(0, False)
    p0 = w.vehicle(0).p

    hist, release = [_pole_vector(w)], None
    while w.t < plan.T + 0.3 and release is None:
        a_q, omega_y = plan.input_at(w.t + 0.5 * w.h)  # midpoint of the substep
        w.command(0, (0.0, omega_y, 0.0), fast.accel_to_thrust(a_q))
        release = next((e for e in w.step(w.h) if e.kind == "release"), None)
        hist.append(_pole_vector(w))
    assert release is not None
    assert release.t == pytest.approx(plan.T, abs=0.05)
    veh = w.vehicle(0)
    x_T = plan.final_state()
    assert veh.p[[0, 2]] - p0[[0, 2]] == pytest.approx(x_T[0:2], abs=0.05)
    assert veh.v[[0, 2]] == pytest.approx(x_T[2:4], abs=0.05)
    pole = w.pole()
    alpha = math.atan2(pole.n[0], pole.n[2])
    assert alpha == pytest.approx(x_T[5], abs=0.02)
    for _ in range(5):
        w.step(w.h)
        hist.append(_pole_vector(w))
    d = np.abs(np.diff(np.array(hist), axis=0))
    k = len(hist) - 7
    neighbours = np.maximum(d[k - 5 : k].max(axis=0), d[k + 1 :].max(axis=0))
    assert np.all(d[k] <= 2.0 * neighbours + 1e-9)


def test_fell_off_beyond_cup_limit_while_climbing():
    """Climbing at high thrust keeps F_N > 0: the pole falls off its cup at 50 deg."""
    w = hovering()
    w.command(0, (0.0, 0.0, 0.0), VEH.accel_to_thrust(18.0))
    w.push_pole(0.5)
    ev = run_until(w, "fell_off", 3.0, dt=0.001)
    assert ev is not None and ev.vehicle == 0
    tilt = math.acos(w.pole().n[2])
    assert tilt == pytest.approx(POLE.cup_tilt_limit, abs=0.01)
    assert not w.pole().attached


def test_pole_comes_to_rest_on_the_ground():
    w = hovering()
    w.push_pole(2.5)
    assert run_until(w, "release", 2.0) is not None
    ev = run_until(w, "pole_ground", 5.0, dt=0.001)
    assert ev is not None
    pole = w.pole()
    assert pole.resting and pole.p[2] == w.physics.ground_z
    assert abs(pole.n[2]) < 1e-12 and np.allclose(pole.v, 0) and np.allclose(pole.omega, 0)
    p_rest = pole.p
    assert w.step(1.0) == []
    assert np.array_equal(w.pole().p, p_rest)


def test_held_vehicle_and_pole_stay_put_and_push_is_ignored():
    w = make_world()
    w.command(0, (1.0, 1.0, 1.0), 1.0)
    w.push_pole(3.0)
    assert w.step(1.0) == []
    veh, pole = w.vehicle(0), w.pole()
    assert np.allclose(veh.p, w.physics.start_position) and np.allclose(veh.q, (1, 0, 0, 0))
    assert pole.attached and np.allclose(pole.n, (0, 0, 1))


def test_several_vehicles_start_apart_and_move_independently():
    w = hovering(n_vehicles=3)
    w.command(2, (0.0, 0.0, 0.0), VEH.accel_to_thrust(12.0))
    w.step(0.5)
    ps = [w.vehicle(i).p for i in range(3)]
    assert [p[1] for p in ps] == pytest.approx([0.0, 2.0, 4.0])
    z0 = w.physics.start_position[2]
    assert ps[0][2] == pytest.approx(z0) and ps[1][2] == pytest.approx(z0) and ps[2][2] > z0 + 0.1
    topics = [t for t, _ in w.truth_messages()]
    assert topics == ["/truth/vehicle", "/truth/vehicle2", "/truth/vehicle3", "/truth/pole",
                      "/truth/contact"]  # fmt: skip


def test_determinism():
    rng = np.random.default_rng(1)
    cmds = [(rng.normal(0, 1, 3), rng.uniform(0.4, 0.7)) for _ in range(200)]
    worlds = [hovering(), hovering()]
    for rates, u in cmds:
        for w in worlds:
            w.command(0, rates, u)
            w.step(0.01)
    a, b = worlds
    assert np.array_equal(a.vehicle(0).p, b.vehicle(0).p)
    assert np.array_equal(a.vehicle(0).q, b.vehicle(0).q)
    assert np.array_equal(_pole_vector(a), _pole_vector(b))


def test_jit_and_virtual_machine_agree():
    worlds = [hovering(jit=True), hovering(jit=False)]
    for w in worlds:
        w.command(0, (0.3, -0.5, 0.2), 0.6)
        w.push_pole(1.0)
        w.step(0.3)
    assert np.allclose(_pole_vector(worlds[0]), _pole_vector(worlds[1]), atol=1e-12)


def test_symbolic_quaternion_matches_frames():
    import casadi as ca

    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    R = np.array(ca.DM(dyn.quat_to_rotmat_sym(ca.DM(q))))
    assert np.allclose(R, frames.quat_to_rotmat(q))
    w = np.array([0.3, -1.0, 2.0])
    q_dot = np.array(ca.DM(dyn.quat_rate_sym(ca.DM(q), ca.DM(w)))).ravel()
    assert np.allclose(q_dot, 0.5 * frames.quat_multiply(q, np.concatenate([[0.0], w])))


def test_truth_messages_are_runlog_messages():
    w = hovering()
    w.step(0.1)
    msgs = dict(w.truth_messages())
    assert msgs["/truth/pole"].attached is True
    d = msgs["/truth/contact"].to_dict()
    assert d["F_N"] == pytest.approx(POLE.mass * G) and d["carrier"] == 0
    for m in msgs.values():
        m.to_json()  # encodes against the derived schema


def test_bad_inputs_are_refused():
    w = make_world()
    with pytest.raises(ValueError, match="multiple"):
        w.step(0.0015)
    with pytest.raises(ValueError, match="non-finite"):
        w.command(0, (math.nan, 0, 0), 0.5)
    with pytest.raises(IndexError):
        w.command(1, (0, 0, 0), 0.5)
    with pytest.raises(ConfigError, match="rate_hz"):
        load_spec(PhysicsConfig, None, {"rate_hz": 100.0})


@given(chunk=st.sampled_from([1, 3, 5, 7]))
@settings(max_examples=4, deadline=None)
def test_step_size_does_not_change_the_trajectory_or_event_times(chunk):
    """The SITL steps to mocap and truth instants: any split of a tick gives the same world."""
    worlds = [hovering(), hovering()]
    for w in worlds:
        w.push_pole(3.2)
        w.command(0, (0.2, -0.4, 0.1), 0.55)
    releases = []
    for w, n in zip(worlds, (10, chunk), strict=True):
        t_rel = None
        for _ in range(1050 // n):  # 1.05 s, a multiple of every chunk
            for ev in w.step(n * w.h):
                if ev.kind == "release":
                    t_rel = ev.t
        releases.append(t_rel)
    assert releases[0] is not None and releases[0] == releases[1]
    a, b = worlds
    assert np.array_equal(a.vehicle(0).q, b.vehicle(0).q)
    assert np.array_equal(_pole_vector(a), _pole_vector(b))


@given(yaw=st.floats(-math.pi, math.pi), rate=st.floats(-1.0, 1.0), push=st.floats(-1.0, 1.0))
@settings(max_examples=10, deadline=None)
def test_attached_pole_dynamics_are_invariant_under_yaw(yaw, rate, push):
    """(47)-(48) in 3D: a manoeuvre yawed by psi gives the pole state yawed by psi."""
    worlds = [hovering(), hovering()]
    q_yaw = frames.quat_from_axis_angle((0.0, 0.0, 1.0), yaw)
    worlds[1].set_vehicle_state(0, (0.0, 0.0, 1.0), q=q_yaw)
    for w in worlds:
        w.set_pole_attached(0, a=0.05 * push)  # before the yaw: deflection along world x
    c, s = math.cos(yaw), math.sin(yaw)
    worlds[1].set_pole_attached(0, a=0.05 * push * c, b=0.05 * push * s)
    for w in worlds:
        w.command(0, (0.0, rate, 0.0), VEH.accel_to_thrust(11.0))
        w.step(0.3)
    Rz = frames.quat_to_rotmat(q_yaw)
    p0, p1 = worlds[0].pole(), worlds[1].pole()
    assert p0.attached and p1.attached
    assert Rz @ (p0.p - worlds[0].vehicle(0).p) == pytest.approx(
        p1.p - worlds[1].vehicle(0).p, abs=1e-9
    )
    assert Rz @ p0.v == pytest.approx(p1.v, abs=1e-9)
    assert Rz @ p0.omega == pytest.approx(p1.omega, abs=1e-9)
    assert p0.F_N == pytest.approx(p1.F_N, rel=1e-9)


def test_hold_mid_flight_freezes_the_vehicle_and_rights_the_pole():
    w = hovering()
    w.command(0, (0.0, 0.5, 0.0), 0.6)
    w.push_pole(1.0)
    w.step(0.2)
    w.set_held(0, True)
    veh = w.vehicle(0)
    assert np.allclose(w.pole().n, (0, 0, 1)) and np.allclose(veh.acc, 0)
    w.step(0.5)
    after = w.vehicle(0)
    assert np.array_equal(after.p, veh.p) and np.array_equal(after.q, veh.q)
    assert np.allclose(after.v, 0) and np.allclose(w.pole().n, (0, 0, 1))


def test_truth_messages_round_trip_through_an_mcap_file(tmp_path):
    from runlog import RunLogger, read, to_ns

    w = hovering()
    w.push_pole(3.2)
    path = tmp_path / "sitl.mcap"
    written = []
    with RunLogger(path, clock="sim", run={"seed": 0}) as log:
        for _ in range(60):
            w.step(0.01)
            for topic, msg in w.truth_messages():
                log.write(topic, msg, log_time_ns=to_ns(w.t))
                written.append((topic, msg.to_dict()))
    got = [(topic, data) for topic, _, data in read(path)]
    assert got == written
    attached = [d["attached"] for topic, d in got if topic == "/truth/contact"]
    assert attached[0] and not attached[-1]  # the pushed pole was released on the way


def test_without_a_c_compiler_the_virtual_machine_is_used(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))  # nothing compiled yet
    monkeypatch.setenv("CC", "/nonexistent/cc")
    monkeypatch.setenv("PATH", str(tmp_path))  # no gcc, no cc
    fn = dyn.step_function.__wrapped__("vehicle", True)  # bypass the per-process cache
    assert "VM" in caplog.text
    x = np.zeros(dyn.NV)
    x[6], x[13] = 1.0, G
    P = dyn.params_vector(1e-3, 0.02, 0.02, 200.0, 0.62, 0.02, 0.0, 0.0, 0.0, 0.0, 0.873)
    x_next, _ = fn(x, [G, 0.0, 0.0, 0.0], [0.0, 0.0], P)
    assert np.allclose(np.array(x_next).ravel(), x)


# --------------------------------------------------------------------------- catching


def _dropped_on(w: World, i: int, height: float, dx: float = 0.0, tilt: float = 0.0):
    """The free pole, still, its lower end ``height`` above vehicle i's cup (``dx`` off)."""
    q = w.vehicle(i).p
    n = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
    tip = q + [dx, 0.0, height]
    w.set_pole_free(np.concatenate([tip + POLE.L * n, np.zeros(3), n, np.zeros(3)]))


def test_a_pole_dropped_into_a_hovering_cup_is_caught_there():
    """Vehicle 2 hovers; the pole falls 0.3 m into its cup: caught by vehicle 2 at the
    free-fall time (substep resolution), then it sits on it, pressing on the cup."""
    w = hovering(n_vehicles=2)
    _dropped_on(w, 1, 0.3)
    ev = run_until(w, "catch", 1.0)
    assert ev is not None and ev.vehicle == 1
    fall = 0.3 - w.physics.catch_radius  # caught as the end comes within the cup's radius
    assert ev.t == pytest.approx(math.sqrt(2 * fall / G), abs=2e-3)
    speed = float(ev.text.split(" at ")[1].split()[0])
    assert speed == pytest.approx(math.sqrt(2 * G * fall), rel=0.02)
    pole = w.pole()
    assert pole.attached and pole.carrier == 1
    np.testing.assert_allclose(pole.p, w.vehicle(1).p + [0.0, 0.0, POLE.L], atol=1e-3)
    np.testing.assert_allclose(pole.v, w.vehicle(1).v, atol=1e-3)  # plastic: it moves with it
    assert pole.F_N > 0.0  # resting on the cup
    assert dict(ev.truth)["/truth/contact"].carrier == 1  # the truth at the catch itself
    w.step(0.2)
    assert w.pole().attached and w.pole().carrier == 1


def test_a_pole_that_misses_the_cup_or_comes_in_too_tilted_falls_past():
    for kw in ({"dx": 0.05}, {"tilt": math.radians(60.0)}):
        w = hovering(n_vehicles=2)
        _dropped_on(w, 1, 0.3, **kw)
        assert run_until(w, "catch", 0.6) is None, kw
        assert not w.pole().attached
    w = hovering(n_vehicles=2, catch_radius=0.0)  # catching off
    _dropped_on(w, 1, 0.3)
    assert run_until(w, "catch", 0.6) is None


@pytest.mark.parametrize("holdoff", [0.2, 0.0])
def test_the_thrower_does_not_catch_the_pole_it_just_released(holdoff):
    """Just after a release (a push tips the pole off its hovering vehicle), the pole put
    back 0.1 m over the same cup: it comes down into it ~0.12 s later, within the default
    ``catch_holdoff_s`` (not caught: it falls past), or caught at once with none."""
    w = hovering(catch_holdoff_s=holdoff)
    w.push_pole(3.2)
    ev = run_until(w, "release", 2.0, dt=w.h)
    assert ev is not None and ev.vehicle == 0
    _dropped_on(w, 0, 0.1)
    caught = run_until(w, "catch", ev.t + 0.5)
    if holdoff:
        assert caught is None and not w.pole().attached
    else:
        assert caught is not None and caught.vehicle == 0
        fall = 0.1 - w.physics.catch_radius
        assert caught.t - ev.t == pytest.approx(math.sqrt(2 * fall / G), abs=2e-3)


@settings(max_examples=40, deadline=None)
@given(
    v=st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-6, -0.5)),
    w_xy=st.tuples(st.floats(-5, 5), st.floats(-5, 5)),
    tilt=st.floats(0.0, 0.8),
    v_q=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
    flip=st.booleans(),
)
def test_the_catch_keeps_the_angular_momentum_about_the_cup_and_loses_energy(
    v, w_xy, tilt, v_q, flip
):
    """Plastic impact at the lower end (planner.models.free_to_attached): the angular
    momentum about the contact point is the same just before and just after, the
    kinetic energy seen from the vehicle does not grow, and the end moves with the cup."""
    L, m = POLE.L, POLE.mass
    up = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
    omega = np.array([w_xy[0], w_xy[1], 0.0])
    omega -= np.dot(omega, up) * up  # a thin pole: no spin about its axis
    v_p, v_q = np.array(v), np.array(v_q)
    n = -up if flip else up  # either way round: the lower end is the one caught
    s_p = np.concatenate([L * up, v_p, n, omega])  # the lower end at the origin
    a, b, a_dot, b_dot = models.free_to_attached(s_p, v_q, L, m)
    after = models.attached_to_free(np.zeros(3), v_q, a, b, a_dot, b_dot, L)
    np.testing.assert_allclose(after[6:9], up, atol=1e-12)  # the axis kept, upward
    theta = models.pole_inertia(m, L)

    def momentum(vel, w):  # about the contact point, the origin
        return theta * w + m * np.cross(L * up, vel)

    w_after = after[9:12]
    np.testing.assert_allclose(momentum(after[3:6], w_after), momentum(v_p, omega), atol=1e-9)

    def energy(vel, w):  # in the vehicle's frame
        return 0.5 * m * np.sum((vel - v_q) ** 2) + 0.5 * theta * np.sum(w**2)

    assert energy(after[3:6], w_after) <= energy(v_p, omega) + 1e-12
    v_end = after[3:6] - L * np.cross(w_after, up)
    np.testing.assert_allclose(v_end, v_q, atol=1e-9)


def _throw_then_cup(plan, pole: PoleConfig):
    """Vehicle 1 flies the throw open loop; at the release a second vehicle, held
    still, is put where planner.flight predicts the pole's lower end comes down
    through its height at the release. Returns (world, release event, prediction)."""
    from planner.flight import predict_flight

    fast = dataclasses.replace(VEH, rate_tau=0.0, thrust_tau=0.0, ang_accel_max=2000.0)
    w = make_world(vehicle=fast, pole=pole, start_position=(0.0, 0.0, 3.0), n_vehicles=2)
    w.set_held(0, False)
    release = None
    while w.t < plan.T + 0.3 and release is None:
        a_q, omega_y = plan.input_at(w.t + 0.5 * w.h)
        w.command(0, (0.0, omega_y, 0.0), fast.accel_to_thrust(a_q))
        release = next((e for e in w.step(w.h) if e.kind == "release"), None)
    assert release is not None
    p = w.pole()
    height = float(p.p[2] - pole.L * abs(p.n[2]))
    s_p = np.concatenate([p.p, p.v, p.n, p.omega])
    pred = predict_flight(s_p, pole, tip_height=height, stop_at_tip=True)
    assert pred.tip_time is not None and pred.tip_time > 0.5
    w.set_vehicle_state(1, pred.tip_position)  # the cup where the end will come down
    w.set_held(1, True)
    return w, release, pred


def test_the_sitls_flight_comes_down_where_the_planner_predicts_and_a_cup_there_catches(
    throw_plan,
):
    """The SITL's free flight and the planner's prediction agree: the seed's pole comes
    down within a millimetre of the cup put at the predicted point, at the predicted
    time. It comes in lying almost flat (~80 deg from vertical: the seed's throw is no
    catch for an upright cup), so the 50 deg cup lets it fall past; a cup that takes
    85 deg catches it there."""
    w, release, pred = _throw_then_cup(throw_plan, POLE)
    closest = (math.inf, 0.0, 0.0)
    while w.t < release.t + pred.tip_time + 0.02:
        assert not [e for e in w.step(w.h) if e.kind == "catch"]
        p = w.pole()
        up = p.n if p.n[2] >= 0 else -p.n
        gap = float(np.linalg.norm(p.p - POLE.L * up - w.vehicle(1).p))
        if gap < closest[0]:
            closest = (gap, w.t - release.t, math.degrees(math.acos(up[2])))
    gap, t_closest, tilt = closest
    assert gap < 0.002 and t_closest == pytest.approx(pred.tip_time, abs=0.002)
    assert tilt > math.degrees(POLE.cup_tilt_limit)
    wide = dataclasses.replace(POLE, cup_tilt_limit=math.radians(85.0))
    w, release, pred = _throw_then_cup(throw_plan, wide)
    ev = run_until(w, "catch", w.t + pred.tip_time + 0.1, dt=w.h)
    assert ev is not None and ev.vehicle == 1
    # caught as the end enters the cup's radius: a little before the predicted crossing
    assert -0.01 < (ev.t - release.t) - pred.tip_time <= 0.001
    assert w.pole().attached and w.pole().carrier == 1
