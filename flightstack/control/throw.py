"""Throw: the plan's inputs as feed-forward plus time-varying LQR on the deviation.

The 2D model (51)-(60) (``planner.models.throw_dynamics_2d``), optionally
augmented with the first-order thrust and rate lags of the vehicle config, is
linearised along the plan with CasADi (exact Jacobians at every setpoint tick),
discretised with a zero-order hold, and the finite-horizon gains come from the
backward Riccati recursion. With the lag in the model the feed-forward is the
command that makes the *lagged* inputs follow the plan exactly at the ticks
(``u_k = (u(t_{k+1}) - e u(t_k)) / (1 - e)``, ``e = exp(-dt / tau)``), so the
vehicle flies the plan's inputs and not a delayed copy.

The throw lives in the vertical plane along ``heading`` (the xz-plane at 0); the
lateral position, roll and yaw are held by the balance (hover) controller's gains
on those states, all taken in that plane's frame.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from flightstack.config import TrackingWeights
from flightstack.control.balance import BalanceController
from flightstack.control.lqr import c2d, tvlqr
from flightstack.control.state import (
    Command,
    ControlState,
    in_heading,
    rotation_error,
    saturate,
)
from planner.config import VehicleConfig
from planner.models import G, throw_dynamics_2d


def plan_to_2d(s: ControlState, origin: np.ndarray, L: float, heading: float = 0.0) -> np.ndarray:
    """The 2D throw state (51)-(60) of a 3D state, positions relative to ``origin``;
    the plan's x axis points along ``heading`` (rad, from the world's +x toward +y)."""
    c, si = math.cos(heading), math.sin(heading)
    b1, b2, b3 = s.R[:, 2].tolist()
    theta = math.atan2(in_heading(c, si, b1, b2)[0], b3)
    a = in_heading(c, si, s.a, s.b)[0]  # the pole's offset along the heading
    alpha = math.asin(max(-1.0, min(1.0, a / L)))  # (51)
    alpha_dot = in_heading(c, si, s.a_dot, s.b_dot)[0] / (L * math.cos(alpha))  # a = L sin
    return np.array(
        [
            in_heading(c, si, s.p[0] - origin[0], s.p[1] - origin[1])[0],
            s.p[2] - origin[2],
            in_heading(c, si, s.v[0], s.v[1])[0],
            s.v[2],
            theta,
            alpha,
            alpha_dot,
        ]
    )


def pitch_rotation(theta: float) -> np.ndarray:
    c, si = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, si], [0.0, 1.0, 0.0], [-si, 0.0, c]])


class ThrowController:
    """Track a :class:`planner.plan.Plan` (anything with ``T``, ``states_at``, ``inputs_at``)."""

    def __init__(
        self,
        plan,
        vehicle: VehicleConfig,
        L: float,
        weights: TrackingWeights,
        dt: float,
        hover: BalanceController,
        model_lag: bool = True,
        release_lead: float | None = None,
        heading: float = 0.0,
    ) -> None:
        self.vehicle = vehicle
        self.heading = float(heading)
        self._cs = (math.cos(self.heading), math.sin(self.heading))
        self.release_lead = release_lead
        self.L = L
        self.dt = dt
        self.hover = hover
        self.T = float(plan.T)
        self.N = max(1, int(round(self.T / dt)))
        self.lagged = model_lag and vehicle.rate_tau > 0 and vehicle.thrust_tau > 0
        t = np.arange(self.N + 1) * dt
        self.t = t
        self.s_ref = plan.states_at(t)
        self.u_ref = plan.inputs_at(t)
        self.u_cmd_ref = self._feedforward(plan)
        self.K = self._gains(weights)
        # Per tick (cold caches make every small numpy call count): the plan's steps
        # between ticks, the inputs as floats, the hover gains negated; same values.
        self._ds_ref = self.s_ref[1:] - self.s_ref[:-1]
        self._u_ref = self.u_ref.tolist()
        self._neg_hover_K = -hover.gains[True]
        self._Rz: tuple[float, np.ndarray] = (math.nan, np.eye(3))  # (yaw_ref, its rotation)
        self.origin = np.zeros(3)
        self.releasing = False
        self.yaw_ref = 0.0

    # ------------------------------------------------------------------ design

    def _taus(self) -> np.ndarray:
        return np.array([self.vehicle.thrust_tau, self.vehicle.rate_tau])

    def _feedforward(self, plan) -> np.ndarray:
        if not self.lagged:
            return self.u_ref.copy()
        e = np.exp(-self.dt / self._taus())
        u_next = plan.inputs_at(self.t + self.dt)
        return (u_next - e * self.u_ref) / (1.0 - e)

    def _gains(self, w: TrackingWeights) -> np.ndarray:
        s = ca.SX.sym("s", 7)
        lag = ca.SX.sym("w", 2)  # lagged (a_q, Omega_y) the vehicle actually flies
        u = ca.SX.sym("u", 2)
        q = [w.x, w.z, w.vx, w.vz, w.theta, w.alpha, w.alpha_dot]
        if self.lagged:
            taus = self._taus()
            f = ca.vertcat(throw_dynamics_2d(s, lag, self.L), (u - lag) / ca.DM(taus))
            x = ca.vertcat(s, lag)
            q += [0.0, 0.0]
        else:
            f = throw_dynamics_2d(s, u, self.L)
            x = s
        jac = ca.Function("throw_jacobians", [x, u], [ca.jacobian(f, x), ca.jacobian(f, u)])
        Q = np.diag(q)
        R = np.diag([w.thrust, w.rate])
        # the linearisation at every step in one call: the nodes as columns, the
        # Jacobians side by side (one call per step was most of the set-up)
        N, nx, nu = self.N, x.shape[0], u.shape[0]
        xs = np.hstack([self.s_ref[:N], self.u_ref[:N]]) if self.lagged else self.s_ref[:N]
        A_all, B_all = jac.map(N)(xs.T, self.u_cmd_ref[:N].T)
        As = np.asarray(A_all).reshape(nx, N, nx).transpose(1, 0, 2)
        Bs = np.asarray(B_all).reshape(nx, N, nu).transpose(1, 0, 2)
        Ad, Bd = c2d(As, Bs, self.dt)
        return tvlqr(Ad, Bd, Q, R, w.final_scale * Q)

    # ------------------------------------------------------------------ run

    def start(self, s: ControlState) -> None:
        """Begin the throw here: the plan's origin is the current position."""
        self.origin = s.p.copy()
        self.releasing = False
        self.yaw_ref = s.yaw

    def index(self, t_rel: float) -> int:
        """The control tick nearest ``t_rel``.

        Nearest, not floor: real-time ticks jitter around the grid, and a tick
        0.1 ms early must not take the previous tick's reference (at 5.5 m/s
        that is 5 cm of z).
        """
        return int(min(max(round(t_rel / self.dt), 0), self.N))

    def reference(self, t_rel: float) -> np.ndarray:
        """The plan's state at ``t_rel`` (linear between control ticks)."""
        x = min(max(t_rel / self.dt, 0.0), float(self.N))
        k = min(int(x), self.N - 1)
        f = x - k
        return self.s_ref[k] + f * self._ds_ref[k]

    def deviation(self, t_rel: float, s: ControlState, lag_a_q: float, lag_omega_y: float):
        k = self.index(t_rel)
        x = plan_to_2d(s, self.origin, self.L, self.heading) - self.reference(t_rel)
        if self.lagged:
            u = self._u_ref[k]
            x = np.array([*x.tolist(), lag_a_q - u[0], lag_omega_y - u[1]])
        return x

    def compute(
        self,
        t_rel: float,
        s: ControlState,
        lag_a_q: float = G,
        lag_omega: np.ndarray | None = None,
    ) -> Command:
        """Setpoint at ``t_rel`` seconds into the throw, ending in the release command."""
        lag_omega = np.zeros(3) if lag_omega is None else lag_omega
        k = self.index(t_rel)
        omega_x, omega_z = self._lateral(s, lag_omega)
        omega_y = self.u_ref[self.N][1]  # from T on: the plan's final rate
        if k < self.N:
            dx = self.deviation(t_rel, s, lag_a_q, lag_omega[1])
            a_q, omega_y = self.u_cmd_ref[k] - self.K[k] @ dx
            if not self.releasing:
                a_kick = self.release_thrust(t_rel, s, lag_a_q)
                if a_kick is None or a_kick >= a_q:
                    return saturate(a_q, np.array([omega_x, omega_y, omega_z]), self.vehicle)
                self.releasing = True
        # The release: F_N (64) is ~0 at T by design, so cutting the thrust makes it
        # clearly negative within milliseconds instead of leaving the release to the
        # sign of small tracking errors; :meth:`release_thrust` times the cut so that
        # F_N reaches 0 at T through the thrust lag. The pitch rate keeps tracking
        # the plan up to T: a plan whose rate still changes fast there (a harder
        # throw) would otherwise leave theta off at the release.
        a_kick = self.release_thrust(t_rel, s, lag_a_q)
        a_q = self.vehicle.a_q_min if a_kick is None else a_kick
        return saturate(a_q, np.array([omega_x, omega_y, omega_z]), self.vehicle)

    def release_thrust(self, t_rel: float, s: ControlState, lag_a_q: float) -> float | None:
        """Thrust for this tick that makes F_N (64) reach 0 at T.

        The state expected at T is the plan's s_T plus the current deviation of
        (theta, alpha, alpha_dot); F_N = 0 there needs the (lagged) thrust a_rel
        = L alpha_dot^2 cos(d) / (1 - 3/4 sin^2 d), d = alpha - theta. This tick's
        command u and a_q_min afterwards, through the first-order thrust lag
        from the present lagged thrust, reach a_rel exactly at that time: u is
        solved in closed form. None outside the last 0.1 s (or with a fixed
        ``release_lead``, which cuts to a_q_min at T - release_lead instead).
        """
        v = self.vehicle
        t_cut = self.T
        if self.release_lead is not None:
            return v.a_q_min if t_rel >= t_cut - self.release_lead - 0.5 * self.dt else None
        tau = v.thrust_tau
        if t_rel < self.T - 0.1 or tau <= 0:
            return None
        h = t_cut - t_rel
        if h < 0.5 * self.dt:
            # This tick is T's (real-time ticks jitter around it): a command acting
            # for h -> 0 cannot shape the thrust at T, and solving for one divides
            # by 1 - exp(-h / tau) -> 0. Cut now.
            return v.a_q_min
        dev = plan_to_2d(s, self.origin, self.L, self.heading) - self.reference(t_rel)
        theta, alpha, alpha_dot = self.s_ref[self.N][4:7] + dev[4:7]
        d = alpha - theta
        a_rel = self.L * alpha_dot**2 * math.cos(d) / (1.0 - 0.75 * math.sin(d) ** 2)
        a_rel = max(a_rel, v.a_q_min + 1e-3)
        if h <= self.dt:
            e = math.exp(-h / tau)
            u = (a_rel - lag_a_q * e) / (1.0 - e)
        else:
            e1 = math.exp(-self.dt / tau)
            a1 = v.a_q_min + (a_rel - v.a_q_min) * math.exp((h - self.dt) / tau)
            u = (a1 - lag_a_q * e1) / (1.0 - e1)
        return float(min(max(u, v.a_q_min), v.a_q_max))

    def _lateral(self, s: ControlState, lag_omega: np.ndarray) -> tuple[float, float]:
        """Roll and yaw rates from the hover gains on (y, vy, roll, yaw, b, b')."""
        c, si = self._cs  # lateral: the throw plane's y, (-sin, cos) of the heading
        b1, b2, b3 = s.R[:, 2].tolist()
        R_ref = self._yawed(pitch_rotation(math.atan2(in_heading(c, si, b1, b2)[0], b3)))
        phi = rotation_error(s.R, R_ref).tolist()
        x = [0.0] * self._neg_hover_K.shape[1]
        x[1] = in_heading(c, si, s.p[0] - self.origin[0], s.p[1] - self.origin[1])[1]
        x[4] = in_heading(c, si, s.v[0], s.v[1])[1]
        x[6] = phi[0]
        x[8] = phi[2]
        x[10] = in_heading(c, si, s.a, s.b)[1]
        x[12] = in_heading(c, si, s.a_dot, s.b_dot)[1]
        if len(x) > 13:
            x[14] = lag_omega[0]
            x[16] = lag_omega[2]
        u = self._neg_hover_K @ np.array(x)
        return float(u[1]), float(u[3])

    def _yawed(self, R: np.ndarray) -> np.ndarray:
        if self._Rz[0] != self.yaw_ref:  # yaw_ref is a plain attribute: set any time
            c, si = math.cos(self.yaw_ref), math.sin(self.yaw_ref)
            self._Rz = (self.yaw_ref, np.array([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]]))
        return self._Rz[1] @ R
