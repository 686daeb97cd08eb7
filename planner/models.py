"""The seed's equations: pole free flight, pole on the vehicle, the 2D throw model.

Equation numbers refer to ``shared/reference/pole-acrobatics-online-appendix.md``.
Frames: inertial ``I`` is x forward, y left, z up, gravity ``-g e_z``; body ``B``
is FLU with z along thrust. ``n`` points from the vehicle to the pole's centre.

Every function takes numpy arrays *or* CasADi symbols (SX/MX) and returns the
same kind, so the planner's optimal control problem, the SITL's physics and the
estimator's Jacobians all use this one definition. Vectors are 3-element numpy
arrays or 3x1 CasADi columns; state vectors are flat.

State layouts
-------------
- pole free flight ``s_p`` (24): ``(p_p, v_p, n, Omega_p)``, 12 values.
- vehicle + pole ``s_qp`` (50): ``(p_q, v_q, R (row-major, 9), a, b, a_dot, b_dot)``,
  22 values; input ``u_q = (a_q, Omega_x, Omega_y, Omega_z)`` (FLU body rates).
- 2D throw model: ``s = (x_q, z_q, vx_q, vz_q, theta, alpha, alpha_dot)``,
  input ``u = (a_q, Omega_y)``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

G = 9.81  #: gravity, m/s^2

# Drag integrals (10), (11), (15): the integrand |v(xi)| v(xi) is smooth in xi
# except near xi*, the point of the pole whose speed is smallest (where it is
# zero the integrand has a |x| x kink). Splitting [-L, L] at xi* and using
# Gauss-Legendre on each part makes a kink at xi* harmless. Measured against
# scipy's adaptive quad on random states (tests/planner/test_models.py::
# test_drag_quadrature_accuracy): with 6 nodes per part the median relative
# error is ~1e-7 and the worst ~2e-5; the worst are states whose slowest point
# moves slowly but not at zero speed (a nearly singular sqrt), where GL converges
# only algebraically (8 nodes: 4e-6, 12: 3e-7). That is far below the
# uncertainty of the drag coefficients themselves.
GL_NODES = 6
_GL_X, _GL_W = np.polynomial.legendre.leggauss(GL_NODES)


def _is_sym(*xs) -> bool:
    return any(isinstance(x, ca.SX | ca.MX | ca.DM) for x in xs)


def _lib(*xs):
    return ca if _is_sym(*xs) else np


def _vec(*xs):
    """Stack scalars/vectors into one column (CasADi) or flat array (numpy)."""
    if _is_sym(*xs):
        return ca.vertcat(*xs)
    return np.concatenate([np.atleast_1d(np.asarray(x, dtype=float)).ravel() for x in xs])


def _cross(a, b):
    return ca.cross(a, b) if _is_sym(a, b) else np.cross(a, b)


def _dot(a, b):
    return ca.dot(a, b) if _is_sym(a, b) else float(np.dot(a, b))


def _norm(a):
    return ca.norm_2(a) if _is_sym(a) else float(np.linalg.norm(a))


def _part(x, i, j):
    """Elements i..j-1 of a flat state."""
    return x[i:j]


def skew(w):
    """[w]x such that skew(w) @ v = w x v."""
    if _is_sym(w):
        return ca.vertcat(
            ca.horzcat(0, -w[2], w[1]), ca.horzcat(w[2], 0, -w[0]), ca.horzcat(-w[1], w[0], 0)
        )
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


# --------------------------------------------------------------------------- pole


def pole_inertia(mass, L):
    """Theta = m_p L^2 / 3, eq. (1)."""
    return mass * L**2 / 3.0


def pole_inertia_tensor(n, mass, L):
    """Inertia in the inertial frame, Theta (1 - n n^T), eq. (9)."""
    if _is_sym(n):
        return pole_inertia(mass, L) * (ca.DM.eye(3) - ca.mtimes(n, n.T))
    n = np.asarray(n, dtype=float)
    return pole_inertia(mass, L) * (np.eye(3) - np.outer(n, n))


def point_velocity(v, omega, n, xi):
    """Velocity of the pole point at distance xi from the centre, eq. (12)."""
    return v + xi * _cross(omega, n)


def drag(v, n, omega, L, c_z, c_xy, c_rot):
    """Drag forces (10), (11) and torque (15) on the pole.

    Returns ``(F_drag_z, F_drag_xy, M_drag)``. The axial speed (13) is the same
    at every point since Omega x n is normal to n, so (10) is closed form; (11)
    and (15) use Gauss-Legendre split at the slowest point (see ``GL_NODES``).
    """
    lib = _lib(v, n, omega)
    w = _cross(omega, n)  # d/dxi of the point velocity, normal to n
    vn = _dot(v, n)
    F_z = -c_z * 2.0 * L * lib.fabs(vn) * vn * n if lib is ca else -c_z * 2 * L * abs(vn) * vn * n
    v_perp = v - vn * n
    ww = _dot(w, w)
    xi_star = -_dot(v, w) / (ww + 1e-12)
    if lib is ca:
        xi_star = ca.fmin(ca.fmax(xi_star, -L), L)
    else:
        xi_star = min(max(xi_star, -L), L)
    F_xy = 0.0 * v
    M = 0.0 * v
    n_x_vperp = _cross(n, v_perp)
    n_x_w = _cross(n, w)
    for lo, hi in ((-L, xi_star), (xi_star, L)):
        half = 0.5 * (hi - lo)
        mid = 0.5 * (hi + lo)
        for x, wt in zip(_GL_X, _GL_W, strict=True):
            xi = mid + half * x
            u_xy = v_perp + xi * w  # (14)
            s_xy = lib.sqrt(_dot(u_xy, u_xy) + 1e-18) if lib is ca else np.sqrt(_dot(u_xy, u_xy))
            s_full = (
                lib.sqrt(vn * vn + _dot(u_xy, u_xy) + 1e-18)
                if lib is ca
                else np.sqrt(vn * vn + _dot(u_xy, u_xy))
            )
            F_xy = F_xy + (wt * half) * s_xy * u_xy
            # (xi n) x (|v| v) with v = vn n + u_xy: the axial part drops out.
            M = M + (wt * half) * s_full * xi * (n_x_vperp + xi * n_x_w)
    return F_z, -c_xy * F_xy, -c_rot * M


def pole_free_flight(s_p, L, mass, c_z=0.0, c_xy=0.0, c_rot=0.0):
    """f_p of (23): pole free flight with drag, eqs. (16), (22), (25).

    ``s_p = (p, v, n, Omega)``. Omega should be normal to n: the axial rate
    carries no energy (37), and n . Omega is conserved by this model.
    """
    v = _part(s_p, 3, 6)
    n = _part(s_p, 6, 9)
    omega = _part(s_p, 9, 12)
    F_z, F_xy, M = drag(v, n, omega, L, c_z, c_xy, c_rot)
    gvec = _vec(0.0, 0.0, G)
    acc = (F_z + F_xy) / mass - gvec  # (16)
    omega_dot = M / pole_inertia(mass, L)  # (22)
    n_dot = _cross(omega, n)  # (25)
    return _vec(v, acc, n_dot, omega_dot)


def pole_free_energy(s_p, L, mass):
    """Kinetic (37) plus potential energy of the free pole."""
    v, n, omega = s_p[3:6], s_p[6:9], s_p[9:12]
    omega_xy = omega - _dot(omega, n) * n
    return (
        0.5 * mass * _dot(v, v)
        + 0.5 * pole_inertia(mass, L) * _dot(omega_xy, omega_xy)
        + mass * G * s_p[2]
    )


def pole_free_angular_momentum(s_p, L, mass):
    """Angular momentum about the origin: m p x v + Theta (1 - n n^T) Omega, eq. (9)."""
    p, v, n, omega = s_p[0:3], s_p[3:6], s_p[6:9], s_p[9:12]
    return mass * _cross(p, v) + pole_inertia(mass, L) * (omega - _dot(omega, n) * n)


def zeta(a, b, L):
    """zeta = sqrt(L^2 - a^2 - b^2), the pole centre's height above its support."""
    return _lib(a, b).sqrt(L**2 - a**2 - b**2)


def pole_axis(a, b, L):
    """n from the deflection (a, b), eq. (27)."""
    return _vec(a, b, zeta(a, b, L)) / L


def pole_attached_position(p_q, a, b, L):
    """Pole centre on the vehicle, eqs. (26)-(27)."""
    return p_q + L * pole_axis(a, b, L)


def pole_attached_velocity(v_q, a, b, a_dot, b_dot, L):
    """Pole centre velocity on the vehicle, eq. (29)."""
    return v_q + _vec(a_dot, b_dot, -(a * a_dot + b * b_dot) / zeta(a, b, L))


def pole_attached_accel(a, b, a_dot, b_dot, acc_q, L):
    """(a'', b'') of the pole balanced on the vehicle, eqs. (47)-(48).

    ``acc_q = (x_q'', y_q'', z_q'')`` is the vehicle's acceleration.
    """
    ax, ay, az = acc_q[0], acc_q[1], acc_q[2]
    z = zeta(a, b, L)
    common = (
        4 * b_dot**2 * (a**2 - L**2)
        - 8 * a_dot * b_dot * a * b
        + 4 * a_dot**2 * (b**2 - L**2)
        + 3 * z**3 * (G + az)
    )
    den = 4 * L**2 * z**2
    a_ddot = (a * common + 3 * z**2 * (a * b * ay + (a**2 - L**2) * ax)) / den  # (47)
    b_ddot = (b * common + 3 * z**2 * (a * b * ax + (b**2 - L**2) * ay)) / den  # (48)
    return a_ddot, b_ddot


def pole_attached_zeta_ddot(a, b, a_dot, b_dot, a_ddot, b_ddot, L):
    """Second derivative of zeta (the z part of L n'')."""
    z = zeta(a, b, L)
    s = a * a_dot + b * b_dot
    return -(a * a_ddot + b * b_ddot + a_dot**2 + b_dot**2) / z - s**2 / z**3


def pole_lagrangian(q, q_dot, p_q, v_q, L, mass):
    """Lagrangian (44) of the pole on the vehicle in terms of q = (a, b).

    Uses (26)-(29) and Omega_xy = n x n_dot (43), so |Omega_xy| = |n_dot|.
    """
    a, b = q[0], q[1]
    a_dot, b_dot = q_dot[0], q_dot[1]
    p_p = pole_attached_position(p_q, a, b, L)
    v_p = pole_attached_velocity(v_q, a, b, a_dot, b_dot, L)
    n = pole_axis(a, b, L)
    n_dot = (v_p - v_q) / L
    om = _cross(n, n_dot)
    return (
        0.5 * mass * _dot(v_p, v_p) + 0.5 * pole_inertia(mass, L) * _dot(om, om) - mass * G * p_p[2]
    )


def attached_to_free(p_q, v_q, a, b, a_dot, b_dot, L):
    """Free-flight state s_p (24) of the pole at the instant it leaves the vehicle.

    Position (26), velocity (29), axis (27) and Omega = n x n_dot (43), so the
    state is continuous across the release.
    """
    n = pole_axis(a, b, L)
    v_p = pole_attached_velocity(v_q, a, b, a_dot, b_dot, L)
    n_dot = (v_p - v_q) / L
    return _vec(p_q + L * n, v_p, n, _cross(n, n_dot))


def free_to_attached(s_p, v_q, L, mass):
    """The free pole caught by its lower end in a vehicle's cup: (a, b, a_dot, b_dot).

    The inverse of :func:`attached_to_free` for an impact: plastic at the end, the
    vehicle unaffected (the seed's assumption). The contact impulse acts at the end,
    so the angular momentum about it is kept, Theta Omega + m L n x v_p (n from the
    end to the centre, (1)); afterwards the pole turns about the end, v_p' = v_q +
    L Omega' x n, which gives (Theta + m L^2) Omega' = Theta Omega_perp + m L n x
    (v_p - v_q) for the components across the pole (a thin pole's spin about its
    axis has no inertia). The end goes to the cup centre (the vehicle's position),
    the axis keeps its direction. Numeric only.
    """
    s = np.asarray(s_p, dtype=float)
    v, n, omega = s[3:6], s[6:9], s[9:12]
    up = n if n[2] >= 0.0 else -n  # from the lower end to the centre
    theta = pole_inertia(mass, L)
    w_perp = omega - np.dot(omega, up) * up
    w_new = (theta * w_perp + mass * L * np.cross(up, v - np.asarray(v_q, dtype=float))) / (
        theta + mass * L * L
    )
    n_dot = np.cross(w_new, up)
    return np.array([L * up[0], L * up[1], L * n_dot[0], L * n_dot[1]])


# --------------------------------------------------------------------------- vehicle


def rotation_from_state(s_qp):
    """R (body to inertial) from the row-major entries 6..14 of s_qp."""
    r = s_qp[6:15]
    if _is_sym(r):
        return ca.reshape(r, 3, 3).T
    return np.asarray(r, dtype=float).reshape(3, 3)


def vehicle_acceleration(R, a_q):
    """p_q'' = R e_z a_q - g e_z (the seed's vehicle dynamics, (4) of the paper)."""
    if _is_sym(R, a_q):
        return R[:, 2] * a_q - ca.vertcat(0, 0, G)
    return np.asarray(R)[:, 2] * a_q - np.array([0.0, 0.0, G])


def rotation_rate(R, omega):
    """R' = R [Omega]x with Omega the FLU body rates."""
    if _is_sym(R, omega):
        return ca.mtimes(R, skew(omega))
    return np.asarray(R) @ skew(omega)


def f_qp(s_qp, u_q, L):
    """Vehicle with the pole balanced on it, eqs. (49)-(50) with (47)-(48).

    ``s_qp = (p_q, v_q, R row-major, a, b, a_dot, b_dot)``, ``u_q = (a_q, Omega)``.
    The pole does not act on the vehicle (the seed's assumption, mass < 5 %).
    """
    v = s_qp[3:6]
    R = rotation_from_state(s_qp)
    a, b, a_dot, b_dot = s_qp[15], s_qp[16], s_qp[17], s_qp[18]
    a_q, omega = u_q[0], u_q[1:4]
    acc = vehicle_acceleration(R, a_q)
    R_dot = rotation_rate(R, omega)
    a_ddot, b_ddot = pole_attached_accel(a, b, a_dot, b_dot, acc, L)
    if _is_sym(R_dot):
        r_dot = ca.reshape(R_dot.T, 9, 1)
    else:
        r_dot = R_dot.ravel()
    return _vec(v, acc, r_dot, a_dot, b_dot, a_ddot, b_ddot)


def normal_force_3d(s_qp, u_q, L, mass):
    """Normal force of the vehicle on the pole, (63) generalised to 3D.

    The contact force is m_p (p_p'' + g e_z) (Newton on the pole) and F_N its
    projection on the vehicle's z axis. Negative F_N means the pole lifts off.
    """
    R = rotation_from_state(s_qp)
    a, b, a_dot, b_dot = s_qp[15], s_qp[16], s_qp[17], s_qp[18]
    acc = vehicle_acceleration(R, u_q[0])
    a_ddot, b_ddot = pole_attached_accel(a, b, a_dot, b_dot, acc, L)
    z_ddot = pole_attached_zeta_ddot(a, b, a_dot, b_dot, a_ddot, b_ddot, L)
    acc_p = acc + _vec(a_ddot, b_ddot, z_ddot)
    force = mass * (acc_p + _vec(0.0, 0.0, G))
    return _dot(force, R[:, 2])


# --------------------------------------------------------------------------- 2D throw model


def throw_dynamics_2d(s, u, L):
    """The 2D quad-pole model in the xz-plane, eqs. (51)-(60).

    ``s = (x_q, z_q, vx_q, vz_q, theta, alpha, alpha_dot)``, ``u = (a_q, Omega_y)``.
    Newton-Euler (56)-(58) with the pole kinematics (54)-(55) and Theta =
    m_p L^2/3 give (Theta + m_p L^2) alpha'' = m_p L (sin(alpha)(z_q''+g) -
    cos(alpha) x_q''); with (59)-(60) this is
    alpha'' = 3 a_q sin(alpha - theta) / (4 L). It is (47) with b = 0,
    a = L sin(alpha), a'' = L cos(alpha) alpha'' - L sin(alpha) alpha'^2.
    """
    lib = _lib(s, u)
    theta, alpha, alpha_dot = s[4], s[5], s[6]
    a_q, omega_y = u[0], u[1]
    x_ddot = a_q * lib.sin(theta)  # (59)
    z_ddot = a_q * lib.cos(theta) - G  # (60)
    alpha_ddot = 3.0 * a_q * lib.sin(alpha - theta) / (4.0 * L)
    return _vec(s[2], s[3], x_ddot, z_ddot, omega_y, alpha_dot, alpha_ddot)


def contact_forces_2d(s, u, L, mass):
    """Contact forces (F_x, F_z) of the vehicle on the pole, eqs. (61)-(62)."""
    lib = _lib(s, u)
    theta, alpha, alpha_dot = s[4], s[5], s[6]
    a_q = u[0]
    sa, ca_, st, ct = lib.sin(alpha), lib.cos(alpha), lib.sin(theta), lib.cos(theta)
    F_x = 0.25 * (
        (1 + 3 * sa**2) * mass * a_q * st
        - 4 * mass * L * alpha_dot**2 * sa
        + 3 * mass * a_q * ca_ * sa * ct
    )
    F_z = 0.25 * (
        (1 + 3 * ca_**2) * mass * a_q * ct
        - 4 * mass * L * alpha_dot**2 * ca_
        + 3 * mass * a_q * ca_ * sa * st
    )
    return F_x, F_z


def normal_force_projection_2d(s, u, L, mass):
    """F_N as the projection (63) of (61)-(62) on the vehicle's z axis."""
    lib = _lib(s, u)
    F_x, F_z = contact_forces_2d(s, u, L, mass)
    return lib.sin(s[4]) * F_x + lib.cos(s[4]) * F_z


def normal_force_2d(s, u, L, mass=1.0):
    """Normal force F_N, eq. (64); with ``mass=1`` it is F_N / m_p."""
    lib = _lib(s, u)
    d = s[5] - s[4]
    a_q = u[0]
    return mass * (a_q - 0.75 * a_q * lib.sin(d) ** 2 - L * s[6] ** 2 * lib.cos(d))


def release_half_length(s_T, u_T) -> float:
    """The L that makes F_N(s_T, u_T) = 0 in (64)."""
    d = s_T[5] - s_T[4]
    return float(u_T[0] * (1 - 0.75 * np.sin(d) ** 2) / (s_T[6] ** 2 * np.cos(d)))


def release_thrust(s_T, L) -> float:
    """The a_T that makes F_N(s_T, (a_T, .)) = 0 in (64)."""
    d = s_T[5] - s_T[4]
    return float(L * s_T[6] ** 2 * np.cos(d) / (1 - 0.75 * np.sin(d) ** 2))


# --------------------------------------------------------------------------- hover linearisation

#: Reduced hover state for linear control: (p, v, phi, a, b, a_dot, b_dot), 13 values,
#: with phi the small rotation vector of the vehicle (R = exp([phi]x)).
HOVER_STATE_NAMES = (
    "x", "y", "z", "vx", "vy", "vz", "phi_x", "phi_y", "phi_z", "a", "b", "a_dot", "b_dot",
)  # fmt: skip
HOVER_INPUT_NAMES = ("a_q", "omega_x", "omega_y", "omega_z")


def hover_linearization(L):
    """A, B of the vehicle + pole at hover (13 states, 4 inputs), derived by hand.

    About hover (R = I, a_q = g, pole upright), with R = exp([phi]x):
    v' = (g phi_y, -g phi_x, da_q), phi' = Omega, and from (47)-(48)
    a'' = 3g/(4L) a - 3/4 x_q'', b'' = 3g/(4L) b - 3/4 y_q''.
    Position, velocity, yaw and tilts of the pole are all in the state, so the
    pair is stabilisable (tests check it against finite differences of f_qp).
    """
    A = np.zeros((13, 13))
    B = np.zeros((13, 4))
    A[0:3, 3:6] = np.eye(3)
    A[3, 7] = G
    A[4, 6] = -G
    B[5, 0] = 1.0
    B[6:9, 1:4] = np.eye(3)
    A[9, 11] = A[10, 12] = 1.0
    k = 3.0 * G / (4.0 * L)
    A[11, 9] = k
    A[11, 7] = -0.75 * G
    A[12, 10] = k
    A[12, 6] = 0.75 * G
    return A, B


def rotation_from_vector(phi):
    """Rodrigues' formula, R = exp([phi]x)."""
    phi = np.asarray(phi, dtype=float)
    th = np.linalg.norm(phi)
    K = skew(phi)
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * (K @ K)
