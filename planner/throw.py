"""The throw maneuver: optimal control problem (65) of the seed, solved with CasADi + Ipopt.

Transcription: multiple shooting on ``N`` equal intervals of the 2D model
(51)-(60), inputs piecewise linear between the nodes (exactly what the plan file
says the inputs are, so the plan, the verification and the vehicle all fly the
same input). Each interval is integrated by RK4 with a few substeps, and the
cost of (65) is integrated by the same RK4 stages as a quadrature state, so the
cost is the integral along the very trajectory the constraints describe.

Why multiple shooting and not collocation: with the inputs piecewise linear the
shooting map is the exact continuous model up to RK4's O(h^4) error, which is
what the built-in re-integration check measures; the decision vector is small
(9 values per node) and its Hessian banded, so Ipopt's iterations are cheap.

Why the derivatives are assembled by hand: CasADi's automatic Jacobian and
Hessian of the whole NLP (SX) costs ~200 ms to build for 100 nodes, over the
cold-plan budget. Every interval has the same function of only 11 local
variables (X_k, U_k, U_{k+1}), so its gradient, Jacobian and Lagrangian Hessian
are differentiated once as small SX functions, evaluated for all intervals by
one ``map`` and scattered into the global sparse matrices by constant sparse
matrices (the Hessian blocks of neighbouring intervals overlap in U_{k+1} and
are summed). Build ~20 ms, evaluation as fast as expanded SX.

The problem data that change between requests (T, L, weights, bounds, s_T,
u_T) are NLP parameters or variable bounds, so one built solver serves every
request of the same node count, and a re-solve can start from the previous
primal and dual solution (:meth:`ThrowTranscription.solve` ``warm=``).

Constraints: s(0) = 0 and u(0) = (g, 0) (hover at the origin, pole upright),
s(T) = s_T and u(T) = u_T as fixed variables; a_q in [a_q_min, a_q_max] and
|Omega_y| <= omega_max as variable bounds; F_N >= 0 (64) at the nodes 0..N-1
(at node N the inputs and state are fixed to the release, F_N(s_T, u_T) = 0).
With ``ThrowConfig.input_lag`` (the default) also, per interval, the commands that
make the vehicle's lagged thrust and rate fly the plan within the input bounds and
|dOmega_y/dt| <= ang_accel_max (:func:`_lag_commands`): linear rows, no Hessian.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

from planner.config import PoleConfig, ThrowConfig, VehicleConfig
from planner.errors import DesignConditionError, InfeasibleProblemError, PlannerError
from planner.models import (
    G,
    normal_force_2d,
    release_half_length,
    release_thrust,
    throw_dynamics_2d,
)
from planner.plan import INPUT_NAMES, STATE_NAMES, Plan, check_verification

log = logging.getLogger(__name__)

__all__ = [
    "INPUT_NAMES",
    "STATE_NAMES",
    "ThrowSolution",
    "ThrowTranscription",
    "build_plan",
    "check_design_condition",
    "plan_throw",
    "reintegrate",
    "transcription",
]

NX, NU = 7, 2
NZ = NX + NU  # decision values per node
NY = NX + 2 * NU  # local variables of one interval: X_k, U_k, U_{k+1}
NP = 7  # parameters: T, L, w_alpha, w_a, w_omega, thrust_tau, rate_tau
#: Per interval with the input lag (``ThrowConfig.input_lag``): the commands at its two
#: ends that make the lagged inputs follow the plan (a_q, Omega_y each), and dOmega_y/dt.
N_LAG = 5

#: RK4 substeps per interval. One is enough for the Fig. 5 problem at 100 nodes
#: (re-integration error ~1e-5 m, see tests/planner/test_throw.py); more for few nodes.
RK4_SUBSTEPS = 1

_IPOPT_COMMON = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.hessian_approximation": "exact",
    "ipopt.max_iter": 500,
    "ipopt.tol": 1e-8,
    # MUMPS' own scaling costs ~30 % of a warm solve and buys nothing on this
    # well-scaled problem (bench/README.md).
    "ipopt.mumps_permuting_scaling": 0,
    "ipopt.mumps_scaling": 0,
}
_IPOPT_WARM = {
    "ipopt.warm_start_init_point": "yes",
    "ipopt.warm_start_bound_push": 1e-9,
    "ipopt.warm_start_bound_frac": 1e-9,
    "ipopt.warm_start_slack_bound_push": 1e-9,
    "ipopt.warm_start_slack_bound_frac": 1e-9,
    "ipopt.warm_start_mult_bound_push": 1e-9,
    "ipopt.mu_init": 1e-6,
}


def _rk4_interval(substeps: int, nodes: int) -> ca.Function:
    """One shooting interval: (X_k, U_k, U_{k+1}, p) -> (X_{k+1}, cost over the interval)."""
    y = ca.SX.sym("y", NY)
    p = ca.SX.sym("p", NP)
    x0, u0, u1 = y[:NX], y[NX:NZ], y[NZ:]
    T, L, w_alpha, w_a, w_omega = (p[i] for i in range(5))
    dt = T / nodes / substeps

    def rhs(x, tau):
        u = u0 + (u1 - u0) * tau  # piecewise-linear input, tau in [0, 1] over the interval
        cost = w_alpha * x[5] ** 2 + w_a * (u[0] - G) ** 2 + w_omega * u[1] ** 2  # (65)
        return throw_dynamics_2d(x, u, L), cost

    x, J = x0, 0
    for j in range(substeps):
        ta, tm, tb = j / substeps, (j + 0.5) / substeps, (j + 1) / substeps
        k1, l1 = rhs(x, ta)
        k2, l2 = rhs(x + dt / 2 * k1, tm)
        k3, l3 = rhs(x + dt / 2 * k2, tm)
        k4, l4 = rhs(x + dt * k3, tb)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        J = J + dt / 6 * (l1 + 2 * l2 + 2 * l3 + l4)
    return ca.Function("interval", [y, p], [x, J])


def _lag_commands(y, p, nodes: int):
    """What one interval asks of the vehicle's lagged inputs: (N_LAG,) values.

    The vehicle's thrust and body rates follow their commands c with first-order lags
    (``vehicle.thrust_tau``, ``rate_tau``). They fly the plan's input u exactly when
    c = u + tau du/dt; on an interval u is linear, so c is too, and it is within the
    input bounds on the whole interval when it is at both ends. The vehicle's
    angular acceleration is then du/dt of Omega_y, bounded by ``ang_accel_max``.
    Without these the plan's last interval asks for ~300 m/s^3 and ~275 rad/s^2:
    commands beyond the bounds a vehicle with a slower inner loop cannot make.
    """
    u0, u1 = y[NX:NZ], y[NZ:]
    slope = (u1 - u0) * nodes / p[0]
    tau = ca.vertcat(p[5], p[6])
    c0, c1 = u0 + tau * slope, u1 + tau * slope
    return ca.vertcat(c0[0], c1[0], c0[1], c1[1], slope[1])


def _scatter(rows, cols, shape, triu=False):
    """Sparsity of (rows, cols) triplets (duplicates summed) and the summing matrix.

    Returns ``(sparsity, S)`` with ``nonzeros = S @ values`` for triplet values.
    """
    rows, cols = np.asarray(rows), np.asarray(cols)
    if triu:
        rows, cols = np.minimum(rows, cols), np.maximum(rows, cols)
    key = cols * shape[0] + rows  # column-major, CasADi's nonzero order
    uniq, inv = np.unique(key, return_inverse=True)
    sp = ca.Sparsity.triplet(
        shape[0], shape[1], (uniq % shape[0]).tolist(), (uniq // shape[0]).tolist()
    )
    S = ca.DM(
        ca.Sparsity.triplet(len(uniq), len(rows), inv.tolist(), list(range(len(rows)))),
        np.ones(len(rows)),
    )
    return sp, S


class ThrowTranscription:
    """The NLP of problem (65) for a fixed node count, built once and solved many times."""

    def __init__(self, nodes: int, substeps: int = RK4_SUBSTEPS, lag: bool = False) -> None:
        if nodes < 2:
            raise PlannerError(f"nodes = {nodes}: need at least 2 intervals")
        self.nodes, self.substeps, self.lag = nodes, substeps, lag
        N = nodes
        # per interval: continuity (7), F_N at its first node (1), with the lag N_LAG more
        self.n_c = NC = NX + 1 + (N_LAG if lag else 0)
        self.n_w = NZ * (N + 1)
        self.n_g = NC * N

        interval = _rk4_interval(substeps, N)
        y = ca.SX.sym("y", NY)
        p = ca.SX.sym("p", NP)
        lam_f = ca.SX.sym("lam_f")
        lam_c = ca.SX.sym("lam_c", NC)
        x_next, J = interval(y, p)
        fn = normal_force_2d(y[:NX], y[NX:NZ], p[1])  # (64) / m_p
        c = ca.vertcat(x_next, fn)
        if lag:
            c = ca.vertcat(c, _lag_commands(y, p, N))
        jac_c = ca.jacobian(c, y)
        grad_J = ca.gradient(J, y)
        hess = ca.triu(ca.hessian(lam_f * J + ca.dot(lam_c, c), y)[0])
        jsp, hsp = jac_c.sparsity(), hess.sparsity()
        local_h = ca.Function("local_h", [y, p, lam_f, lam_c], [ca.vertcat(*hess.nonzeros())])
        local_fg = ca.Function("local_fg", [y, p], [c, J])
        local_grad = ca.Function("local_grad", [y, p], [J, grad_J])
        local_jac = ca.Function("local_jac", [y, p], [c, ca.vertcat(*jac_c.nonzeros())])

        # Global index of each local variable of interval k.
        k = np.arange(N)[:, None]
        loc = np.r_[np.arange(NZ), NZ + NX + np.arange(NU)][None, :]
        gidx = NZ * k + loc  # (N, NY)

        # Jacobian of g: local blocks plus the -I of the continuity on X_{k+1}.
        jr, jc = np.array(jsp.get_triplet())
        rows = [NC * k + jr[None, :]]
        cols = [gidx[:, jc]]
        rows.append(NC * k + np.arange(NX)[None, :])
        cols.append(NZ * (k + 1) + np.arange(NX)[None, :])
        self._jac_sp, S_jac = _scatter(
            np.concatenate([r.ravel() for r in rows]),
            np.concatenate([c.ravel() for c in cols]),
            (self.n_g, self.n_w),
        )
        hr, hc = np.array(hsp.get_triplet())
        self._hess_sp, S_hess = _scatter(
            gidx[:, hr].ravel(), gidx[:, hc].ravel(), (self.n_w, self.n_w), triu=True
        )
        S_grad = ca.DM(
            ca.Sparsity.triplet(self.n_w, N * NY, gidx.ravel().tolist(), list(range(N * NY))),
            np.ones(N * NY),
        )

        w = ca.MX.sym("w", self.n_w)
        pm = ca.MX.sym("p", NP)
        lf = ca.MX.sym("lam_f")
        lg = ca.MX.sym("lam_g", self.n_g)
        W = ca.reshape(w, NZ, N + 1)
        Y = ca.vertcat(W[:, :N], W[NX:NZ, 1:])  # (NY, N): X_k, U_k, U_{k+1}
        P = ca.repmat(pm, 1, N)

        def g_of(C):
            return ca.vec(C - ca.vertcat(W[:NX, 1:], ca.MX.zeros(NC - NX, N)))

        C, Js = local_fg.map(N)(Y, P)
        f = ca.sum2(Js)
        g = g_of(C)
        self._nlp = {"x": w, "p": pm, "f": f, "g": g}

        Js2, grads = local_grad.map(N)(Y, P)
        C2, jnz = local_jac.map(N)(Y, P)
        minus_one = -ca.DM.ones(N * NX)
        jac_nz = ca.mtimes(S_jac, ca.vertcat(ca.vec(jnz), minus_one))
        grad_f = ca.Function(
            "grad_f", [w, pm], [ca.sum2(Js2), ca.mtimes(S_grad, ca.vec(grads))],
            ["x", "p"], ["f", "grad_f_x"],
        )  # fmt: skip
        jac_g = ca.Function(
            "jac_g", [w, pm], [g_of(C2), ca.MX(self._jac_sp, jac_nz)],
            ["x", "p"], ["g", "jac_g_x"],
        )  # fmt: skip
        hnz = local_h.map(N)(Y, P, ca.repmat(lf, 1, N), ca.reshape(lg, NC, N))
        hess_lag = ca.Function(
            "hess_lag", [w, pm, lf, lg], [ca.MX(self._hess_sp, ca.mtimes(S_hess, ca.vec(hnz)))],
            ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"],
        )  # fmt: skip
        self._derivs = {"grad_f": grad_f, "jac_g": jac_g, "hess_lag": hess_lag}
        self._solvers: dict[str, ca.Function] = {}
        self.solver("cold")

    def solver(self, kind: str) -> ca.Function:
        """The Ipopt solver, ``"cold"`` or ``"warm"`` (warm-start options), built on demand."""
        if kind not in self._solvers:
            opts = dict(_IPOPT_COMMON, **self._derivs)
            if kind == "warm":
                opts.update(_IPOPT_WARM)
            self._solvers[kind] = ca.nlpsol(f"throw_{kind}", "ipopt", self._nlp, opts)
        return self._solvers[kind]

    # ------------------------------------------------------------------ solving

    def bounds(self, vehicle: VehicleConfig, throw: ThrowConfig):
        """Variable and constraint bounds of one request."""
        N = self.nodes
        lo = np.tile(np.r_[np.full(NX, -np.inf), vehicle.a_q_min, -vehicle.omega_max], N + 1)
        hi = np.tile(np.r_[np.full(NX, np.inf), vehicle.a_q_max, vehicle.omega_max], N + 1)
        start = np.r_[np.zeros(NX), G, 0.0]
        end = np.r_[np.asarray(throw.s_T, float), np.asarray(throw.u_T, float)]
        lo[:NZ] = hi[:NZ] = start
        lo[-NZ:] = hi[-NZ:] = end
        NC = self.n_c
        lbg = np.zeros(self.n_g)
        ubg = np.zeros(self.n_g)
        ubg[NX::NC] = np.inf  # F_N >= 0
        if self.lag:
            a = (vehicle.a_q_min, vehicle.a_q_max)
            w, acc = vehicle.omega_max, vehicle.ang_accel_max
            for j, (lo_j, hi_j) in enumerate([a, a, (-w, w), (-w, w), (-acc, acc)]):  # N_LAG
                lbg[NX + 1 + j :: NC] = lo_j
                ubg[NX + 1 + j :: NC] = hi_j
        return lo, hi, lbg, ubg

    def initial_guess(self, throw: ThrowConfig) -> np.ndarray:
        """Straight line from hover to the release in state and input."""
        s = np.linspace(0.0, 1.0, self.nodes + 1)[:, None]
        start = np.r_[np.zeros(NX), G, 0.0]
        end = np.r_[np.asarray(throw.s_T, float), np.asarray(throw.u_T, float)]
        return ((1 - s) * start + s * end).ravel()

    def solve(
        self,
        vehicle: VehicleConfig,
        pole: PoleConfig,
        throw: ThrowConfig,
        warm: ThrowSolution | None = None,
    ) -> ThrowSolution:
        """Solve (65) for one request; ``warm`` reuses a previous primal/dual solution."""
        if throw.nodes != self.nodes:
            raise PlannerError(f"nodes = {throw.nodes} but this transcription has {self.nodes}")
        if throw.substeps != self.substeps:
            throw = dataclasses.replace(throw, substeps=self.substeps)
        _check_request(vehicle, throw)
        if throw.input_lag != self.lag:
            raise PlannerError(
                f"input_lag = {throw.input_lag} but this transcription was built with {self.lag}"
            )
        lbx, ubx, lbg, ubg = self.bounds(vehicle, throw)
        wts = throw.weights
        p = [throw.T, pole.L, wts.alpha, wts.a_q, wts.omega_y, vehicle.thrust_tau, vehicle.rate_tau]
        args = {"p": p, "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}
        if warm is None:
            solver = self.solver("cold")
            args["x0"] = self.initial_guess(throw)
        else:
            if warm.w.shape != (self.n_w,):
                raise PlannerError(
                    f"cannot warm-start {self.nodes} intervals from {len(warm.t) - 1}"
                )
            solver = self.solver("warm")
            x0 = np.clip(warm.w, lbx, ubx)  # the new fixed ends move the warm point
            args.update(x0=x0, lam_x0=warm.lam_x, lam_g0=warm.lam_g)
        t0 = time.perf_counter()
        res = solver(**args)
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        w = np.asarray(res["x"]).ravel()
        Z = w.reshape(self.nodes + 1, NZ)
        sol = ThrowSolution(
            t=np.linspace(0.0, throw.T, self.nodes + 1),
            X=Z[:, :NX].copy(),
            U=Z[:, NX:].copy(),
            cost=float(res["f"]),
            status=str(stats["return_status"]),
            success=bool(stats["success"]),
            iterations=int(stats["iter_count"]),
            solve_time_s=elapsed,
            w=w,
            lam_x=np.asarray(res["lam_x"]).ravel(),
            lam_g=np.asarray(res["lam_g"]).ravel(),
            substeps=self.substeps,
        )
        if not sol.success:
            raise InfeasibleProblemError(
                f"Ipopt could not solve the throw problem: {sol.status} after "
                f"{sol.iterations} iterations (T = {throw.T:g} s, nodes = {throw.nodes}); "
                "try a longer T, a reachable s_T or wider input bounds"
            )
        return sol


@dataclass
class ThrowSolution:
    """Raw solution of (65): nodes, inputs, Ipopt's report and the warm-start data."""

    t: np.ndarray  # (N+1,)
    X: np.ndarray  # (N+1, 7) states at the nodes
    U: np.ndarray  # (N+1, 2) inputs at the nodes (piecewise linear in between)
    cost: float
    status: str
    success: bool
    iterations: int
    solve_time_s: float
    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    substeps: int


@functools.lru_cache(maxsize=8)
def transcription(
    nodes: int, substeps: int = RK4_SUBSTEPS, lag: bool = False
) -> ThrowTranscription:
    """A built (cached) transcription for ``nodes`` intervals (``lag``: the input lag's
    constraints, :func:`_lag_commands`)."""
    return ThrowTranscription(nodes, substeps, lag)


# --------------------------------------------------------------------------- checks


def release_normal_force(pole: PoleConfig, throw: ThrowConfig) -> float:
    """F_N(s_T, u_T) / m_p, eq. (64)."""
    return float(normal_force_2d(np.asarray(throw.s_T), np.asarray(throw.u_T), pole.L))


def check_design_condition(pole: PoleConfig, throw: ThrowConfig) -> float:
    """Check F_N(s_T, u_T) = 0 (64) within ``throw.F_N_tol``; return F_N / m_p.

    The pole leaves the vehicle at T only if the normal force vanishes there.
    The error names the pole half-length L and the release thrust a_T that
    would satisfy it with everything else unchanged.
    """
    s_T, u_T = np.asarray(throw.s_T, float), np.asarray(throw.u_T, float)
    fn = release_normal_force(pole, throw)
    if abs(fn) <= throw.F_N_tol:
        return fn
    d = s_T[5] - s_T[4]
    hints = []
    if abs(s_T[6]) > 1e-9 and math.cos(d) > 0:
        hints.append(f"pole half-length L = {release_half_length(s_T, u_T):.4f} m")
    a_T = release_thrust(s_T, pole.L)
    hints.append(f"release thrust a_T = u_T[0] = {a_T:.4f} m/s^2")
    raise DesignConditionError(
        f"design condition F_N(s_T, u_T) = 0 fails: F_N/m_p = {fn:.4f} m/s^2 with "
        f"L = {pole.L:g} m (tolerance {throw.F_N_tol:g}); it holds with " + " or ".join(hints)
    )


def _check_request(vehicle: VehicleConfig, throw: ThrowConfig) -> None:
    a_T, w_T = throw.u_T
    if not vehicle.a_q_min <= a_T <= vehicle.a_q_max:
        raise InfeasibleProblemError(
            f"u_T a_q = {a_T:g} m/s^2 is outside the vehicle's bounds "
            f"[{vehicle.a_q_min:g}, {vehicle.a_q_max:g}]"
        )
    if abs(w_T) > vehicle.omega_max:
        raise InfeasibleProblemError(
            f"u_T omega_y = {w_T:g} rad/s exceeds the vehicle's omega_max = {vehicle.omega_max:g}"
        )
    if not vehicle.a_q_min <= G <= vehicle.a_q_max:
        raise InfeasibleProblemError("hover thrust g is outside the vehicle's a_q bounds")


# --------------------------------------------------------------------------- verification


def reintegrate(t: np.ndarray, U: np.ndarray, L: float, rtol: float = 1e-11) -> np.ndarray:
    """States at the nodes when the piecewise-linear inputs drive the continuous model.

    The 2D model (51)-(60) from s(0) = 0 with DOP853 at tight tolerances, one
    call per interval so no step straddles a kink of the inputs.
    """
    x = np.zeros(NX)
    out = [x]
    for k in range(len(t) - 1):
        t0, t1, u0, u1 = t[k], t[k + 1], U[k], U[k + 1]

        def rhs(tt, xx, t0=t0, t1=t1, u0=u0, u1=u1):
            return throw_dynamics_2d(xx, u0 + (u1 - u0) * (tt - t0) / (t1 - t0), L)

        sol = solve_ivp(rhs, (t0, t1), x, method="DOP853", rtol=rtol, atol=1e-12)
        if not sol.success:
            raise PlannerError(f"re-integration failed at t = {t0:.3f} s: {sol.message}")
        x = sol.y[:, -1]
        out.append(x)
    return np.array(out)


def verification_report(t, X, U, L, throw: ThrowConfig) -> dict:
    """Deviation at T between the planned final state and the re-integrated one."""
    Xr = reintegrate(np.asarray(t), np.asarray(U), L)
    e = Xr[-1] - np.asarray(X)[-1]
    return {
        "method": "scipy solve_ivp DOP853, rtol 1e-11, piecewise-linear inputs",
        "final_error_pos_m": float(math.hypot(e[0], e[1])),
        "final_error_vel_mps": float(math.hypot(e[2], e[3])),
        "final_error_ang_rad": float(max(abs(e[4]), abs(e[5]))),
        "final_error_alpha_dot_radps": float(abs(e[6])),
        "max_error_pos_m": throw.max_final_error_pos,
        "max_error_ang_rad": throw.max_final_error_ang,
        "reintegrated_final_state": [float(v) for v in Xr[-1]],
    }


def build_plan(
    sol: ThrowSolution, vehicle: VehicleConfig, pole: PoleConfig, throw: ThrowConfig
) -> Plan:
    """The plan of a solution, with its re-integration check (not yet enforced)."""
    fn = np.array([float(normal_force_2d(x, u, pole.L)) for x, u in zip(sol.X, sol.U, strict=True)])
    w = throw.weights
    params = {
        "L": pole.L,
        "m_p": pole.mass,
        "g": G,
        "T": throw.T,
        "nodes": len(sol.t) - 1,
        "s_T": list(throw.s_T),
        "u_T": list(throw.u_T),
        "weights": {"alpha": w.alpha, "a_q": w.a_q, "omega_y": w.omega_y},
        "bounds": {
            "a_q_min": vehicle.a_q_min,
            "a_q_max": vehicle.a_q_max,
            "omega_max": vehicle.omega_max,
        },
        # the inner loop the plan was made for (None: the seed's (65) without it)
        "input_lag": {
            "thrust_tau": vehicle.thrust_tau,
            "rate_tau": vehicle.rate_tau,
            "ang_accel_max": vehicle.ang_accel_max,
        }
        if throw.input_lag
        else None,
        "transcription": f"multiple shooting, RK4 x{sol.substeps} per interval, "
        "inputs piecewise linear",
        "state_names": list(STATE_NAMES),
        "input_names": list(INPUT_NAMES),
    }
    solver = {
        "status": sol.status,
        "iterations": sol.iterations,
        "solve_time_s": sol.solve_time_s,
        "cost": sol.cost,
    }
    verification = verification_report(sol.t, sol.X, sol.U, pole.L, throw)
    return Plan(sol.t, sol.X, sol.U, fn, params, solver, verification)


def plan_throw(
    vehicle: VehicleConfig,
    pole: PoleConfig,
    throw: ThrowConfig,
    trans: ThrowTranscription | None = None,
    warm: ThrowSolution | None = None,
) -> Plan:
    """Plan the throw: design condition, solve (65), re-integrate, refuse a bad plan.

    Raises DesignConditionError, InfeasibleProblemError or VerificationError.
    """
    check_design_condition(pole, throw)
    trans = trans or transcription(throw.nodes, throw.substeps, throw.input_lag)
    sol = trans.solve(vehicle, pole, throw, warm=warm)
    plan = build_plan(sol, vehicle, pole, throw)
    check_verification(plan)
    return plan
