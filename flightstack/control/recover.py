"""Recovery after the release: clear the predicted pole path, decelerate to hover.

The reference is a quintic (minimum-jerk) polynomial per axis from the state at
the release (position, velocity, acceleration) to rest at a target point; the
target is backed off against the throw direction and chosen among a few
candidates (behind, behind-left, behind-right, further behind) as the first
whose trajectory keeps ``clearance`` to the predicted free-flight pole,
(23)-(25) with drag, over the prediction horizon.

Tracking uses a large-angle controller (the vehicle leaves the throw pitched
by ~0.5 rad, outside any hover linearisation): desired acceleration from the
reference plus PD feedback, thrust a_q its projection on the body z axis, and
body rates from the attitude error to the desired thrust direction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightstack.config import RecoverConfig, RecoverGains
from flightstack.control.state import Command, ControlState, saturate
from planner.config import PoleConfig, VehicleConfig
from planner.flight import predict_flight
from planner.models import G

E_Z = np.array([0.0, 0.0, 1.0])
_G_EZ = G * E_Z
# Quintic.at, every tick of the recovery: exponents and derivative factors made once
_POWERS = np.arange(6)
_D1 = np.arange(1, 6)
_D2 = np.arange(2, 6) * np.arange(1, 5)


@dataclass
class Quintic:
    """p(t) per axis with given (p, v, a) at 0 and at ``T``; held constant after T."""

    coeffs: np.ndarray  # (3, 6), ascending powers
    T: float
    p1: np.ndarray

    @classmethod
    def fit(cls, p0, v0, a0, p1, T: float) -> Quintic:
        p0, v0, a0, p1 = (np.asarray(x, dtype=float) for x in (p0, v0, a0, p1))
        M = np.array(
            [
                [1, 0, 0, 0, 0, 0],
                [0, 1, 0, 0, 0, 0],
                [0, 0, 2, 0, 0, 0],
                [1, T, T**2, T**3, T**4, T**5],
                [0, 1, 2 * T, 3 * T**2, 4 * T**3, 5 * T**4],
                [0, 0, 2, 6 * T, 12 * T**2, 20 * T**3],
            ]
        )
        rhs = np.stack([p0, v0, a0, p1, np.zeros(3), np.zeros(3)])
        return cls(np.linalg.solve(M, rhs).T, T, p1)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity, acceleration at t (rest at p1 after T)."""
        if t >= self.T:
            return self.p1.copy(), np.zeros(3), np.zeros(3)
        t = max(t, 0.0)
        c = self.coeffs
        pw = t**_POWERS  # t^0 .. t^5; its head is t ** arange(5), t ** arange(4)
        p = c @ pw
        v = c[:, 1:] @ (_D1 * pw[:5])
        a = c[:, 2:] @ (_D2 * pw[:4])
        return p, v, a

    def peak_acceleration(self, samples: int = 50) -> float:
        return max(np.linalg.norm(self.at(t)[2]) for t in np.linspace(0, self.T, samples))


def predict_pole(s_p: np.ndarray, pole: PoleConfig, horizon: float, ground: float = 0.0):
    """Free-flight pole states (23)-(25) with drag over ``horizon``, until it lands.

    :func:`planner.flight.predict_flight`'s samples (every 10 ms), thinned to
    every 20 ms: the clearance check loops over them in Python, and the vehicle
    moves a few cm in that time. Drag moves the seed's pole by ~10 cm in a
    second, so it is kept.
    """
    f = predict_flight(s_p, pole, ground=ground, max_time=horizon)
    keep = f.t <= horizon + 1e-9
    return f.t[keep][::2], f.states[keep][::2]


def segment_distance(p: np.ndarray, c: np.ndarray, n: np.ndarray, L: float) -> float:
    """Distance from point p to the pole segment c +- L n."""
    s = float(np.clip(np.dot(p - c, n), -L, L))
    return float(np.linalg.norm(p - (c + s * n)))


def clearance(
    traj: Quintic, t_pole: np.ndarray, s_pole: np.ndarray, L: float, needed: float
) -> float:
    """How well the vehicle reference keeps clear of the predicted pole.

    At the release the pole's lower tip is on the vehicle, so the distance
    starts at 0; a path keeps clear when that distance grows without a dip until
    it reaches ``needed`` and never falls below it afterwards. Returns the least
    distance after it first reached ``needed`` (>= needed: clear), or the
    distance at the first dip before that (< needed: not clear).
    """
    x = np.array([traj.at(t)[0] for t in t_pole])
    c, n = s_pole[:, 0:3], s_pole[:, 6:9]
    s = np.clip(np.einsum("ij,ij->i", x - c, n), -L, L)
    d = np.linalg.norm(x - (c + s[:, None] * n), axis=1)
    for i in range(1, len(d)):
        if d[i] >= needed:
            return float(d[i:].min())
        if d[i] < d[i - 1] - 1e-9:
            return float(d[i])
    return float(d[-1])


def stop_offset(v0: np.ndarray, a0: np.ndarray, T: float) -> np.ndarray:
    """Where a velocity eased from (v0, a0) to rest by a cubic in T comes to rest.

    v(s) = (1 - s)^2 (v0 (1 + 2 s) + a0 T s), s = t / T, integrates to
    v0 T / 2 + a0 T^2 / 12. A deceleration stronger than 3 |v0| / T (a slow vehicle
    braking hard) would turn the velocity round; per axis it is capped there, so
    the stop is never behind the start.
    """
    cap = 3.0 * np.abs(v0) / T
    braking = a0 * v0 < 0.0
    a = np.where(braking, np.clip(a0, -cap, cap), a0)
    return 0.5 * v0 * T + a * T**2 / 12.0


def plan_recovery(
    p0: np.ndarray,
    v0: np.ndarray,
    a0: np.ndarray,
    pole_state: np.ndarray | None,
    cfg: RecoverConfig,
    pole: PoleConfig,
    heading: float = 0.0,
) -> tuple[Quintic, float]:
    """The recovery reference and its clearance to the predicted pole (inf without one).
    The back-off is against the throw's ``heading`` (rad, from +x toward +y)."""
    # Duration: a rest-to-rest quintic decelerating from v0 peaks at about
    # 1.9 |v0| / T (and more with a0); size T so that stays below decel_max.
    speed = float(np.linalg.norm(v0))
    T = max(cfg.min_duration_s, 1.9 * speed / cfg.decel_max)
    # Stop where the velocity, eased from (v0, a0) to rest by a cubic in time,
    # carries it: v0 T / 2 + a0 T^2 / 12. The quintic is then that profile, with
    # no overshoot (not flown back against its own momentum) and, with a0 = 0, a
    # peak of 1.5 |v0| / T. With a0 the deceleration the cut thrust already gives
    # (about g after a throw upwards) it stops where that takes it, not v0 T / 2
    # further up, which cost ~2 m of climb after the default throw.
    drift = stop_offset(np.asarray(v0, dtype=float), np.asarray(a0, dtype=float), T)
    back = -cfg.back_off_m
    c, si = math.cos(heading), math.sin(heading)
    candidates = [  # (behind, aside) in the throw's frame, then turned to the world's
        (c * dx - si * dy, si * dx + c * dy)
        for dx, dy in (
            (back, 0.0),
            (back, cfg.back_off_m),
            (back, -cfg.back_off_m),
            (2 * back, 0.0),
            (2 * back, 2 * cfg.back_off_m),
            (2 * back, -2 * cfg.back_off_m),
        )
    ]
    if pole_state is None:
        dx, dy = candidates[0]
        return Quintic.fit(p0, v0, a0, p0 + drift + [dx, dy, 0.0], T), math.inf
    t_pole, s_pole = predict_pole(pole_state, pole, cfg.predict_s)
    best, best_c = None, -1.0
    for dx, dy in candidates:
        traj = Quintic.fit(p0, v0, a0, p0 + drift + np.array([dx, dy, 0.0]), T)
        c = clearance(traj, t_pole, s_pole, pole.L, cfg.clearance_m)
        if c >= cfg.clearance_m:
            return traj, c
        if c > best_c:
            best, best_c = traj, c
    return best, best_c


class RecoveryController:
    """Track a position/velocity/acceleration reference at any attitude."""

    def __init__(self, vehicle: VehicleConfig, gains: RecoverGains) -> None:
        self.vehicle = vehicle
        self.kp = gains.pos_wn**2
        self.kd = 2.0 * gains.pos_zeta * gains.pos_wn
        self.k_att = gains.att_gain
        self.max_tilt = gains.max_tilt
        self._tan_max_tilt = math.tan(gains.max_tilt)
        self.yaw_ref = 0.0

    def compute(
        self, s: ControlState, p_ref: np.ndarray, v_ref: np.ndarray, a_ref: np.ndarray
    ) -> Command:
        acc = a_ref + self.kp * (p_ref - s.p) + self.kd * (v_ref - s.v) + _G_EZ
        ax, ay, az = acc.tolist()  # floats from here: the same arithmetic, no numpy scalars
        az = max(az, 0.2 * G)  # never ask to be pushed down
        horiz = math.hypot(ax, ay)
        lim = az * self._tan_max_tilt
        if horiz > lim:
            ax, ay = ax * (lim / horiz), ay * (lim / horiz)
        acc = np.array([ax, ay, az])
        b3_des = (acc / np.linalg.norm(acc)).tolist()
        b3 = s.R[:, 2]
        a_q = float(acc @ b3)
        # Reduced-attitude error in the body frame: rotate b3 toward b3_des.
        # (b3 x b3_des written out: np.cross costs ~17 us per call)
        b1, b2, b3z = b3.tolist()
        d1, d2, d3 = b3_des
        err_world = np.array([b2 * d3 - b3z * d2, b3z * d1 - b1 * d3, b1 * d2 - b2 * d1])
        err_body = s.R.T @ err_world
        # Yaw: the heading error about the body z axis, small-angle.
        yaw_err = math.remainder(self.yaw_ref - s.yaw, 2 * math.pi)
        e0, e1, _ = err_body.tolist()
        omega = np.array([self.k_att * e0, self.k_att * e1, self.k_att * yaw_err * b3z])
        return saturate(a_q, omega, self.vehicle)
