"""Property tests of planner/models.py (equation numbers of the seed's appendix)."""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import IntegrationWarning, quad, solve_ivp

from planner import models as m

L, MASS = 0.62, 0.02
finite = st.floats(-3.0, 3.0, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    nv = np.linalg.norm(v)
    return v / nv if nv > 1e-3 else np.array([0.0, 0.0, 1.0])


@st.composite
def pole_states(draw, axial: bool = False):
    """Free-flight states s_p = (p, v, n, Omega) with Omega normal to n unless ``axial``."""
    p, v = draw(vec3), draw(vec3)
    n = unit(draw(vec3))
    om = draw(vec3)
    if not axial:
        om = om - np.dot(om, n) * n
    return np.concatenate([p, v, n, om])


def flight(s0, T=1.0, **drag):
    f = lambda t, s: m.pole_free_flight(s, L, MASS, **drag)  # noqa: E731
    return solve_ivp(f, (0, T), s0, method="DOP853", rtol=1e-11, atol=1e-12, t_eval=[0, T / 2, T])


# --------------------------------------------------------------------------- free flight


@settings(max_examples=12, deadline=None)
@given(pole_states())
def test_free_flight_without_drag_conserves_energy_momentum_and_unit_axis(s0):
    """Without drag, (23)-(25) conserve energy, the spin angular momentum
    Theta (1 - n n^T) Omega about the centre (9), and L_z about the origin
    (gravity's torque about the origin has no z part); |n| stays 1."""
    sol = flight(s0)
    E0 = m.pole_free_energy(s0, L, MASS)
    H0 = m.pole_free_angular_momentum(s0, L, MASS)
    spin0 = H0 - MASS * np.cross(s0[0:3], s0[3:6])
    for s in sol.y.T[1:]:
        assert m.pole_free_energy(s, L, MASS) == pytest.approx(E0, rel=1e-9, abs=1e-10)
        H = m.pole_free_angular_momentum(s, L, MASS)
        spin = H - MASS * np.cross(s[0:3], s[3:6])
        np.testing.assert_allclose(spin, spin0, atol=1e-10)
        assert H[2] == pytest.approx(H0[2], abs=1e-10)
        assert np.linalg.norm(s[6:9]) == pytest.approx(1.0, abs=1e-9)


@settings(max_examples=8, deadline=None)
@given(pole_states(axial=True))
def test_free_flight_conserves_axial_rate_and_energy_with_axial_component(s0):
    """The model keeps n . Omega (18) even with drag; the axial rate carries no energy (37),
    so energy is still conserved without drag."""
    sol = flight(s0, T=0.5, c_z=0.01, c_xy=0.05, c_rot=0.05)
    k0 = np.dot(s0[6:9], s0[9:12])
    for s in sol.y.T[1:]:
        assert np.dot(s[6:9], s[9:12]) == pytest.approx(k0, abs=1e-8)
    sol = flight(s0, T=0.5)
    E0 = m.pole_free_energy(s0, L, MASS)
    assert m.pole_free_energy(sol.y[:, -1], L, MASS) == pytest.approx(E0, rel=1e-9, abs=1e-10)


@settings(max_examples=50, deadline=None)
@given(pole_states(), st.floats(0.0, 0.05), st.floats(0.0, 0.05), st.floats(0.001, 0.05))
def test_drag_torque_has_no_component_along_n_and_dissipates(s0, c_z, c_xy, c_rot):
    v, n, om = s0[3:6], s0[6:9], s0[9:12]
    F_z, F_xy, M = m.drag(v, n, om, L, c_z, c_xy, c_rot)
    scale = c_rot * (np.linalg.norm(v) + L * np.linalg.norm(om)) ** 2 * L**2 + 1e-15
    assert abs(np.dot(M, n)) <= 1e-12 * scale
    # Drag removes energy: the power of force and torque is never positive.
    assert np.dot(F_z + F_xy, v) + np.dot(M, om) <= 1e-12
    np.testing.assert_allclose(np.cross(F_z, n), 0.0, atol=1e-15)  # (10) acts along n
    assert abs(np.dot(F_xy, n)) <= 1e-12 * scale * (c_xy + 1e-3) / c_rot  # (11) normal to n


def _reference_drag(v, n, om):
    """(11) and (15) with c = 1 by scipy's adaptive quad, split at the slowest point."""
    w = np.cross(om, n)
    v_perp = v - np.dot(v, n) * n
    xs = -np.dot(v, w) / np.dot(w, w) if np.dot(w, w) > 0 else 0.0
    pts = [xs] if -L < xs < L else None

    def integral(fun):
        kw = {"points": pts, "epsabs": 1e-15, "epsrel": 1e-13, "limit": 200}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", IntegrationWarning)
            return np.array([quad(lambda x, i=i: fun(x)[i], -L, L, **kw)[0] for i in range(3)])

    F = integral(lambda x: np.linalg.norm(v_perp + x * w) * (v_perp + x * w))
    M = integral(lambda x: np.cross(x * n, np.linalg.norm(v + x * w) * (v + x * w)))
    return -F, -M


def _drag_case(rng, kink: bool):
    n = unit(rng.normal(size=3))
    om = 3 * rng.normal(size=3)
    om -= np.dot(om, n) * n
    if kink:  # a point of the pole moves purely axially: |x| x kink of (11) inside
        v = rng.normal() * n - rng.uniform(-L, L) * np.cross(om, n)
    else:
        v = 3 * rng.normal(size=3)
    return v, n, om


def test_drag_quadrature_accuracy():
    """Split Gauss-Legendre of models.drag against scipy quad: the numbers in models.py."""
    rng = np.random.default_rng(7)
    errs = []
    for i in range(60):
        v, n, om = _drag_case(rng, kink=i % 2 == 0)
        _, F, M = m.drag(v, n, om, L, 0.0, 1.0, 1.0)
        rF, rM = _reference_drag(v, n, om)
        errs.append(
            max(
                np.linalg.norm(F - rF) / np.linalg.norm(rF),
                np.linalg.norm(M - rM) / np.linalg.norm(rM),
            )
        )
    errs = np.array(errs)
    assert np.median(errs) < 1e-6
    assert errs.max() < 5e-5
    # A kink exactly at a zero-speed point with no axial flow is integrated exactly.
    n, om = np.array([0.0, 0.0, 1.0]), np.array([0.0, 2.0, 0.0])
    v = -0.2 * np.cross(om, n)
    _, F, M = m.drag(v, n, om, L, 0.0, 1.0, 1.0)
    rF, rM = _reference_drag(v, n, om)
    np.testing.assert_allclose(F, rF, rtol=1e-10, atol=1e-14)


@settings(max_examples=20, deadline=None)
@given(pole_states(), st.floats(0.0, 0.05), st.floats(0.0, 0.05), st.floats(0.0, 0.05))
def test_free_flight_casadi_equals_numpy(s0, c_z, c_xy, c_rot):
    x = ca.SX.sym("x", 12)
    f = ca.Function("f", [x], [m.pole_free_flight(x, L, MASS, c_z, c_xy, c_rot)])
    np.testing.assert_allclose(
        np.asarray(f(s0)).ravel(),
        m.pole_free_flight(s0, L, MASS, c_z, c_xy, c_rot),
        rtol=1e-9,
        atol=1e-12,
    )


# --------------------------------------------------------------------------- on the vehicle

angles = st.floats(-1.2, 1.2)
rates = st.floats(-4.0, 4.0)
thrusts = st.floats(1.0, 20.0)


def rot_y(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def planar_s_qp(s2d) -> np.ndarray:
    x, z, vx, vz, th, al, ald = s2d
    a = L * np.sin(al)
    a_dot = L * np.cos(al) * ald
    return np.concatenate([[x, 0.0, z, vx, 0.0, vz], rot_y(th).ravel(), [a, 0.0, a_dot, 0.0]])


states_2d = st.tuples(finite, finite, finite, finite, angles, angles, rates).map(np.array)
inputs_2d = st.tuples(thrusts, rates).map(np.array)


@settings(max_examples=50, deadline=None)
@given(states_2d, inputs_2d)
def test_3d_model_with_b_zero_is_the_2d_model(s2d, u2d):
    """f_qp (49) with b = 0, R = R_y(theta), Omega = (0, Omega_y, 0) gives (51)-(60):
    a = L sin(alpha) so alpha'' = (a'' + L sin(alpha) alpha'^2) / (L cos(alpha))."""
    d3 = m.f_qp(planar_s_qp(s2d), np.array([u2d[0], 0.0, u2d[1], 0.0]), L)
    d2 = m.throw_dynamics_2d(s2d, u2d, L)
    al, ald = s2d[5], s2d[6]
    np.testing.assert_allclose(d3[[0, 2, 3, 5]], d2[[0, 1, 2, 3]], atol=1e-12)
    np.testing.assert_allclose(d3[[1, 4, 16, 18]], 0.0, atol=1e-12)  # stays in the plane
    R_dot = d3[6:15].reshape(3, 3)
    dR = np.array(
        [[-np.sin(s2d[4]), 0, np.cos(s2d[4])], [0, 0, 0], [-np.cos(s2d[4]), 0, -np.sin(s2d[4])]]
    )
    np.testing.assert_allclose(R_dot, dR * d2[4], atol=1e-12)  # theta' = Omega_y
    assert d3[15] == pytest.approx(L * np.cos(al) * ald, abs=1e-12)  # a' from alpha'
    alpha_ddot = (d3[17] + L * np.sin(al) * ald**2) / (L * np.cos(al))
    assert alpha_ddot == pytest.approx(d2[6], rel=1e-9, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(states_2d, inputs_2d)
def test_normal_force_64_is_projection_63_of_61_62(s2d, u2d):
    assert m.normal_force_2d(s2d, u2d, L, MASS) == pytest.approx(
        m.normal_force_projection_2d(s2d, u2d, L, MASS), rel=1e-10, abs=1e-12
    )


@settings(max_examples=100, deadline=None)
@given(states_2d, inputs_2d)
def test_normal_force_3d_equals_64_in_the_plane(s2d, u2d):
    u3 = np.array([u2d[0], 0.0, u2d[1], 0.0])
    assert m.normal_force_3d(planar_s_qp(s2d), u3, L, MASS) == pytest.approx(
        m.normal_force_2d(s2d, u2d, L, MASS), rel=1e-9, abs=1e-12
    )


def test_normal_force_at_the_seed_release_vanishes_for_its_half_length():
    s_T = np.array([1.5, 2.0, 0.3, 5.5, -0.48, 0.48, 2.5])
    u_T = np.array([4.48, 2.5])
    L_T = m.release_half_length(s_T, u_T)
    assert L_T == pytest.approx(0.6208, abs=1e-4)
    assert m.normal_force_2d(s_T, u_T, L_T) == pytest.approx(0.0, abs=1e-12)
    a_T = m.release_thrust(s_T, 0.62)
    assert m.normal_force_2d(s_T, np.array([a_T, 2.5]), 0.62) == pytest.approx(0.0, abs=1e-12)


def _euler_lagrange_residual():
    """Residual of (45)-(46) for the Lagrangian (44) with q'' from (47)-(48), by CasADi AD."""
    q, qd = ca.SX.sym("q", 2), ca.SX.sym("qd", 2)
    p_q, v_q, acc = ca.SX.sym("p_q", 3), ca.SX.sym("v_q", 3), ca.SX.sym("acc", 3)
    lag = m.pole_lagrangian(q, qd, p_q, v_q, L, MASS)
    dL_dqd = ca.gradient(lag, qd)
    dL_dq = ca.gradient(lag, q)
    a_dd, b_dd = m.pole_attached_accel(q[0], q[1], qd[0], qd[1], acc, L)
    qdd = ca.vertcat(a_dd, b_dd)
    z = ca.vertcat(q, qd, p_q, v_q)
    zdot = ca.vertcat(qd, qdd, v_q, acc)
    ddt = ca.jtimes(dL_dqd, z, zdot)  # total time derivative along the motion
    res = ddt - dL_dq
    # Scale: the size of the inertial term, so the tolerance is relative.
    scale = ca.norm_2(ca.jtimes(dL_dqd, qd, qdd)) + ca.norm_2(dL_dq) + 1e-12
    return ca.Function("el", [q, qd, p_q, v_q, acc], [res, scale])


_EL = _euler_lagrange_residual()


@settings(max_examples=100, deadline=None)
@given(
    st.floats(0.0, 0.85 * L),
    st.floats(-np.pi, np.pi),
    st.tuples(rates, rates),
    vec3,
    vec3,
    st.tuples(st.floats(-15, 15), st.floats(-15, 15), st.floats(-15, 15)),
)
def test_47_48_satisfy_euler_lagrange_of_44(r, phi, qd, p_q, v_q, acc):
    q = np.array([r * np.cos(phi), r * np.sin(phi)])
    res, scale = _EL(q, np.array(qd), p_q, v_q, np.array(acc))
    assert float(ca.norm_2(res)) <= 1e-9 * float(scale)


def _reduced_f(x13, u4):
    """f_qp on the hover-reduced state (p, v, phi, a, b, a', b') with R = exp([phi]x)."""
    R = m.rotation_from_vector(x13[6:9])
    s = np.concatenate([x13[0:6], R.ravel(), x13[9:13]])
    d = m.f_qp(s, u4, L)
    R_dot = d[6:15].reshape(3, 3)
    W = R.T @ R_dot  # = [Omega]x; phi' = Omega to first order about hover
    omega = np.array([W[2, 1], W[0, 2], W[1, 0]])
    return np.concatenate([d[0:6], omega, d[15:19]])


def test_hover_linearization_matches_central_differences():
    A, B = m.hover_linearization(L)
    x0, u0 = np.zeros(13), np.array([m.G, 0.0, 0.0, 0.0])
    eps = 1e-6
    A_fd = np.column_stack(
        [
            (_reduced_f(x0 + eps * e, u0) - _reduced_f(x0 - eps * e, u0)) / (2 * eps)
            for e in np.eye(13)
        ]
    )
    B_fd = np.column_stack(
        [
            (_reduced_f(x0, u0 + eps * e) - _reduced_f(x0, u0 - eps * e)) / (2 * eps)
            for e in np.eye(4)
        ]
    )
    np.testing.assert_allclose(A, A_fd, atol=1e-6)
    np.testing.assert_allclose(B, B_fd, atol=1e-6)
    np.testing.assert_allclose(_reduced_f(x0, u0), 0.0, atol=1e-12)  # hover is an equilibrium


def test_hover_linearization_is_controllable():
    A, B = m.hover_linearization(L)
    C = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(13)])
    assert np.linalg.matrix_rank(C) == 13


@settings(max_examples=30, deadline=None)
@given(states_2d)
def test_attached_to_free_is_continuous(s2d):
    """The release state: position (26), velocity (29), axis (27), Omega = n x n' (43)."""
    s_qp = planar_s_qp(s2d)
    a, b, ad, bd = s_qp[15:19]
    sp = m.attached_to_free(s_qp[0:3], s_qp[3:6], a, b, ad, bd, L)
    x, z, vx, vz, _th, al, ald = s2d
    np.testing.assert_allclose(sp[0:3], [x + L * np.sin(al), 0.0, z + L * np.cos(al)], atol=1e-12)
    np.testing.assert_allclose(
        sp[3:6], [vx + L * np.cos(al) * ald, 0.0, vz - L * np.sin(al) * ald], atol=1e-12
    )
    np.testing.assert_allclose(sp[9:12], [0.0, ald, 0.0], atol=1e-12)  # alpha is a y-rotation
    # n' = Omega x n (25) reproduces the attached pole's axis rate.
    n_dot = np.array([np.cos(al) * ald, 0.0, -np.sin(al) * ald])
    np.testing.assert_allclose(np.cross(sp[9:12], sp[6:9]), n_dot, atol=1e-12)
