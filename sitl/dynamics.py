"""CasADi step functions of the SITL world: vehicle with its inner loop, pole on it, free pole.

The equations are ``planner.models``' (seed numbering): the vehicle's
``p'' = R e_z a_q - g e_z`` (``vehicle_acceleration``), the pole on the vehicle
(47)-(48) (``pole_attached_accel``) with the 3D normal force (63)
(``normal_force_3d``), and the free pole (16), (22), (25) with drag
(``pole_free_flight``). This module adds only what the models leave out: the
emulated inner loop (first-order rate and thrust lags, an angular-acceleration
limit), the quaternion attitude state and a ground flag.

Each function advances one fixed RK4 step of length ``h``. The physical
parameters are an *input* (``P``), so one compiled function serves every
configuration; ``mapaccum`` runs many substeps in one call, and
:class:`Stepper` calls it through CasADi's zero-copy buffers (a plain
``Function.__call__`` costs more than the integration itself).

State layouts
-------------
- vehicle ``x_v`` (14): ``p (3), v (3), q (w, x, y, z), Omega (FLU body, 3), a_q``.
- vehicle + pole on it (18): ``x_v, a, b, a_dot, b_dot`` ((50) with a quaternion).
- free pole (12): ``s_p = (p, v, n, Omega)`` (24).
- input ``u`` (4): ``a_cmd`` (target a_q, m/s^2), ``Omega_cmd`` (FLU, rad/s).
- ``mode`` (2): ``frozen`` = 1 freezes the vehicle (resting on the ground or
  held; the thrust lag still runs) and ``watch_lift`` = 1 (on the ground, not
  held) flags a lift-off.

Per-substep outputs ``y`` (at the end of the substep, rows ``Y_*``): an event
flag (1 if a mode change is due: touchdown, lift-off, F_N < 0, tilt beyond the
cup, the free pole's lower tip below the ground), then the vehicle's ``z``, lift
margin ``a_q R_zz - g`` and ``p_q''``; with the pole on it also ``F_N`` (63),
``sin^2`` of the tilt from the vertical and ``s_p``, the pole's free-flight state
(24) by ``attached_to_free`` (the truth, and the state handed over at a
release); for the free pole the lower tip's ``z``.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import casadi as ca
import numpy as np

from planner import models
from planner.compiled import CompileCache

log = logging.getLogger(__name__)

# Parameter vector P, an input of every step function.
(P_H, P_RATE_TAU, P_THRUST_TAU, P_ANG_ACC, P_L, P_MASS, P_CZ, P_CXY, P_CROT,
 P_GROUND_Z, P_SIN2_LIMIT) = range(11)  # fmt: skip
NP = 11
NV = 14  #: vehicle state size
NA = NV + 4  #: vehicle + attached pole state size
NF = 12  #: free pole state size
NU = 4  #: input size

# Rows of the per-substep outputs y.
Y_EV, Y_Z, Y_LIFT = 0, 1, 2
Y_ACC = slice(3, 6)
Y_FN, Y_TILT = 6, 7
Y_SP = slice(8, 20)
Y_TIP = 1  #: free pole: z of the lower tip

#: Substeps per compiled call at most (bounds the cache of mapaccum functions).
MAX_CHUNK = 100


def params_vector(
    h: float,
    rate_tau: float,
    thrust_tau: float,
    ang_accel_max: float,
    L: float,
    mass: float,
    c_z: float,
    c_xy: float,
    c_rot: float,
    ground_z: float,
    cup_tilt_limit: float,
) -> np.ndarray:
    """The parameter input P in its layout (``P_*`` indices)."""
    sin2 = np.sin(cup_tilt_limit) ** 2
    return np.array(
        [h, rate_tau, thrust_tau, ang_accel_max, L, mass, c_z, c_xy, c_rot, ground_z, sin2]
    )


def quat_to_rotmat_sym(q):
    """R (body to world) of a unit quaternion (w, x, y, z); same as ``planner.frames``."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def quat_rate_sym(q, omega):
    """q' = q (x) (0, Omega) / 2 for body rates Omega: the quaternion form of R' = R [Omega]x."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    p, r, s = omega[0], omega[1], omega[2]
    return 0.5 * ca.vertcat(
        -x * p - y * r - z * s,
        w * p + y * s - z * r,
        w * r - x * s + z * p,
        w * s + x * r - y * p,
    )


def vehicle_rhs(x, u, ground, P):
    """Vehicle derivative with the emulated inner loop; returns ``(x_dot, acc, R)``.

    Body rates follow ``Omega_cmd`` with a first-order lag, each axis clipped to
    the angular-acceleration limit; a_q follows ``a_cmd`` with its own lag (``a_cmd``
    comes saturated to the motors' limits, ``sitl.world.real_thrust_accel``). A
    lag below the step length is treated as one step (RK4 stays stable).
    """
    v, q, omega, a_q = x[3:6], x[6:10], x[10:13], x[13]
    R = quat_to_rotmat_sym(q)
    air = 1 - ground
    acc = models.vehicle_acceleration(R, a_q) * air
    tau_r = ca.fmax(P[P_RATE_TAU], P[P_H])
    tau_t = ca.fmax(P[P_THRUST_TAU], P[P_H])
    lim = P[P_ANG_ACC]
    omega_dot = ca.fmin(ca.fmax((u[1:4] - omega) / tau_r, -lim), lim) * air
    a_q_dot = (u[0] - a_q) / tau_t
    x_dot = ca.vertcat(v * air, acc, quat_rate_sym(q, omega) * air, omega_dot, a_q_dot)
    return x_dot, acc, R


def attached_rhs(x, u, ground, P):
    """Vehicle and the pole on it: (47)-(48) driven by the vehicle's acceleration."""
    xv = x[0:NV]
    a, b, a_dot, b_dot = x[NV], x[NV + 1], x[NV + 2], x[NV + 3]
    xv_dot, acc, _ = vehicle_rhs(xv, u, ground, P)
    a_ddot, b_ddot = models.pole_attached_accel(a, b, a_dot, b_dot, acc, P[P_L])
    return ca.vertcat(xv_dot, a_dot, b_dot, a_ddot, b_ddot)


def _rk4(f, x, h):
    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    return x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def _renormalise_vehicle(xn):
    q = xn[6:10]
    return ca.vertcat(xn[0:6], q / ca.norm_2(q), xn[10:])


def _vehicle_outputs(xn, mode, P):
    """(event flag, z, lift margin a_q R_zz - g, acceleration) at the end of a substep."""
    g, watch_lift = mode[0], mode[1]
    R = quat_to_rotmat_sym(xn[6:10])
    acc = models.vehicle_acceleration(R, xn[13]) * (1 - g)
    lift = xn[13] * R[2, 2] - models.G
    event = ca.fmax((1 - g) * (xn[2] < P[P_GROUND_Z]), watch_lift * (lift > 0))
    return event, ca.vertcat(xn[2], lift, acc), R


def _build(kind: str) -> tuple[str, list, list]:
    P = ca.SX.sym("P", NP)
    u = ca.SX.sym("u", NU)
    mode = ca.SX.sym("mode", 2)
    g = mode[0]
    h = P[P_H]
    if kind == "vehicle":
        x = ca.SX.sym("x", NV)
        xn = _renormalise_vehicle(_rk4(lambda s: vehicle_rhs(s, u, g, P)[0], x, h))
        event, yv, _ = _vehicle_outputs(xn, mode, P)
        return "sitl_vehicle_step", [x, u, mode, P], [xn, ca.vertcat(event, yv)]
    if kind == "attached":
        x = ca.SX.sym("x", NA)
        xn = _renormalise_vehicle(_rk4(lambda s: attached_rhs(s, u, g, P), x, h))
        event, yv, R = _vehicle_outputs(xn, mode, P)
        s_qp = ca.vertcat(xn[0:6], ca.reshape(R.T, 9, 1), xn[NV : NV + 4])
        # On the ground (or held) the vehicle does not accelerate: a_q = g with R level.
        a_eff = g * models.G + (1 - g) * xn[13]
        F_N = models.normal_force_3d(s_qp, ca.vertcat(a_eff, xn[10:13]), P[P_L], P[P_MASS])
        L = P[P_L]
        a, b, a_dot, b_dot = xn[NV], xn[NV + 1], xn[NV + 2], xn[NV + 3]
        sin2_tilt = (a**2 + b**2) / L**2
        s_p = models.attached_to_free(xn[0:3], xn[3:6], a, b, a_dot, b_dot, L)
        event = ca.fmax(event, ca.fmax(F_N < 0, sin2_tilt > P[P_SIN2_LIMIT]))
        y = ca.vertcat(event, yv, F_N, sin2_tilt, s_p)
        return "sitl_attached_step", [x, u, mode, P], [xn, y]
    if kind == "free":
        x = ca.SX.sym("x", NF)

        def f(s):
            return models.pole_free_flight(s, P[P_L], P[P_MASS], P[P_CZ], P[P_CXY], P[P_CROT])

        xn = _rk4(f, x, h)
        n = xn[6:9] / ca.norm_2(xn[6:9])
        xn = ca.vertcat(xn[0:6], n, xn[9:12])
        tip = xn[2] - P[P_L] * ca.fabs(n[2])
        y = ca.vertcat(tip < P[P_GROUND_Z], tip)
        return "sitl_free_step", [x, P], [xn, y]
    raise ValueError(f"unknown step function kind {kind!r}")


#: the physics steps, compiled once per machine (see planner.compiled)
_CACHE = CompileCache(packages=(str(Path(__file__).parent),), cflags=("-O2",))


@functools.cache
def step_function(kind: str, jit: bool) -> ca.Function:
    """One RK4 step of ``kind`` ("vehicle", "attached", "free").

    With ``jit`` the SX graph is compiled by the C compiler (well under a second
    each) into the cache of ``planner.compiled``, so a later process only loads it
    (without building the graph); if that fails the CasADi virtual machine is used,
    with a warning.
    """
    (fn,), _ = _CACHE.by_label(
        [f"sitl_{kind}_step"], lambda: [ca.Function(*_build(kind))], jit, context=kind
    )
    return fn


@functools.cache
def _accumulated(kind: str, jit: bool, n: int) -> ca.Function:
    return step_function(kind, jit).mapaccum(n)


class Stepper:
    """``n`` substeps of one step function per call, through zero-copy buffers.

    Fill :attr:`x0` and the columns of :attr:`inputs` (one array per mapped
    input, shape (size, n)), call :meth:`run`, read :attr:`X` (state after each
    substep, shape (nx, n)) and :attr:`Y` (per-substep outputs).
    """

    def __init__(self, kind: str, jit: bool, n: int, params: np.ndarray) -> None:
        fn = _accumulated(kind, jit, n)
        self.n = n
        self._buf, self._eval = fn.buffer()
        self.x0 = np.zeros(fn.nnz_in(0))
        self._buf.set_arg(0, memoryview(self.x0))
        self.inputs: list[np.ndarray] = []
        self._keep = []
        for i in range(1, fn.n_in()):
            flat = np.zeros(fn.nnz_in(i))
            self._keep.append(flat)
            self.inputs.append(flat.reshape((fn.size1_in(i), n), order="F"))
            self._buf.set_arg(i, memoryview(flat))
        self.inputs[-1][:] = np.asarray(params, dtype=float)[:, None]
        x_flat, y_flat = np.zeros(fn.nnz_out(0)), np.zeros(fn.nnz_out(1))
        self._keep += [x_flat, y_flat]
        self.X = x_flat.reshape((fn.size1_out(0), n), order="F")
        self.Y = y_flat.reshape((fn.size1_out(1), n), order="F")
        self._buf.set_res(0, memoryview(x_flat))
        self._buf.set_res(1, memoryview(y_flat))

    def run(self) -> None:
        self._eval()
