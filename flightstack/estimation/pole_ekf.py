"""The pole EKF: attached to the vehicle (47)-(48) or in free flight (16), (22), (25).

Both modes use filterpy's :class:`~filterpy.kalman.ExtendedKalmanFilter` for the
measurement update (its Joseph-form covariance update) with our own predict:
the nominal state is integrated by RK4 on the planner's model and the
covariance by the model's Jacobian, both from CasADi functions built once per
pole (``ca.jacobian`` on SX symbols), the RK4 steps compiled by the C
compiler when ``[estimator] jit`` is on, and evaluated through CasADi's
zero-copy numeric buffers (a plain ``Function`` call costs ~20 us of Python
conversion, the buffer ~0.2 us; bench/README.md). With ``jit`` each filter's
whole predict and whole update are also compiled, one call each
(:func:`filter_functions`: the same equations on SX, tested equal to the numpy
path), and ``frame_step.py`` fuses them with the vehicle filter's.

Attached: ``x = (a, b, a', b')``; process (47)-(48) driven by the vehicle's
acceleration, discrete Jacobian of the RK4 step; white noise on (a'', b'').
Free: ``x = s_p = (p, v, n, Omega)`` (24); process (16), (22), (25) with drag;
covariance by Phi = I + A dt + (A dt)^2 / 2 with A the exact Jacobian of f_p at
the step's start (at dt = 5 ms the neglected (A dt)^3 term is ~1e-7 of P).

Measurement in both modes: the pole body's position (relative to the vehicle's
in the same frame when attached: the latency and the common error cancel) and
its axis n = R_pole e_z, the latter as its two components in an orthonormal
basis ``B`` of the plane normal to the predicted axis (z_n = B^T n_meas,
h_n = B^T n), so the axis contributes exactly its two degrees of freedom with
the per-axis rotation noise of the mocap and the NIS is chi-square with 5 (3 +
2) degrees of freedom.

Unit norm of n (free mode): renormalisation with covariance projection. After
each update (and for every reported estimate) n <- n/|n| and
Omega <- Omega - (n.Omega) n (the axial rate carries no energy (37) and is
unobservable), and P <- J P J^T with J the Jacobian of that map. P then has
rank 10, the dimension of the constraint manifold, with exactly zero variance
along n and along the axial rate; the model keeps |n| and n.Omega, so F maps
that tangent space into itself (to the order of the step: the state alone is
renormalised after each predict step, the covariance at the next update). Chosen
over a tangent-plane error state because the 12 model coordinates, the CasADi
Jacobians and filterpy's update are used unchanged; the two differ only at
second order in the errors (well below 1e-6 rad at sub-degree errors).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import casadi as ca
import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from flightstack.estimation.config import EstimatorConfig
from planner import models
from planner.compiled import CompileCache, cache_dir
from planner.config import PoleConfig
from runlog import Message

log = logging.getLogger(__name__)

TOPIC_POLE = "/estimate/pole"
_EYE3 = np.eye(3)
_EYE12 = np.eye(12)


# --------------------------------------------------------------------------- CasADi functions


class _Fast:
    """A CasADi Function evaluated in place through its numeric buffer."""

    def __init__(self, fn: ca.Function):
        self._fn = fn
        self._buf, self._run = fn.buffer()
        self.args = [np.zeros(fn.numel_in(i)) for i in range(fn.n_in())]
        self.res = [np.zeros(fn.numel_out(i)) for i in range(fn.n_out())]
        self._shapes = [(fn.size1_out(i), fn.size2_out(i)) for i in range(fn.n_out())]
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r))

    def __call__(self, *args) -> list[np.ndarray]:
        for dst, src in zip(self.args, args, strict=True):
            dst[:] = src
        self._run()
        out = []
        for r, (m, n) in zip(self.res, self._shapes, strict=True):
            out.append(r.copy() if n == 1 else r.reshape((m, n), order="F").copy())
        return out

    def flat(self, *args) -> list[np.ndarray]:
        """Like calling it, but each output as a flat (column-major) copy."""
        for dst, src in zip(self.args, args, strict=True):
            dst[:] = src
        self._run()
        return [r.copy() for r in self.res]


@dataclass(frozen=True)
class PoleFunctions:
    """CasADi functions of one pole (built once, see :func:`pole_functions`)."""

    att_step: ca.Function  # (x4, acc3, dt) -> (x_next, F = dx_next/dx)
    att_axis: ca.Function  # (x4) -> (n, dn/dx)
    att_force: ca.Function  # (x4, R row-major 9, a_q) -> F_N / m_p
    free_step: ca.Function  # (s_p, dt) -> (s_p next, A = df_p/ds_p at s_p)
    handover: ca.Function  # (p_q, v_q, x4) -> (s_p, d s_p / d(p_q, v_q, x4))
    # (s_p, P, dt, qa, qw) -> (s_p next renormalised, F P F^T + Q): one free predict step
    free_predict: ca.Function | None = None


#: the estimator's compiled steps (cached on disk, see planner.compiled)
_CACHE = CompileCache(packages=(str(Path(__file__).parent),), cflags=("-O1",))
_cache_dir = cache_dir


def _functions_of(
    fns: list[ca.Function], jit: bool, context: str | None = None
) -> list[ca.Function]:
    """``fns`` compiled if ``jit`` (:meth:`planner.compiled.CompileCache.functions`);
    ``context``: the repr of the configs they were built from."""
    return _CACHE.functions(fns, jit, context)


def _function(name: str, inputs, outputs, jit: bool) -> ca.Function:
    """A CasADi Function, compiled by the C compiler if ``jit`` (VM if that fails)."""
    return _CACHE.function(ca.Function(name, inputs, outputs), jit)


@functools.lru_cache(maxsize=8)
def pole_functions(pole: PoleConfig, jit: bool = False) -> PoleFunctions:
    """Build the CasADi functions from ``planner.models`` for ``pole``.

    ``jit`` compiles the two RK4 steps and the free covariance step (free RK4:
    ~25 us in CasADi's VM, ~3 us compiled; a few seconds of compilation the first
    time, then loaded from the cache without building them, see planner.compiled)."""
    if not jit:
        return _sx_pole_functions(pole)

    def build() -> list[ca.Function]:
        fns = _sx_pole_functions(pole)
        return [fns.att_step, fns.free_step, fns.free_predict]

    (att_step, free_step, free_predict), _ = _CACHE.by_label(
        ["att_step", "free_step", "free_predict"], build, jit, repr(pole)
    )
    _, att_axis, att_force, handover = _sx_attached_functions(pole)  # these stay in the VM
    return PoleFunctions(att_step, att_axis, att_force, free_step, handover, free_predict)


@functools.lru_cache(maxsize=8)
def _sx_pole_functions(pole: PoleConfig) -> PoleFunctions:
    """:func:`pole_functions` as SX functions (what the compiled filters are built of)."""
    att_step, att_axis, att_force, handover = _sx_attached_functions(pole)
    free_step, free_predict = _sx_free_functions(pole)
    return PoleFunctions(att_step, att_axis, att_force, free_step, handover, free_predict)


@functools.lru_cache(maxsize=8)
def _sx_attached_functions(pole: PoleConfig) -> tuple[ca.Function, ...]:
    """The attached pole's SX functions: (att_step, att_axis, att_force, handover)."""
    L = pole.L
    x = ca.SX.sym("x", 4)
    acc = ca.SX.sym("acc", 3)
    dt = ca.SX.sym("dt")

    def f_att(s):
        a_dd, b_dd = models.pole_attached_accel(s[0], s[1], s[2], s[3], acc, L)  # (47)-(48)
        return ca.vertcat(s[2], s[3], a_dd, b_dd)

    k1 = f_att(x)
    k2 = f_att(x + dt / 2 * k1)
    k3 = f_att(x + dt / 2 * k2)
    k4 = f_att(x + dt * k3)
    xn = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    att_step = ca.Function("att_step", [x, acc, dt], [xn, ca.densify(ca.jacobian(xn, x))])

    n = models.pole_axis(x[0], x[1], L)  # (27)
    att_axis = ca.Function("att_axis", [x], [n, ca.densify(ca.jacobian(n, x))])

    r = ca.SX.sym("R", 9)
    a_q = ca.SX.sym("a_q")
    s_qp = ca.vertcat(ca.SX.zeros(6), r, x)
    u_q = ca.vertcat(a_q, ca.SX.zeros(3))
    fn = models.normal_force_3d(s_qp, u_q, L, 1.0)  # (63) in 3D, per pole mass
    att_force = ca.Function("att_force", [x, r, a_q], [fn])

    p_q = ca.SX.sym("p_q", 3)
    v_q = ca.SX.sym("v_q", 3)
    sp = models.attached_to_free(p_q, v_q, x[0], x[1], x[2], x[3], L)
    handover = ca.Function(
        "handover", [p_q, v_q, x], [sp, ca.densify(ca.jacobian(sp, ca.vertcat(p_q, v_q, x)))]
    )
    return att_step, att_axis, att_force, handover


@functools.lru_cache(maxsize=8)
def _sx_free_functions(pole: PoleConfig) -> tuple[ca.Function, ca.Function]:
    """The free pole's SX functions: (free_step, free_predict)."""
    L, mass = pole.L, pole.mass
    dt = ca.SX.sym("dt")
    s = ca.SX.sym("s_p", 12)

    def f_p(z):
        return models.pole_free_flight(z, L, mass, pole.c_z, pole.c_xy, pole.c_rot)

    j1 = f_p(s)
    j2 = f_p(s + dt / 2 * j1)
    j3 = f_p(s + dt / 2 * j2)
    j4 = f_p(s + dt * j3)
    sn = s + dt / 6 * (j1 + 2 * j2 + 2 * j3 + j4)
    A = ca.densify(ca.jacobian(j1, s))
    sn_c, A_c = ca.cse([sn, A])
    free_step = ca.Function("free_step", [s, dt], [sn_c, A_c])
    # The whole covariance step in C as well (FreePoleEKF.step's numpy version
    # spends ~20 us on 12x12 products and Q): Phi = I + A dt + (A dt)^2 / 2,
    # Q of white (p'') and (Omega') noise, the state renormalised after.
    P = ca.SX.sym("P", 12, 12)
    qa, qw = ca.SX.sym("qa"), ca.SX.sym("qw")
    Ah = A * dt
    F = ca.SX.eye(12) + Ah + 0.5 * (Ah @ Ah)
    n_s = sn[6:9]
    Pn = ca.SX.eye(3) - n_s @ n_s.T
    nx = models.skew(n_s)
    i3 = ca.SX.eye(3)
    Q = ca.blockcat(
        [
            [qa * dt**3 / 3 * i3, qa * dt**2 / 2 * i3, ca.SX.zeros(3, 6)],
            [qa * dt**2 / 2 * i3, qa * dt * i3, ca.SX.zeros(3, 6)],
            [ca.SX.zeros(3, 6), qw * dt**3 / 3 * Pn, -qw * dt**2 / 2 * nx],
            [ca.SX.zeros(3, 6), (-qw * dt**2 / 2 * nx).T, qw * dt * Pn],
        ]
    )
    n_u = n_s / ca.norm_2(n_s)
    om = sn[9:12] - ca.dot(n_u, sn[9:12]) * n_u
    s_next, P_next = ca.cse([ca.vertcat(sn[0:6], n_u, om), ca.densify(F @ P @ F.T + Q)])
    free_predict = ca.Function("free_predict", [s, P, dt, qa, qw], [s_next, P_next])
    return free_step, free_predict


# --------------------------------------------------------------------------- compiled filters
#
# With ``[estimator] jit`` each filter's predict (through all its steps) and its
# update (innovation, gain, Joseph form, unit-norm projection) are one compiled
# call each: the methods below, written once more on SX symbols (branches as
# if_else), with the configuration's noise baked in; tests compare both paths.

ATT_SEGMENTS = 8  # attached steps per compiled call (the vehicle's segments)
FREE_STEPS = 4  # free steps per compiled call (estimate: ~35 ms ahead at 10 ms)


def _sx_tangent_basis(n):
    """:func:`tangent_basis` on SX."""
    x, y, z = n[0], n[1], n[2]
    e1 = ca.if_else(ca.fabs(x) < 0.8, ca.vertcat(0.0, z, -y), ca.vertcat(-z, 0.0, x))
    e1 = e1 / ca.sqrt(e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2])
    a, b, c = e1[0], e1[1], e1[2]
    return ca.horzcat(e1, ca.vertcat(y * c - z * b, z * a - x * c, x * b - y * a))


def _sx_update(x, P, y, H, R):
    """The EKF update of :meth:`_PoleFilter.apply` (gain, Joseph form): (x, P, NIS, S)."""
    S = H @ P @ H.T + R
    S_inv = ca.inv(S)
    K = P @ H.T @ S_inv
    I_KH = ca.SX.eye(x.numel()) - K @ H
    return x + K @ y, I_KH @ P @ I_KH.T + K @ R @ K.T, ca.bilin(S_inv, y, y), S


def _sx_projection(x):
    """:func:`project_unit_axis`'s map of the state and its Jacobian J, on SX."""
    n_raw, om = x[6:9], x[9:12]
    n = n_raw / ca.norm_2(n_raw)
    Pn = ca.SX.eye(3) - n @ n.T
    dn = Pn / ca.norm_2(n_raw)
    no = ca.dot(n, om)
    J = ca.SX.eye(12)
    J[6:9, 6:9] = dn
    J[9:12, 9:12] = Pn
    J[9:12, 6:9] = -(n @ om.T + no * ca.SX.eye(3)) @ dn
    return ca.vertcat(x[0:6], n, om - no * n), J


def _finite(*exprs):
    """1 if every element is finite (NaN compares false)."""
    ok = 1
    for e in exprs:
        for i in range(e.numel()):
            ok = ca.logic_and(ok, ca.fabs(e[i]) < ca.inf)
    return ok


@dataclass(frozen=True)
class FilterFunctions:
    """The compiled predict and update of both pole filters (:func:`filter_functions`)."""

    # (x4, P, h (ATT_SEGMENTS), acc (3 x ATT_SEGMENTS)) -> (x, P, alive): AttachedPoleEKF._propagate
    att_predict: ca.Function
    # (x4, P, d, n_meas, R_d) -> (x, P, NIS): AttachedPoleEKF.innovation + apply
    att_update: ca.Function
    # (s_p, P, p_meas, n_meas) -> (s_p, P, NIS, log-likelihood): FreePoleEKF.innovation + apply
    free_update: ca.Function
    # (s_p, P, h (FREE_STEPS)) -> (s_p, P, both projected): FreePoleEKF.step in flight / at rest
    free_ahead: ca.Function
    rest_ahead: ca.Function


@functools.lru_cache(maxsize=8)
def filter_functions_symbolic(pole: PoleConfig, cfg: EstimatorConfig) -> FilterFunctions:
    """The pole filters' steps for ``pole`` with ``cfg``'s noise, as SX functions
    (a zero step size marks an unused slot)."""
    fns = _sx_pole_functions(pole)
    L, ang = pole.L, cfg.noise_ang**2

    att_predict = attached_predict_symbolic(pole, cfg, ATT_SEGMENTS)

    x, P = ca.SX.sym("x", 4), ca.SX.sym("P", 4, 4)

    d, n_meas, R_d = ca.SX.sym("d", 3), ca.SX.sym("n_meas", 3), ca.SX.sym("R_d", 3, 3)
    n, J = fns.att_axis(x)
    B = _sx_tangent_basis(n)
    R = ca.diagcat(R_d, ang * ca.SX.eye(2))
    y = ca.vertcat(d - L * n, B.T @ n_meas)
    xu, Pu, nis, _S = _sx_update(x, P, y, ca.vertcat(L * J, B.T @ J), R)
    att_update = ca.Function("att_update", [x, P, d, n_meas, R_d], [xu, Pu, nis])

    s, Ps = ca.SX.sym("s_p", 12), ca.SX.sym("P", 12, 12)
    p_meas = ca.SX.sym("p_meas", 3)
    B = _sx_tangent_basis(s[6:9])
    H = ca.SX.zeros(5, 12)
    H[0:3, 0:3] = ca.SX.eye(3)
    H[3:5, 6:9] = B.T
    R = ca.diag(ca.vertcat(*[cfg.noise_pos**2] * 3, ang, ang))
    y = ca.vertcat(p_meas - s[0:3], B.T @ n_meas)
    su, Pu, nis, S = _sx_update(s, Ps, y, H, R)
    su, J = _sx_projection(su)
    M = J @ Pu @ J.T
    loglik = -0.5 * (nis + ca.log(ca.det(S)) + 5 * math.log(2 * math.pi))
    free_update = ca.Function(
        "free_update", [s, Ps, p_meas, n_meas], [su, 0.5 * (M + M.T), nis, loglik]
    )

    # the steps looped by mapaccum (see att_seg), the projection at the end
    z, h = ca.SX.sym("z", 156), ca.SX.sym("h")
    sm, Pm, hf = ca.MX.sym("s_p", 12), ca.MX.sym("P", 12, 12), ca.MX.sym("h", FREE_STEPS)
    xs, Ps = ca.SX.sym("x", 12), ca.SX.sym("P", 12, 12)
    x_p, J = _sx_projection(xs)
    M = J @ Ps @ J.T
    project = ca.Function("project", [xs, Ps], [x_p, 0.5 * (M + M.T)])
    ahead = []
    for resting in (False, True):
        s1, P1 = free_step_symbolic(pole, cfg, resting)(z[0:12], ca.reshape(z[12:156], 12, 12), h)
        step = ca.Function("free_seg", [z, h], [ca.vertcat(s1, ca.vec(P1))])
        z_end = step.mapaccum(FREE_STEPS)(ca.vertcat(sm, ca.vec(Pm)), hf.T)[:, FREE_STEPS - 1]
        sk, Pk = z_end[0:12], ca.reshape(z_end[12:156], 12, 12)
        name = "rest_ahead" if resting else "free_ahead"
        outs = [sk, Pk, *project(sk, Pk)]
        ahead.append(ca.Function(name, [sm, Pm, hf], [ca.densify(o) for o in outs]))
    return FilterFunctions(att_predict, att_update, free_update, ahead[0], ahead[1])


@functools.lru_cache(maxsize=16)
def attached_predict_symbolic(pole: PoleConfig, cfg: EstimatorConfig, segments: int) -> ca.Function:
    """:meth:`AttachedPoleEKF._propagate` through up to ``segments`` steps,
    ``(x, P, h (segments), acc (3 x segments)) -> (x, P, alive)``."""
    fns, L = _sx_pole_functions(pole), pole.L
    # One attached step on z = (x, P, alive), u = (h, acc), looped by mapaccum: the
    # compiled code holds the step once (code size, not arithmetic, is what a cold
    # cache pays for in the flight loop).
    z, u = ca.SX.sym("z", 21), ca.SX.sym("u", 4)
    x, P, alive, h = z[0:4], ca.reshape(z[4:20], 4, 4), z[20], u[0]
    qn = cfg.attached_accel_noise**2
    xn, F = fns.att_step(x, u[1:4], h)
    Q = ca.SX.zeros(4, 4)
    Q[0, 0] = Q[1, 1] = qn * h**3 / 3
    Q[0, 2] = Q[2, 0] = Q[1, 3] = Q[3, 1] = qn * h**2 / 2
    Q[2, 2] = Q[3, 3] = qn * h
    Pn = F @ P @ F.T + Q
    fin = _finite(xn, Pn)
    use = ca.logic_and(ca.logic_and(alive, h > 0), fin)
    r = ca.sqrt(xn[0] * xn[0] + xn[1] * xn[1])
    max_ab = 0.98 * L
    scale = ca.if_else(r > max_ab, max_ab / r, 1.0)  # AttachedPoleEKF._clamped
    z_next = ca.vertcat(
        ca.if_else(use, ca.vertcat(xn[0:2] * scale, xn[2:4]), x),
        ca.vec(ca.if_else(use, Pn, P)),
        ca.logic_and(alive, ca.logic_or(h <= 0, fin)),
    )
    loop = ca.Function("att_seg", [z, u], [z_next]).mapaccum("att_segs", segments)
    xm, Pm = ca.MX.sym("x", 4), ca.MX.sym("P", 4, 4)
    hs, accs = ca.MX.sym("h", segments), ca.MX.sym("acc", 3, segments)
    z_end = loop(ca.vertcat(xm, ca.vec(Pm), 1), ca.vertcat(hs.T, accs))[:, segments - 1]
    att_predict = ca.Function(
        "att_predict", [xm, Pm, hs, accs], [z_end[0:4], ca.reshape(z_end[4:20], 4, 4), z_end[20]]
    )

    return att_predict


@functools.lru_cache(maxsize=16)
def free_step_symbolic(pole: PoleConfig, cfg: EstimatorConfig, resting: bool) -> ca.Function:
    """:meth:`FreePoleEKF.step` on SX, ``(s_p, P, h) -> (s_p, P)``; h = 0 changes nothing."""
    s, P, h = ca.SX.sym("s_p", 12), ca.SX.sym("P", 12, 12), ca.SX.sym("h")
    if resting:  # p and n a random walk
        qr = cfg.rest_noise**2
        n = s[6:9]
        Q = ca.SX.zeros(12, 12)
        Q[0:3, 0:3] = qr * h * ca.SX.eye(3)
        Q[6:9, 6:9] = qr * h * (ca.SX.eye(3) - n @ n.T)
        sn, Pn = s, P + Q
    else:
        qa, qw = cfg.free_accel_noise**2, cfg.free_ang_accel_noise**2
        sn, Pn = _sx_pole_functions(pole).free_predict(s, P, h, qa, qw)
    outs = [ca.if_else(h > 0, sn, s), ca.if_else(h > 0, Pn, P)]
    return ca.Function("rest_step" if resting else "free_step1", [s, P, h], outs)


@functools.lru_cache(maxsize=8)
def filter_functions(pole: PoleConfig, cfg: EstimatorConfig) -> FilterFunctions:
    """:func:`filter_functions_symbolic`, compiled (cached on disk like :func:`pole_functions`)."""
    names = [f.name for f in dataclasses.fields(FilterFunctions)]

    def build() -> list[ca.Function]:
        fns = filter_functions_symbolic(pole, cfg)
        return [getattr(fns, name) for name in names]

    return FilterFunctions(*_CACHE.by_label(names, build, cfg.jit, repr((pole, cfg)))[0])


# --------------------------------------------------------------------------- helpers


def tangent_basis(n: np.ndarray) -> np.ndarray:
    """3x2 orthonormal basis of the plane normal to the unit vector n."""
    x, y, z = float(n[0]), float(n[1]), float(n[2])
    # e1 = n x e_x (or n x e_y near the x axis), e2 = n x e1; written out, since
    # np.cross costs ~10 us and this runs on every frame.
    e1 = (0.0, z, -y) if abs(x) < 0.8 else (-z, 0.0, x)
    r = math.sqrt(e1[0] ** 2 + e1[1] ** 2 + e1[2] ** 2)
    a, b, c = e1[0] / r, e1[1] / r, e1[2] / r
    return np.array([[a, y * c - z * b], [b, z * a - x * c], [c, x * b - y * a]])


def axis_of(q: np.ndarray) -> np.ndarray:
    """The pole body's z axis R(q) e_z, i.e. n (the pole's axis)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


@functools.lru_cache(maxsize=16)
def gate_threshold(probability: float, dof: int) -> float:
    return float(chi2.ppf(probability, dof))


@dataclass
class Innovation:
    """One measurement against one filter: residual, its covariance, NIS, log-likelihood."""

    z: np.ndarray
    hx: np.ndarray
    H: np.ndarray
    R: np.ndarray
    y: np.ndarray
    S: np.ndarray
    nis: float
    S_inv: np.ndarray | None = None

    @property
    def dof(self) -> int:
        return len(self.y)

    @property
    def log_likelihood(self) -> float:
        sign, logdet = np.linalg.slogdet(self.S)
        return -0.5 * (self.nis + logdet + len(self.y) * math.log(2 * math.pi))


@dataclass
class CompiledInnovation:
    """An innovation from a compiled update (:class:`FilterFunctions`): its NIS and
    log-likelihood, and the posterior (unit axis projected); ``gated``: the gate was
    applied inside as well (``frame_step``), and x, P are the prior if it failed."""

    nis: float
    dof: int
    x: np.ndarray
    P: np.ndarray
    log_likelihood: float = math.nan
    gated: bool = False


class _PoleFilter:
    """filterpy EKF + gate + consecutive-rejection counter shared by both modes."""

    dim: int

    def __init__(self, cfg: EstimatorConfig):
        self.cfg = cfg
        self.ekf = ExtendedKalmanFilter(dim_x=self.dim, dim_z=5)
        self.ekf.x = np.zeros(self.dim)
        self._eye = np.eye(self.dim)
        self.t = 0.0
        self.nis: float | None = None
        self.rejected = False
        self.consecutive_rejections = 0
        self.updates = 0
        self.rejections = 0

    @property
    def x(self) -> np.ndarray:
        return self.ekf.x

    @property
    def P(self) -> np.ndarray:
        return self.ekf.P

    def apply(self, inn: Innovation | CompiledInnovation) -> bool:
        """Gate and, if accepted, update; returns whether it was accepted."""
        self.nis = inn.nis
        self.rejected = inn.nis > gate_threshold(self.cfg.gate_probability, inn.dof)
        compiled = isinstance(inn, CompiledInnovation)
        if compiled and inn.gated:  # its state is the prior if the same gate failed
            self.ekf.x, self.ekf.P = inn.x, inn.P
        if self.rejected:
            self.rejections += 1
            self.consecutive_rejections += 1
            return False
        self.consecutive_rejections = 0
        self.updates += 1
        if compiled:
            self.ekf.x, self.ekf.P = inn.x, inn.P
            return True
        # filterpy's ExtendedKalmanFilter.update written out (the same gain and
        # Joseph form), with the S^-1 the gate used: its generic version
        # (callbacks, deepcopy, posterior copies) costs ~30 us more per frame.
        H, R, P = inn.H, inn.R, self.ekf.P
        S_inv = np.linalg.inv(inn.S) if inn.S_inv is None else inn.S_inv
        K = P @ H.T @ S_inv
        self.ekf.x = self.ekf.x + K @ inn.y
        I_KH = self._eye - K @ H
        self.ekf.P = I_KH @ P @ I_KH.T + K @ R @ K.T
        self._after_update()
        return True

    def _after_update(self) -> None:
        pass

    @staticmethod
    def _innovation(z, hx, H, R, P) -> Innovation:
        y = z - hx
        S = H @ P @ H.T + R
        S_inv = np.linalg.inv(S)
        return Innovation(z, hx, H, R, y, S, float(y @ S_inv @ y), S_inv)


# --------------------------------------------------------------------------- attached


class AttachedPoleEKF(_PoleFilter):
    """Pole balanced on the vehicle: x = (a, b, a', b'), eqs. (26)-(29), (47)-(48)."""

    dim = 4

    def __init__(self, pole: PoleConfig, cfg: EstimatorConfig):
        super().__init__(cfg)
        self.pole = pole
        fns = pole_functions(pole, cfg.jit)
        self._step = _Fast(fns.att_step)
        self._axis = _Fast(fns.att_axis)
        self._force = _Fast(fns.att_force)
        self._max_ab = 0.98 * pole.L
        self._q: dict[float, np.ndarray] = {}  # process noise per step size
        self._fast = cfg.jit
        if self._fast:
            ff = filter_functions(pole, cfg)
            self._c_predict, self._c_update = _Fast(ff.att_predict), _Fast(ff.att_update)

    def reset(self, t: float, ab: np.ndarray, ab_std: float) -> None:
        """Start from a measured deflection, rates unknown (1 rad/s of tilt rate)."""
        self.ekf.x = np.array([ab[0], ab[1], 0.0, 0.0])
        self._clamp()
        rate_std = self.pole.L * 1.0
        self.ekf.P = np.diag([ab_std**2, ab_std**2, rate_std**2, rate_std**2])
        self.t = t
        self.consecutive_rejections = 0

    def _clamp(self) -> None:
        self.ekf.x = self._clamped(self.ekf.x)

    def _clamped(self, x: np.ndarray) -> np.ndarray:
        r = math.hypot(x[0], x[1])
        if r > self._max_ab:  # zeta = 0 is the model's singularity (pole horizontal)
            x = x.copy()
            x[0:2] *= self._max_ab / r
        return x

    def step(self, x: np.ndarray, P: np.ndarray, h: float, acc: np.ndarray):
        """One RK4 step of (47)-(48) with white noise on (a'', b'')."""
        xn, F = self._step(x, acc, h)
        Q = self._q.get(h)
        if Q is None:
            if len(self._q) > 64:  # step sizes: a handful in lockstep, more in real time
                self._q.clear()
            q = self.cfg.attached_accel_noise**2
            Q = np.zeros((4, 4))
            Q[0, 0] = Q[1, 1] = q * h**3 / 3
            Q[0, 2] = Q[2, 0] = Q[1, 3] = Q[3, 1] = q * h**2 / 2
            Q[2, 2] = Q[3, 3] = q * h
            Q.flags.writeable = False
            self._q[h] = Q
        return xn, F @ P @ F.T + Q

    def _propagate(self, x: np.ndarray, P: np.ndarray, segments) -> tuple[np.ndarray, np.ndarray]:
        """RK4 through the segments, kept inside the model's domain at every step.

        Over a long interval (frames lost, the vehicle flying its own manoeuvre)
        the modelled pole can swing down to zeta = 0, where (47)-(48) are
        singular: each step starts from a clamped deflection, and a step that
        still leaves the domain (NaN) ends the propagation there; the pole has
        fallen off the model, and the next frames reset or free it."""
        if self._fast:
            return self._propagate_compiled(x, P, segments)
        for h, acc in segments:
            xn, Pn = self.step(x, P, h, acc)
            if not (np.all(np.isfinite(xn)) and np.all(np.isfinite(Pn))):
                break
            x, P = self._clamped(xn), Pn
        return x, P

    def _propagate_compiled(self, x: np.ndarray, P: np.ndarray, segments):
        """:meth:`_propagate`, ``ATT_SEGMENTS`` steps per compiled call."""
        if isinstance(segments, list):
            segments = list(zip(*segments, strict=True)) or [(), ()]
            h, acc = np.array(segments[0], dtype=float), np.array(segments[1], dtype=float)
        else:
            h, acc = segments.h, segments.acc
        K = ATT_SEGMENTS
        for i in range(0, len(h), K):
            hk, ak = np.zeros(K), np.zeros((K, 3))
            hk[: len(h) - i], ak[: len(h) - i] = h[i : i + K], acc[i : i + K]
            x, P, alive = self._c_predict.flat(x, P.ravel(order="F"), hk, ak.ravel())
            P = P.reshape((4, 4), order="F")
            if not alive[0]:
                break
        return x, P

    def predict(self, segments: list[tuple[float, np.ndarray]], t: float) -> None:
        self.ekf.x, self.ekf.P = self._propagate(self.ekf.x, self.ekf.P, segments)
        self.t = t

    def predicted(self, segments) -> tuple[np.ndarray, np.ndarray]:
        return self._propagate(self.ekf.x, self.ekf.P, segments)

    def axis(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n, J = self._axis(x)
        return n, J

    def innovation(
        self, d: np.ndarray | None, n_meas: np.ndarray, R_d: np.ndarray | None
    ) -> Innovation:
        """Against the pole's offset from the vehicle d = p_p - p_q (if given, with
        covariance R_d) and its axis; h = (L n(a, b), B^T n(a, b)), (26)-(27)."""
        if self._fast and d is not None:
            x, P, nis = self._c_update.flat(
                self.ekf.x, self.ekf.P.ravel(order="F"), d, n_meas, R_d.ravel(order="F")
            )
            return CompiledInnovation(float(nis[0]), 5, x, P.reshape((4, 4), order="F"))
        n, J = self.axis(self.ekf.x)
        B = tangent_basis(n)
        ang = self.cfg.noise_ang**2
        zn, Hn = B.T @ n_meas, B.T @ J
        if d is None:
            return self._innovation(zn, np.zeros(2), Hn, ang * np.eye(2), self.ekf.P)
        L = self.pole.L
        R = np.zeros((5, 5))
        R[0:3, 0:3] = R_d
        R[3:5, 3:5] = ang * np.eye(2)
        z = np.concatenate([d, zn])
        hx = np.concatenate([L * n, [0.0, 0.0]])
        return self._innovation(z, hx, np.vstack([L * J, Hn]), R, self.ekf.P)

    def absolute_innovation(
        self, p_q: np.ndarray, P_q: np.ndarray, p_meas: np.ndarray, n_meas: np.ndarray
    ) -> Innovation:
        """Against the pole's absolute position (vehicle prior p_q, P_q) and axis;
        the same observable as the free filter's, for the release likelihood test."""
        n, J = self.axis(self.ekf.x)
        B = tangent_basis(n)
        L = self.pole.L
        R = np.zeros((5, 5))
        R[0:3, 0:3] = self.cfg.noise_pos**2 * np.eye(3) + P_q
        R[3:5, 3:5] = self.cfg.noise_ang**2 * np.eye(2)
        z = np.concatenate([p_meas, B.T @ n_meas])
        hx = np.concatenate([p_q + L * n, [0.0, 0.0]])
        return self._innovation(z, hx, np.vstack([L * J, B.T @ J]), R, self.ekf.P)

    def normal_force(self, R: np.ndarray, a_q: float) -> float:
        """F_N / m_p of the vehicle on the pole, (63) generalised to 3D."""
        return float(self._force(self.ekf.x, R.ravel(), a_q)[0][0])


# --------------------------------------------------------------------------- free


def project_unit_axis(x: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """n <- n/|n|, Omega <- Omega - (n.Omega) n and P <- J P J^T (module docstring)."""
    n_raw = x[6:9]
    r = float(np.linalg.norm(n_raw))
    n = n_raw / r
    om = x[9:12]
    Pn = _EYE3 - np.outer(n, n)
    dn = Pn / r
    no = float(n @ om)
    # J is the identity but for its (n, Omega) rows, which only touch (n, Omega)
    # columns: J P J^T is done on that 6x6 block's rows and columns (~4x cheaper).
    Jb = np.zeros((6, 6))
    Jb[0:3, 0:3] = dn
    Jb[3:6, 3:6] = Pn
    Jb[3:6, 0:3] = -(np.outer(n, om) + no * _EYE3) @ dn
    x = x.copy()
    x[6:9] = n
    x[9:12] = om - no * n
    M = P.copy()
    M[6:12, :] = Jb @ P[6:12, :]
    M[:, 6:12] = M[:, 6:12] @ Jb.T
    return x, 0.5 * (M + M.T)


class FreePoleEKF(_PoleFilter):
    """Pole in free flight: x = s_p = (p, v, n, Omega), eqs. (16), (22), (25) with drag."""

    dim = 12

    def __init__(self, pole: PoleConfig, cfg: EstimatorConfig):
        super().__init__(cfg)
        self.pole = pole
        fns = pole_functions(pole, cfg.jit)
        self._step = _Fast(fns.free_step)
        # compiled ~8 us per step; in the VM ~40 us, slower than numpy's ~24 us
        self._predict = _Fast(fns.free_predict) if cfg.jit else None
        self._fast = cfg.jit
        if self._fast:
            ff = filter_functions(pole, cfg)
            self._c_update = _Fast(ff.free_update)
            self._c_ahead, self._c_rest = _Fast(ff.free_ahead), _Fast(ff.rest_ahead)
        self._qa, self._qw = cfg.free_accel_noise**2, cfg.free_ang_accel_noise**2
        self.resting = False
        self._H = np.zeros((5, 12))
        self._H[0:3, 0:3] = _EYE3
        self._R = np.diag([cfg.noise_pos**2] * 3 + [cfg.noise_ang**2] * 2)

    def start(self, t: float, s_p: np.ndarray, P: np.ndarray) -> None:
        x, P = project_unit_axis(np.asarray(s_p, dtype=float), P)
        self.ekf.x, self.ekf.P, self.t = x, P, t
        self.consecutive_rejections = 0
        self.resting = False

    def set_resting(self, dt: float) -> None:
        """The pole lies on the ground: v = Omega = 0 exactly, p and n a slow random walk.

        The contact happened within ``dt`` of now, so p and n get the variance of
        the motion over ``dt`` that the stop may have cut short.
        """
        self.resting = True
        x, P = self.ekf.x.copy(), self.ekf.P.copy()
        n = x[6:9]
        P[0:3, 0:3] += (float(np.linalg.norm(x[3:6])) * dt) ** 2 * np.eye(3)
        P[6:9, 6:9] += (float(np.linalg.norm(x[9:12])) * dt) ** 2 * (np.eye(3) - np.outer(n, n))
        x[3:6] = 0.0
        x[9:12] = 0.0
        for block in (slice(3, 6), slice(9, 12)):
            P[block, :] = 0.0
            P[:, block] = 0.0
        self.ekf.x, self.ekf.P = x, P

    def reset(self, t: float, p: np.ndarray, n: np.ndarray) -> None:
        """Start from one measurement: p and n measured, v and Omega unknown."""
        x = np.concatenate([p, np.zeros(3), n, np.zeros(3)])
        P = np.diag(
            [self.cfg.noise_pos**2] * 3 + [3.0**2] * 3 + [self.cfg.noise_ang**2] * 3 + [5.0**2] * 3
        )
        self.start(t, x, P)

    def step(self, x: np.ndarray, P: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
        if self.resting:
            q = self.cfg.rest_noise**2 * h
            n = x[6:9]
            Q = np.zeros((12, 12))
            Q[0:3, 0:3] = q * np.eye(3)
            Q[6:9, 6:9] = q * (np.eye(3) - np.outer(n, n))
            return x, P + Q
        if self._predict is not None:
            return tuple(self._predict(x, P.ravel(order="F"), h, self._qa, self._qw))
        xn, A = self._step(x, h)
        Ah = A * h
        F = _EYE12 + Ah + 0.5 * Ah @ Ah
        n = xn[6:9]
        Q = self._q_linear(h).copy()
        Pn = _EYE3 - np.outer(n, n)
        qw = self.cfg.free_ang_accel_noise**2
        nx = models.skew(n)
        Q[6:9, 6:9] = (qw * h**3 / 3) * Pn
        Q[6:9, 9:12] = (-qw * h**2 / 2) * nx
        Q[9:12, 6:9] = Q[6:9, 9:12].T
        Q[9:12, 9:12] = (qw * h) * Pn
        # F keeps the constraint's tangent space to the order of the step, so the
        # covariance projection is left to the update; the state is renormalised.
        xn[6:9] /= math.sqrt(xn[6] ** 2 + xn[7] ** 2 + xn[8] ** 2)
        xn[9:12] -= (xn[6:9] @ xn[9:12]) * xn[6:9]
        return xn, F @ P @ F.T + Q

    @functools.lru_cache(maxsize=8)  # noqa: B019 - one filter per estimator, few step sizes
    def _q_linear(self, h: float) -> np.ndarray:
        """The (p, v) part of Q: white acceleration noise on (16)."""
        qa = self.cfg.free_accel_noise**2
        Q = np.zeros((12, 12))
        Q[0:3, 0:3] = qa * h**3 / 3 * _EYE3
        Q[0:3, 3:6] = Q[3:6, 0:3] = qa * h**2 / 2 * _EYE3
        Q[3:6, 3:6] = qa * h * _EYE3
        return Q

    def _steps(self, t: float) -> list[float]:
        """The step sizes from the filter time to ``t``."""
        hs, rest = [], t - self.t
        while rest > 1e-9:
            h = min(rest, self.cfg.max_step)
            hs.append(h)
            rest -= h
        return hs

    def _ahead(self, hs: list[float], project: bool) -> tuple[np.ndarray, np.ndarray]:
        """The steps ``hs`` from the filter state, ``FREE_STEPS`` per compiled call."""
        fn, K = self._c_rest if self.resting else self._c_ahead, FREE_STEPS
        x, P = self.ekf.x, self.ekf.P
        for i in range(0, max(len(hs), 1), K):
            chunk = hs[i : i + K]
            out = fn.flat(x, P.ravel(order="F"), chunk + [0.0] * (K - len(chunk)))
            x, P = out[0], out[1].reshape((12, 12), order="F")
        return (out[2], out[3].reshape((12, 12), order="F")) if project else (x, P)

    def predicted(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if self._fast:
            return self._ahead(self._steps(t), project=True)
        x, P = self.ekf.x, self.ekf.P
        for h in self._steps(t):
            x, P = self.step(x, P, h)
        return project_unit_axis(x, P)

    def predict(self, t: float) -> None:
        x, P = self.ekf.x, self.ekf.P
        if self._fast and self.resting:
            x, P = self._ahead(self._steps(t), project=False)
        else:
            for h in self._steps(t):
                x, P = self.step(x, P, h)
        self.ekf.x, self.ekf.P, self.t = x, P, t  # projected at the update

    def innovation(self, p_meas: np.ndarray, n_meas: np.ndarray) -> Innovation:
        """h = (p, B^T n), linear in s_p for the basis B of the predicted axis."""
        if self._fast:
            x, P, nis, ll = self._c_update.flat(
                self.ekf.x, self.ekf.P.ravel(order="F"), p_meas, n_meas
            )
            P = P.reshape((12, 12), order="F")
            return CompiledInnovation(float(nis[0]), 5, x, P, float(ll[0]))
        x = self.ekf.x
        B = tangent_basis(x[6:9])
        H = self._H.copy()
        H[3:5, 6:9] = B.T
        z = np.empty(5)
        z[0:3] = p_meas
        z[3:5] = B.T @ n_meas
        hx = np.zeros(5)
        hx[0:3] = x[0:3]
        return self._innovation(z, hx, H, self._R, self.ekf.P)

    def _after_update(self) -> None:
        self.ekf.x, self.ekf.P = project_unit_axis(self.ekf.x, self.ekf.P)


# --------------------------------------------------------------------------- output


@dataclass
class PoleEstimateMsg(Message):
    """``/estimate/pole``: the pole estimate at ``t`` (DESIGN.md, issue 5)."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.PoleEstimate"
    t: float
    mode: str  # "attached" | "free"
    p: list[float]
    v: list[float]
    n: list[float]
    omega: list[float]
    a: float | None
    b: float | None
    a_dot: float | None
    b_dot: float | None
    cov_diag: list[float]
    nis: float | None
    rejected: bool


@dataclass(frozen=True)
class PoleEstimate:
    """The pole at time ``t``: free-flight state s_p always, (a, b, a', b') when attached.

    ``cov_diag``: variances of (a, b, a', b') when attached, of s_p when free.
    ``nis``/``rejected``: the newest pole measurement (None before the first).
    """

    t: float
    mode: str
    s_p: np.ndarray  # (p, v, n, Omega), 12
    ab: np.ndarray | None  # (a, b, a', b') when attached
    cov: np.ndarray
    nis: float | None
    rejected: bool
    valid: bool = True

    @property
    def p(self) -> np.ndarray:
        return self.s_p[0:3]

    @property
    def v(self) -> np.ndarray:
        return self.s_p[3:6]

    @property
    def n(self) -> np.ndarray:
        return self.s_p[6:9]

    @property
    def omega(self) -> np.ndarray:
        return self.s_p[9:12]

    @property
    def tilt(self) -> float:
        """Angle of n from the vertical, rad."""
        return math.acos(max(-1.0, min(1.0, float(self.s_p[8]))))

    def message(self) -> PoleEstimateMsg:
        s = self.s_p.tolist()  # one conversion, then list slices (runs every tick)
        ab = [None] * 4 if self.ab is None else self.ab.tolist()
        return PoleEstimateMsg(
            t=self.t, mode=self.mode, p=s[0:3], v=s[3:6], n=s[6:9], omega=s[9:12],
            a=ab[0], b=ab[1], a_dot=ab[2], b_dot=ab[3],
            cov_diag=self.cov.diagonal().tolist(), nis=self.nis, rejected=self.rejected,
        )  # fmt: skip
