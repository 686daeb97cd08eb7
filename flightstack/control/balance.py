"""Balance: LQR of the vehicle with the pole at hover, eqs. (47)-(50) linearised.

The model is :func:`planner.models.hover_linearization` (13 states
``(p, v, phi, a, b, a', b')``, inputs ``(a_q, Omega)``), optionally augmented
with the first-order rate and thrust loops of the vehicle config, discretised
with a zero-order hold at the setpoint rate; the gain comes from the discrete
Riccati equation. Nothing is hard-coded: gains follow from the configs at start.

Without the pole (after the release) the same design runs on the 9 vehicle
states alone.
"""

from __future__ import annotations

import math

import numpy as np

from flightstack.config import BalanceWeights
from flightstack.control.lqr import augment_input_lag, c2d, dlqr
from flightstack.control.state import (
    Command,
    ControlState,
    in_heading,
    rotation_error,
    saturate,
)
from planner.config import PoleConfig, VehicleConfig
from planner.frames import yaw_rotation
from planner.models import G, hover_linearization

#: indices of the hover state (planner.models.HOVER_STATE_NAMES)
POLE = slice(9, 13)


def hover_model(
    vehicle: VehicleConfig, pole: PoleConfig, model_lag: bool, with_pole: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A, B) at hover; with lag: states (x, a_q actual, Omega actual)."""
    A, B = hover_linearization(pole.L)
    if not with_pole:
        A, B = A[:9, :9], B[:9, :]
    if model_lag and vehicle.rate_tau > 0 and vehicle.thrust_tau > 0:
        taus = [vehicle.thrust_tau, vehicle.rate_tau, vehicle.rate_tau, vehicle.rate_tau]
        A, B = augment_input_lag(A, B, taus)
    return A, B


def hover_weights(w: BalanceWeights, n_states: int, with_pole: bool = True):
    """Q, R of the balance LQR; the lag states are not penalised."""
    q = [w.pos_xy, w.pos_xy, w.pos_z, w.vel_xy, w.vel_xy, w.vel_z, w.tilt, w.tilt, w.yaw]
    if with_pole:
        q += [w.pole, w.pole, w.pole_rate, w.pole_rate]
    q += [0.0] * (n_states - len(q))
    R = np.diag([w.thrust, w.rate, w.rate, w.rate])
    return np.diag(q), R


class BalanceController:
    """Hover at ``p_ref`` with yaw ``yaw_ref``, the pole upright (or no pole)."""

    def __init__(
        self,
        vehicle: VehicleConfig,
        pole: PoleConfig,
        weights: BalanceWeights,
        dt: float,
        model_lag: bool = True,
    ) -> None:
        self.vehicle = vehicle
        self.dt = dt
        self.gains: dict[bool, np.ndarray] = {}
        self.models: dict[bool, tuple[np.ndarray, np.ndarray]] = {}
        for with_pole in (True, False):
            A, B = hover_model(vehicle, pole, model_lag, with_pole)
            Q, R = hover_weights(weights, A.shape[0], with_pole)
            Ad, Bd = c2d(A, B, dt)
            K, _ = dlqr(Ad, Bd, Q, R)
            self.gains[with_pole] = K
            self.models[with_pole] = (Ad, Bd)
        self.lagged = self.gains[True].shape[1] > 13
        self.p_ref = np.zeros(3)
        self.v_ref = np.zeros(3)
        self.yaw_ref = 0.0
        self._yaw_rot = (math.nan, np.eye(3))  # (yaw, its rotation) last used

    def set_reference(
        self, p_ref: np.ndarray, yaw_ref: float = 0.0, v_ref: np.ndarray | None = None
    ) -> None:
        """Hover at ``p_ref`` (or pass it at ``v_ref``, a slowly moving reference)."""
        self.p_ref = np.asarray(p_ref, dtype=float).copy()
        self.v_ref = np.zeros(3) if v_ref is None else np.asarray(v_ref, dtype=float).copy()
        self.yaw_ref = float(yaw_ref)

    def deviation(
        self, s: ControlState, lag_a_q: float = G, lag_omega: np.ndarray | None = None
    ) -> np.ndarray:
        """The LQR state: deviation from hover at the reference (with pole if attached)."""
        if self._yaw_rot[0] != self.yaw_ref:  # yaw_ref is a plain attribute: set any time
            self._yaw_rot = (self.yaw_ref, yaw_rotation(self.yaw_ref))
        Rz = self._yaw_rot[1]
        phi = rotation_error(s.R, Rz)
        # The hover model is linearised at yaw 0 and the same for every yaw: the world
        # errors go into the reference's yaw frame (x along its heading), as the
        # attitude error already is; at yaw_ref = 0 the very same numbers.
        c, si = Rz[0, 0], Rz[1, 0]
        ex, ey, ez = (s.p - self.p_ref).tolist()
        vx, vy, vz = (s.v - self.v_ref).tolist()
        x = [*in_heading(c, si, ex, ey), ez, *in_heading(c, si, vx, vy), vz, *phi.tolist()]
        if s.pole_attached:
            x += (*in_heading(c, si, s.a, s.b), *in_heading(c, si, s.a_dot, s.b_dot))
        if self.lagged:
            w = (0.0, 0.0, 0.0) if lag_omega is None else lag_omega
            x += (lag_a_q - G, *w)
        return np.array(x, dtype=float)

    def compute(
        self, s: ControlState, lag_a_q: float = G, lag_omega: np.ndarray | None = None
    ) -> Command:
        """u = u_hover - K x, saturated to the vehicle's bounds."""
        K = self.gains[s.pole_attached]
        u = np.array([G, 0.0, 0.0, 0.0]) - K @ self.deviation(s, lag_a_q, lag_omega)
        return saturate(u[0], u[1:], self.vehicle)

    def closed_loop(self, with_pole: bool = True) -> np.ndarray:
        """Discrete closed-loop matrix A_d - B_d K (for tests and diagnostics)."""
        Ad, Bd = self.models[with_pole]
        return Ad - Bd @ self.gains[with_pole]
