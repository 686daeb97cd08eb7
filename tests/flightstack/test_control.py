"""Property tests of the controllers on the seed's models (no SITL, no sockets)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.config import ControlConfig, RecoverConfig
from flightstack.control import (
    BalanceController,
    ControlState,
    InputLag,
    Quintic,
    RecoveryController,
    ThrowController,
    plan_recovery,
    plan_to_2d,
    saturate,
)
from flightstack.control.recover import predict_pole, segment_distance, stop_offset
from planner.config import PoleConfig, ThrowConfig, VehicleConfig
from planner.frames import yaw_rotation
from planner.models import (
    G,
    attached_to_free,
    f_qp,
    normal_force_3d,
    pole_free_flight,
    throw_dynamics_2d,
)

DT = 0.01
VEHICLE = VehicleConfig()
POLE = PoleConfig()
CONTROL = ControlConfig()


@pytest.fixture(scope="module")
def plan():
    from planner.throw import plan_throw

    return plan_throw(VEHICLE, POLE, ThrowConfig())


@pytest.fixture(scope="module")
def balance():
    return BalanceController(VEHICLE, POLE, CONTROL.balance, DT)


def rk4(f, x, h):
    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


class QuadPoleSim:
    """f_qp (49)-(50) with the vehicle's first-order rate/thrust lags, RK4 at 1 kHz."""

    def __init__(
        self, x0: np.ndarray, vehicle: VehicleConfig = VEHICLE, L: float = POLE.L, pole: bool = True
    ):
        self.x = np.asarray(x0, dtype=float).copy()
        self.pole = pole
        self.act = np.array([G, 0.0, 0.0, 0.0])
        self.vehicle = vehicle
        self.L = L
        self.t = 0.0

    def state(self) -> ControlState:
        x = self.x
        return ControlState(
            self.t, x[0:3].copy(), x[3:6].copy(), x[6:15].reshape(3, 3).copy(), *x[15:19]
        )

    def step(self, a_q: float, omega: np.ndarray, dt: float = DT, substeps: int = 10):
        """Advance dt; returns the time at which F_N first went negative, or None."""
        u = np.array([a_q, *omega])
        v = self.vehicle

        def f(z):
            act = z[19:]
            lag = np.r_[(u[0] - act[0]) / v.thrust_tau, (u[1:] - act[1:]) / v.rate_tau]
            return np.r_[f_qp(z[:19], act, self.L), lag]

        h = dt / substeps
        for _ in range(substeps):
            z = rk4(f, np.r_[self.x, self.act], h)
            self.x, self.act = z[:19], z[19:]
            U, _, Wt = np.linalg.svd(self.x[6:15].reshape(3, 3))
            self.x[6:15] = (U @ Wt).ravel()
            self.t += h
            if not self.pole:
                self.x[15:19] = 0.0  # no pole on the vehicle: (47)-(48) do not apply
                continue
            if normal_force_3d(self.x, self.act, self.L, 1.0) < 0:
                return self.t
        return None


def hover_state(p=(0.0, 0.0, 1.0), a=0.0, b=0.0, a_dot=0.0, b_dot=0.0, v=(0.0, 0.0, 0.0)):
    x = np.zeros(19)
    x[0:3] = p
    x[3:6] = v
    x[6:15] = np.eye(3).ravel()
    x[15:19] = (a, b, a_dot, b_dot)
    return x


def fly_balance(balance: BalanceController, sim: QuadPoleSim, seconds: float) -> float:
    """The balance in closed loop on the nonlinear model with the vehicle's lags, from
    the sim's state; returns the largest pole tilt from the vertical (rad)."""
    lag = InputLag(VEHICLE.rate_tau, VEHICLE.thrust_tau)
    tilt_max = 0.0
    for _ in range(int(seconds / DT)):
        s = sim.state()
        lag.advance(s.t)
        cmd = balance.compute(s, lag.a_q, lag.omega)
        lag.command(s.t, cmd)
        sim.step(cmd.a_q, cmd.omega)
        tilt_max = max(tilt_max, math.asin(min(1.0, math.hypot(sim.x[15], sim.x[16]) / POLE.L)))
    return tilt_max


# --------------------------------------------------------------------------- balance


@settings(max_examples=25, deadline=None)
@given(
    L=st.floats(0.2, 1.5),
    rate_tau=st.floats(0.005, 0.06),
    pole_w=st.floats(10.0, 2000.0),
    pos_w=st.floats(1.0, 100.0),
    model_lag=st.booleans(),
)
def test_hover_closed_loop_is_stable(L, rate_tau, pole_w, pos_w, model_lag):
    vehicle = dataclasses.replace(VEHICLE, rate_tau=rate_tau, thrust_tau=rate_tau)
    pole = dataclasses.replace(POLE, L=L)
    w = dataclasses.replace(CONTROL.balance, pole=pole_w, pos_xy=pos_w)
    ctl = BalanceController(vehicle, pole, w, DT, model_lag=model_lag)
    for with_pole in (True, False):
        eig = np.abs(np.linalg.eigvals(ctl.closed_loop(with_pole)))
        assert eig.max() < 1.0, (with_pole, eig.max())
    # The open loop is unstable (the inverted pole, eq. (47)): the gain does work.
    Ad, _ = ctl.models[True]
    assert np.abs(np.linalg.eigvals(Ad)).max() > 1.0


@settings(max_examples=2, deadline=None)  # 4 s of simulated flight each
@given(
    dp=st.tuples(*[st.floats(-0.2, 0.2)] * 3),
    a=st.floats(-0.06, 0.06),
    b=st.floats(-0.06, 0.06),
    a_dot=st.floats(-0.1, 0.1),
)
def test_lqr_reduces_perturbation_on_nonlinear_model(balance, dp, a, b, a_dot):
    p_ref = np.array([0.0, 0.0, 1.0])
    balance.set_reference(p_ref)
    sim = QuadPoleSim(hover_state(p_ref + np.array(dp), a=a, b=b, a_dot=a_dot))
    x0 = np.linalg.norm(balance.deviation(sim.state())[:13])
    tilt_max = fly_balance(balance, sim, 4.0)
    x1 = np.linalg.norm(balance.deviation(sim.state())[:13])
    assert x1 < 0.1 * x0 + 1e-3
    assert tilt_max < POLE.cup_tilt_limit


def _yawed(s: ControlState, psi: float) -> ControlState:
    """``s`` turned by ``psi`` about the world z axis (vehicle, velocity, pole offsets)."""
    Rz = yaw_rotation(psi)
    c, si = math.cos(psi), math.sin(psi)
    return ControlState(
        s.t, Rz @ s.p, Rz @ s.v, Rz @ s.R, c * s.a - si * s.b, si * s.a + c * s.b,
        c * s.a_dot - si * s.b_dot, si * s.a_dot + c * s.b_dot, s.pole_attached,
    )  # fmt: skip


@settings(max_examples=30, deadline=None)
@given(
    psi=st.floats(-math.pi, math.pi),
    dp=st.tuples(*[st.floats(-0.3, 0.3)] * 3),
    dv=st.tuples(*[st.floats(-0.5, 0.5)] * 3),
    phi=st.tuples(*[st.floats(-0.2, 0.2)] * 3),
    ab=st.tuples(*[st.floats(-0.05, 0.05)] * 4),
    yaw_ref=st.floats(-0.3, 0.3),
)
def test_balance_is_the_same_at_every_heading(balance, psi, dp, dv, phi, ab, yaw_ref):
    """Symmetry: the vehicle, its pole and the reference all turned about z by psi get
    the same body rates and thrust (the hover model is linearised at yaw 0)."""
    from planner.models import rotation_from_vector

    p_ref = np.array([0.4, -0.2, 2.0])
    s = ControlState(0.0, p_ref + np.array(dp), np.array(dv), rotation_from_vector(phi), *ab)
    s.R = yaw_rotation(yaw_ref) @ s.R
    balance.set_reference(p_ref, yaw_ref)
    cmd = balance.compute(s)
    balance.set_reference(yaw_rotation(psi) @ p_ref, yaw_ref + psi)
    turned = balance.compute(_yawed(s, psi))
    assert turned.a_q == pytest.approx(cmd.a_q, abs=1e-9)
    np.testing.assert_allclose(turned.omega, cmd.omega, atol=1e-9)


def test_balance_holds_the_pole_facing_any_way(balance):
    """Nonlinear model, vehicle yawed 120 deg (set down by hand facing anywhere), pole
    and position perturbed: the balance settles it (it diverged with the world errors
    taken as body ones)."""
    psi = math.radians(120.0)
    p_ref = np.array([0.0, 0.0, 1.0])
    x0 = hover_state(p_ref + np.array([0.1, -0.05, 0.0]), a=0.03, b=-0.02)
    x0[6:15] = yaw_rotation(psi).ravel()
    sim = QuadPoleSim(x0)
    balance.set_reference(p_ref, psi)
    fly_balance(balance, sim, 4.0)
    s = sim.state()
    assert np.linalg.norm(s.p - p_ref) < 0.01 and math.hypot(s.a, s.b) < 0.005
    assert abs(math.remainder(s.yaw - psi, 2 * math.pi)) < 0.01


@settings(max_examples=50, deadline=None)
@given(
    dp=st.tuples(*[st.floats(-20.0, 20.0)] * 3),
    dv=st.tuples(*[st.floats(-20.0, 20.0)] * 3),
    a=st.floats(-0.6, 0.6),
    phi=st.tuples(*[st.floats(-1.0, 1.0)] * 3),
)
def test_saturation_respected(balance, dp, dv, a, phi):
    from planner.models import rotation_from_vector

    balance.set_reference(np.zeros(3))
    s = ControlState(0.0, np.array(dp), np.array(dv), rotation_from_vector(phi), a=a)
    cmd = balance.compute(s)
    assert VEHICLE.a_q_min <= cmd.a_q <= VEHICLE.a_q_max
    assert np.all(np.abs(cmd.omega) <= VEHICLE.omega_max)
    raw = saturate(1e3, np.array([0.0, 50.0, -50.0]), VEHICLE)
    assert raw.saturated and raw.a_q == VEHICLE.a_q_max and raw.omega[1] == VEHICLE.omega_max
    nan = saturate(float("nan"), np.zeros(3), VEHICLE)
    assert nan.saturated and math.isfinite(nan.a_q)


# --------------------------------------------------------------------------- throw


def _simulate_2d(ctl: ThrowController, s0: np.ndarray, feedback: bool) -> np.ndarray:
    """The 2D model (51)-(60) with the input lags, from ``s0``; the state at T."""
    v = VEHICLE
    taus = np.array([v.thrust_tau, v.rate_tau])
    x = np.concatenate([s0, [G, 0.0]])

    for k in range(ctl.N):
        if feedback:
            dx = np.concatenate([x[:7] - ctl.s_ref[k], x[7:] - ctl.u_ref[k]])
            u = ctl.u_cmd_ref[k] - ctl.K[k] @ dx
        else:
            u = ctl.u_cmd_ref[k]
        u = np.array(
            [np.clip(u[0], v.a_q_min, v.a_q_max), np.clip(u[1], -v.omega_max, v.omega_max)]
        )

        def f(z, u=u):
            return np.r_[throw_dynamics_2d(z[:7], z[7:], POLE.L), (u - z[7:]) / taus]

        for _ in range(5):
            x = rk4(f, x, DT / 5)
    return x[:7]


@settings(max_examples=3, deadline=None)
@given(
    dx=st.floats(-0.1, 0.1),
    dz=st.floats(-0.1, 0.1),
    dalpha=st.floats(-0.05, 0.05),
    dtheta=st.floats(-0.05, 0.05),
)
def test_tvlqr_rejects_initial_offset_better_than_open_loop(plan, balance, dx, dz, dalpha, dtheta):
    ctl = ThrowController(plan, VEHICLE, POLE.L, CONTROL.throw, DT, balance)
    s0 = np.array([dx, dz, 0.0, 0.0, dtheta, dalpha, 0.0])
    scale = np.array([1.0, 1.0, 0.3, 0.3, 0.1, 0.1, 0.3])  # m, m/s, rad, rad/s
    err_fb = np.linalg.norm((_simulate_2d(ctl, s0, True) - ctl.s_ref[-1]) / scale)
    err_ol = np.linalg.norm((_simulate_2d(ctl, s0, False) - ctl.s_ref[-1]) / scale)
    assert err_fb < 0.5 * err_ol
    assert err_fb < 0.5


def test_feedforward_alone_flies_the_plan_through_the_lag(plan, balance):
    """With the lag in the design, the feed-forward makes the lagged inputs fly the plan."""
    ctl = ThrowController(plan, VEHICLE, POLE.L, CONTROL.throw, DT, balance)
    naive = ThrowController(plan, VEHICLE, POLE.L, CONTROL.throw, DT, balance, model_lag=False)
    s_T = ctl.s_ref[-1]
    compensated = _simulate_2d(ctl, np.zeros(7), feedback=False)
    naive.lagged = True  # simulate through the same lag, but fly the raw plan inputs
    uncompensated = _simulate_2d(naive, np.zeros(7), feedback=False)
    assert np.linalg.norm(compensated[:2] - s_T[:2]) < np.linalg.norm(uncompensated[:2] - s_T[:2])
    assert np.linalg.norm(compensated[:2] - s_T[:2]) < 0.05


def test_throw_on_the_3d_model_releases_as_planned(plan, balance):
    """The full loop on f_qp with lags: release near T and near s_T (issue 4's criterion)."""
    ctl = ThrowController(plan, VEHICLE, POLE.L, CONTROL.throw, DT, balance)
    origin = np.array([0.3, -0.2, 1.5])
    sim = QuadPoleSim(hover_state(origin + [0.01, 0.01, -0.01], a=0.005))
    ctl.start(ControlState(0.0, origin, np.zeros(3), np.eye(3)))
    lag = InputLag(VEHICLE.rate_tau, VEHICLE.thrust_tau)
    release = None
    while release is None and sim.t < plan.T + 0.2:
        s = sim.state()
        lag.advance(s.t)
        cmd = ctl.compute(s.t, s, lag.a_q, lag.omega)
        assert VEHICLE.a_q_min <= cmd.a_q <= VEHICLE.a_q_max
        lag.command(s.t, cmd)
        release = sim.step(cmd.a_q, cmd.omega)
    assert release is not None and abs(release - plan.T) <= 0.1
    err = plan_to_2d(sim.state(), origin, POLE.L) - plan.final_state()
    assert abs(err[0]) <= 0.05 and abs(err[1]) <= 0.05
    assert math.hypot(err[2], err[3]) <= 0.15
    assert abs(err[4]) <= 0.05 and abs(err[5]) <= 0.05 and abs(err[6]) <= 0.25
    assert abs(sim.x[1] - origin[1]) < 0.02  # lateral position held


# --------------------------------------------------------------------------- recovery


@settings(max_examples=20, deadline=None)
@given(
    p0=st.tuples(*[st.floats(-2, 2)] * 3),
    v0=st.tuples(*[st.floats(-6, 6)] * 3),
    a0=st.tuples(*[st.floats(-10, 10)] * 3),
    T=st.floats(0.5, 3.0),
)
def test_quintic_meets_its_boundary_conditions(p0, v0, a0, T):
    p1 = np.array(p0) + 1.0
    q = Quintic.fit(p0, v0, a0, p1, T)
    p, v, a = q.at(0.0)
    assert np.allclose(p, p0) and np.allclose(v, v0) and np.allclose(a, a0, atol=1e-9)
    p, v, a = q.at(T - 1e-9)
    assert np.allclose(p, p1, atol=1e-6) and np.allclose(v, 0, atol=1e-5)


def _release_of_plan(plan, origin):
    s_T = plan.final_state()
    x_q, z_q, vx, vz, theta, alpha, alpha_dot = s_T
    L = POLE.L
    a = L * math.sin(alpha)
    a_dot = L * math.cos(alpha) * alpha_dot
    p_q = origin + np.array([x_q, 0.0, z_q])
    v_q = np.array([vx, 0.0, vz])
    acc = np.array([4.48 * math.sin(theta), 0.0, 4.48 * math.cos(theta) - G])
    return p_q, v_q, acc, attached_to_free(p_q, v_q, a, 0.0, a_dot, 0.0, L)


@pytest.mark.parametrize("back_off", [0.5, 1.0])
def test_recovery_keeps_clear_of_the_predicted_pole(plan, back_off):
    cfg = dataclasses.replace(RecoverConfig(), back_off_m=back_off)
    p_q, v_q, acc, s_p = _release_of_plan(plan, np.array([0.0, 0.0, 1.5]))
    traj, c = plan_recovery(p_q, v_q, acc, s_p, cfg, POLE)
    assert c >= cfg.clearance_m
    t_pole, s_pole = predict_pole(s_p, POLE, cfg.predict_s)
    d = [
        segment_distance(traj.at(t)[0], s[0:3], s[6:9], POLE.L)
        for t, s in zip(t_pole, s_pole, strict=True)
    ]
    first = next(i for i, di in enumerate(d) if di >= cfg.clearance_m)
    assert np.all(np.diff(d[: first + 1]) >= 0)  # separating from the release on
    assert min(d[first:]) >= cfg.clearance_m  # and clear ever after
    assert traj.peak_acceleration() <= 1.3 * cfg.decel_max + np.linalg.norm(acc)


def test_pole_prediction_is_rk4_of_the_planner_model_until_it_lands(plan):
    """The recovery's pole prediction is the planner's (23)-(25) and ends on the floor."""
    _, _, _, s_p = _release_of_plan(plan, np.array([0.0, 0.0, 1.5]))
    t, pred = predict_pole(s_p, POLE, 0.5)
    assert np.allclose(np.diff(t), 0.02)
    x = np.asarray(s_p, dtype=float)
    for k in range(1, len(t)):
        for _ in range(2):
            x = rk4(lambda z: pole_free_flight(z, POLE.L, POLE.mass, POLE.c_z, POLE.c_xy,
                                               POLE.c_rot), x, 0.01)  # fmt: skip
            x[6:9] /= np.linalg.norm(x[6:9])
        assert np.allclose(pred[k], x, atol=1e-6)
    t_long, long = predict_pole(s_p, POLE, 5.0)
    lowest = long[:, 2] - POLE.L * np.abs(long[:, 8])
    assert t_long[-1] < 5.0 and lowest[-1] < 0.05 and np.all(lowest[:-1] > -1e-9)


def test_recovery_controller_brings_the_vehicle_to_rest(plan):
    """From the release state (pitched, 5.5 m/s up) to hover at the target, no pole."""
    origin = np.array([0.0, 0.0, 1.5])
    p_q, v_q, acc, s_p = _release_of_plan(plan, origin)
    traj, _ = plan_recovery(p_q, v_q, acc, s_p, RecoverConfig(), POLE)
    ctl = RecoveryController(VEHICLE, CONTROL.recover)
    x = hover_state(p_q, v=v_q)
    theta = plan.final_state()[4]
    x[6:15] = np.array(
        [[math.cos(theta), 0, math.sin(theta)], [0, 1, 0], [-math.sin(theta), 0, math.cos(theta)]]
    ).ravel()
    sim = QuadPoleSim(x, pole=False)
    sim.act = np.array([4.48, 0.0, 2.5, 0.0])
    max_err = 0.0
    while sim.t < traj.T + 2.0:
        s = sim.state()
        s.pole_attached = False
        p_ref, v_ref, a_ref = traj.at(s.t)
        cmd = ctl.compute(s, p_ref, v_ref, a_ref)
        assert VEHICLE.a_q_min <= cmd.a_q <= VEHICLE.a_q_max
        sim.step(cmd.a_q, cmd.omega, substeps=5)
        max_err = max(max_err, float(np.linalg.norm(sim.x[0:3] - p_ref)))
    assert np.linalg.norm(sim.x[0:3] - traj.p1) < 0.05
    assert np.linalg.norm(sim.x[3:6]) < 0.05
    assert max_err < 0.5


_rotvec = st.lists(st.floats(-3.1, 3.1), min_size=3, max_size=3).map(np.array)


@settings(max_examples=300, deadline=None)
@given(_rotvec, _rotvec, st.floats(0.0, 1e-3))
def test_rotation_error_matches_scipy(phi_ref, phi, scale):
    """The written-out rotation vector is scipy's (every quaternion branch, tiny angles)."""
    from scipy.spatial.transform import Rotation

    from flightstack.control.state import rotation_error

    R_ref = Rotation.from_rotvec(phi_ref).as_matrix()
    for d in (phi, phi * scale):  # large and nearly-zero errors
        R = R_ref @ Rotation.from_rotvec(d).as_matrix()
        want = Rotation.from_matrix(R_ref.T @ R).as_rotvec()
        np.testing.assert_allclose(rotation_error(R, R_ref), want, atol=1e-12)


_any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=300, deadline=None)
@given(_any_float, st.lists(_any_float, min_size=3, max_size=3))
def test_saturate_is_np_clip(a_q, omega):
    """The float version clips exactly like np.clip, flags the same, never passes NaN."""
    cmd = saturate(a_q, np.array(omega), VEHICLE)
    a = float(np.clip(a_q, VEHICLE.a_q_min, VEHICLE.a_q_max))
    w = np.clip(np.array(omega), -VEHICLE.omega_max, VEHICLE.omega_max)
    if not (math.isfinite(a) and np.all(np.isfinite(w))):
        assert cmd.a_q == G and not np.any(cmd.omega) and cmd.saturated
        return
    assert cmd.a_q == a and np.array_equal(cmd.omega, w)
    assert cmd.saturated == (a != a_q or bool(np.any(w != np.array(omega))))


@settings(max_examples=12, deadline=None)
@given(jitter=st.floats(-0.5 * DT, 0.5 * DT, exclude_max=True), lag_a_q=st.floats(1.0, 15.0))
def test_release_tick_near_T_cuts_the_thrust_whatever_its_jitter(plan, balance, jitter, lag_a_q):
    """Real-time ticks land anywhere near T; the one nearest T must cut to a_q_min.

    (Solving for a command that acts only h -> 0 before T divided by ~0 and once
    sent 6.5 m/s^2 instead of a_q_min, holding the pole on 20 ms too long.)
    """
    ctl = ThrowController(plan, VEHICLE, POLE.L, CONTROL.throw, DT, balance)
    origin = np.zeros(3)
    ctl.start(ControlState(0.0, origin, np.zeros(3), np.eye(3)))
    s = QuadPoleSim(hover_state(origin)).state()
    assert ctl.release_thrust(plan.T + jitter, s, lag_a_q) == VEHICLE.a_q_min
    u = ctl.release_thrust(plan.T - DT + jitter, s, lag_a_q)  # the tick before: solved
    assert u is not None and VEHICLE.a_q_min <= u <= VEHICLE.a_q_max and math.isfinite(u)


@settings(max_examples=12, deadline=None)
@given(k=st.integers(1, 240), jitter=st.floats(-0.49 * DT, 0.49 * DT))
def test_throw_reference_follows_time_not_the_tick_count(plan, balance, k, jitter):
    """A real-time tick k lands at k dt + jitter: it reads tick k's plan, moved by jitter.

    (Taking the floor made a tick 0.1 ms early read tick k - 1, 5 cm of z at 5.5 m/s.)
    """
    ctl = ThrowController(plan, VEHICLE, POLE.L, CONTROL.throw, DT, balance)
    t = k * DT + jitter
    assert ctl.index(t) == k
    ref = ctl.reference(t)
    side = ctl.s_ref[k + 1] if jitter > 0 else ctl.s_ref[k - 1]
    assert np.allclose(ref, ctl.s_ref[k] + abs(jitter) / DT * (side - ctl.s_ref[k]), atol=1e-12)
    assert np.allclose(ctl.reference(k * DT), ctl.s_ref[k], atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(
    v0=st.tuples(*[st.floats(-8, 8)] * 3),
    a0=st.tuples(*[st.floats(-20, 20)] * 3),
    T=st.floats(0.3, 3.0),
)
def test_recovery_stop_is_where_the_eased_velocity_takes_it(v0, a0, T):
    """stop_offset = the integral of the cubic velocity profile it describes; that
    profile never turns round, so the stop is never behind the start; a0 = 0 gives
    the constant-deceleration point v0 T / 2."""
    v0, a0 = np.array(v0), np.array(a0)
    d = stop_offset(v0, a0, T)
    assert np.allclose(stop_offset(v0, np.zeros(3), T), 0.5 * v0 * T)
    cap = 3.0 * np.abs(v0) / T
    a = np.where(a0 * v0 < 0, np.clip(a0, -cap, cap), a0)
    s_ = np.linspace(0.0, 1.0, 2001)[:, None]
    v = (1 - s_) ** 2 * (v0 * (1 + 2 * s_) + a * T * s_)
    assert np.allclose(np.trapezoid(v, dx=T / 2000, axis=0), d, atol=1e-5 * (1 + np.abs(d)))
    braking = a0 * v0 < 0
    assert np.all((v * np.sign(v0) >= -1e-9)[:, braking])  # never flown back
    assert np.all(d[braking] * v0[braking] >= -1e-12)


def test_recovery_after_the_throw_stops_lower_without_flying_back(plan):
    """The cut thrust already decelerates the climb at about g: the stop uses it."""
    p_q, v_q, acc, _ = _release_of_plan(plan, np.array([0.0, 0.0, 1.5]))
    cfg = RecoverConfig()
    traj, _ = plan_recovery(p_q, v_q, acc, None, cfg, POLE)
    climb = traj.p1[2] - p_q[2]
    assert acc[2] < 0 and climb < 0.5 * v_q[2] * traj.T - 0.3  # below the old v0 T / 2
    vz = np.array([traj.at(t)[1][2] for t in np.linspace(0.0, traj.T, 200)])
    assert np.all(vz >= -1e-6)  # up to rest, never back down


# --------------------------------------------------------------------------- heading


def _turn_pole(s_p: np.ndarray, psi: float) -> np.ndarray:
    """A free pole state (p, v, n, Omega) turned by psi about the world z axis."""
    Rz = yaw_rotation(psi)
    return np.concatenate([Rz @ np.asarray(s_p[i : i + 3]) for i in range(0, 12, 3)])


@settings(max_examples=8, deadline=None)
@given(
    psi=st.floats(-math.pi, math.pi),
    k=st.integers(0, 240),
    dp=st.tuples(*[st.floats(-0.1, 0.1)] * 3),
    phi=st.tuples(*[st.floats(-0.1, 0.1)] * 3),
    ab=st.tuples(*[st.floats(-0.03, 0.03)] * 4),
)
def test_a_throw_along_any_heading_is_the_same_throw(plan, balance, psi, k, dp, phi, ab):
    """Symmetry: the world turned by psi about z, the origin with it, and a throw
    controller made for the heading psi see the same 2D state and command the same
    body rates and thrust as the throw along +x."""
    from planner.models import rotation_from_vector

    origin = np.array([0.5, -1.0, 2.0])
    t_rel = k * DT
    ref = plan.state_at(t_rel)
    th = ref[4]
    R = rotation_from_vector(phi) @ np.array(
        [[math.cos(th), 0, math.sin(th)], [0, 1, 0], [-math.sin(th), 0, math.cos(th)]]
    )
    p = origin + np.array([ref[0], 0.0, ref[1]]) + np.array(dp)
    s = ControlState(0.0, p, np.array([ref[2], 0.0, ref[3]]), R, *ab)
    turned = _yawed(s, psi)
    Rz = yaw_rotation(psi)
    along_x = ThrowController(plan, VEHICLE, POLE.L, CONTROL.throw, DT, balance)
    along_psi = ThrowController(plan, VEHICLE, POLE.L, CONTROL.throw, DT, balance, heading=psi)
    start = ControlState(0.0, origin, np.zeros(3), np.eye(3))
    along_x.start(start)
    along_psi.start(_yawed(start, psi))
    np.testing.assert_allclose(along_psi.origin, Rz @ origin, atol=1e-12)
    np.testing.assert_allclose(
        plan_to_2d(turned, Rz @ origin, POLE.L, psi), plan_to_2d(s, origin, POLE.L), atol=1e-9
    )
    a, b = along_x.compute(t_rel, s), along_psi.compute(t_rel, turned)
    assert b.a_q == pytest.approx(a.a_q, abs=1e-9)
    np.testing.assert_allclose(b.omega, a.omega, atol=1e-9)


@pytest.mark.parametrize("deg", [90.0, -135.0])
def test_the_recovery_backs_off_against_the_heading(plan, deg):
    psi = math.radians(deg)
    Rz = yaw_rotation(psi)
    p_q, v_q, acc, s_p = _release_of_plan(plan, np.array([0.0, 0.0, 1.5]))
    ref, c_ref = plan_recovery(p_q, v_q, acc, s_p, RecoverConfig(), POLE)
    traj, c = plan_recovery(
        Rz @ p_q, Rz @ v_q, Rz @ acc, _turn_pole(s_p, psi), RecoverConfig(), POLE, psi
    )
    assert c == pytest.approx(c_ref, abs=1e-6)
    np.testing.assert_allclose(traj.p1, Rz @ ref.p1, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(
    n_steps=st.integers(1, 6),
    seed=st.integers(0, 2**32 - 1),
    dt=st.floats(0.001, 0.05),
)
def test_c2d_of_a_stack_is_c2d_of_each(n_steps, seed, dt):
    # the throw controller discretises its time-varying model's steps in one call
    from flightstack.control.lqr import c2d

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n_steps, 5, 5)) * 3.0
    B = rng.normal(size=(n_steps, 5, 2))
    Ad, Bd = c2d(A, B, dt)
    assert Ad.shape == (n_steps, 5, 5) and Bd.shape == (n_steps, 5, 2)
    for k in range(n_steps):
        ad, bd = c2d(A[k], B[k], dt)
        np.testing.assert_allclose(Ad[k], ad, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(Bd[k], bd, rtol=1e-12, atol=1e-14)
    # a pure integrator's exact discretisation: x+ = x + B u dt
    Ad0, Bd0 = c2d(np.zeros((n_steps, 5, 5)), B, dt)
    np.testing.assert_allclose(Ad0, np.broadcast_to(np.eye(5), Ad0.shape), atol=1e-15)
    np.testing.assert_allclose(Bd0, B * dt, rtol=1e-12)


def test_throw_gains_are_the_linearisation_at_each_step(plan, balance):
    # the batched design against one step linearised and discretised by hand
    import casadi as ca

    from flightstack.control.lqr import c2d, tvlqr

    ctl = ThrowController(plan, VEHICLE, POLE.L, CONTROL.throw, DT, balance)
    w, taus = CONTROL.throw, np.array([VEHICLE.thrust_tau, VEHICLE.rate_tau])
    s, lag, u = ca.SX.sym("s", 7), ca.SX.sym("w", 2), ca.SX.sym("u", 2)
    x = ca.vertcat(s, lag)
    f = ca.vertcat(throw_dynamics_2d(s, lag, POLE.L), (u - lag) / ca.DM(taus))
    jac = ca.Function("j", [x, u], [ca.jacobian(f, x), ca.jacobian(f, u)])
    As, Bs = [], []
    for k in range(ctl.N):
        A, B = (np.asarray(m) for m in jac(np.r_[ctl.s_ref[k], ctl.u_ref[k]], ctl.u_cmd_ref[k]))
        Ad, Bd = c2d(A, B, DT)
        As.append(Ad)
        Bs.append(Bd)
    Q = np.diag([w.x, w.z, w.vx, w.vz, w.theta, w.alpha, w.alpha_dot, 0.0, 0.0])
    K = tvlqr(As, Bs, Q, np.diag([w.thrust, w.rate]), w.final_scale * Q)
    np.testing.assert_allclose(ctl.K, K, rtol=1e-10, atol=1e-10)
