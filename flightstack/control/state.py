"""What the controllers see: the vehicle and pole state, the command, the input lag.

The controllers never read mocap or MAVLink; the experiment turns the
estimator's output into a :class:`ControlState` once per tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from planner.config import VehicleConfig
from planner.models import G


@dataclass
class ControlState:
    """Vehicle (p, v, R body-to-world FLU) and pole deflection (a, b, a', b'), eq. (27)."""

    t: float
    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    a: float = 0.0
    b: float = 0.0
    a_dot: float = 0.0
    b_dot: float = 0.0
    pole_attached: bool = True

    @property
    def thrust_axis(self) -> np.ndarray:
        return self.R[:, 2]

    @property
    def tilt(self) -> float:
        """Angle of the thrust axis from the vertical."""
        return math.acos(max(-1.0, min(1.0, float(self.R[2, 2]))))

    @property
    def yaw(self) -> float:
        return math.atan2(self.R[1, 0], self.R[0, 0])


@dataclass
class Command:
    """One rate + thrust setpoint: a_q (m/s^2), FLU body rates (rad/s)."""

    a_q: float
    omega: np.ndarray
    saturated: bool = False


def in_heading(c: float, s: float, x: float, y: float) -> tuple[float, float]:
    """(along, aside) of the horizontal vector (x, y) in the frame of a heading with
    cosine ``c`` and sine ``s``: x along the heading, y to its left (floats: per tick)."""
    return c * x + s * y, c * y - s * x


def rotation_error(R: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """phi with R = R_ref exp([phi]x): the body-frame attitude error of the hover model.

    scipy's ``Rotation.from_matrix(R_ref.T @ R).as_rotvec()`` written out on floats
    (the same quaternion branch choice and small-angle series; ~8 us instead of
    ~120 us per call on this loop's path)."""
    m = (R_ref.T @ R).tolist()
    m00, m01, m02 = m[0]
    m10, m11, m12 = m[1]
    m20, m21, m22 = m[2]
    tr = m00 + m11 + m22
    # Shepperd: build the quaternion from the largest of (m00, m11, m22, trace)
    if tr >= m00 and tr >= m11 and tr >= m22:
        w, x, y, z = 1.0 + tr, m21 - m12, m02 - m20, m10 - m01
    elif m00 >= m11 and m00 >= m22:
        w, x, y, z = m21 - m12, 1.0 + 2.0 * m00 - tr, m01 + m10, m02 + m20
    elif m11 >= m22:
        w, x, y, z = m02 - m20, m01 + m10, 1.0 + 2.0 * m11 - tr, m12 + m21
    else:
        w, x, y, z = m10 - m01, m02 + m20, m12 + m21, 1.0 + 2.0 * m22 - tr
    r = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0:
        r = -r
    w, x, y, z = w / r, x / r, y / r, z / r
    s = math.sqrt(x * x + y * y + z * z)
    angle = 2.0 * math.atan2(s, w)
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0
    else:
        scale = angle / math.sin(0.5 * angle)
    return np.array([scale * x, scale * y, scale * z])


def saturate(cmd_a_q: float, omega: np.ndarray, vehicle: VehicleConfig) -> Command:
    """Clip to the vehicle's bounds (a_q in [a_q_min, a_q_max], |Omega_i| <= omega_max)."""
    # np.clip's semantics (NaN passes through) on floats: ~3 us instead of ~10 us
    a = min(max(float(cmd_a_q), vehicle.a_q_min), vehicle.a_q_max)
    wm = vehicle.omega_max
    o = np.asarray(omega, dtype=float)
    ws = [min(max(v, -wm), wm) for v in o.ravel().tolist()]
    if not (math.isfinite(a) and all(math.isfinite(v) for v in ws)):
        # A NaN must never reach the vehicle: level out at hover thrust instead.
        return Command(a_q=G, omega=np.zeros(3), saturated=True)
    w = np.array(ws).reshape(o.shape)
    sat = a != cmd_a_q or ws != o.ravel().tolist()
    return Command(a_q=a, omega=w, saturated=sat)


@dataclass
class InputLag:
    """The vehicle's first-order rate and thrust loops, driven by our own commands.

    Gives the lag states of the augmented LQR models exactly as the ZOH model
    has them: w_{k+1} = e^{-dt/tau} w_k + (1 - e^{-dt/tau}) u_k.
    """

    rate_tau: float
    thrust_tau: float
    a_q: float = G
    omega: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _t: float | None = None
    _target_a: float = G
    _target_w: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def reset(self, a_q: float = G, omega: np.ndarray | None = None) -> None:
        self.a_q = a_q
        self.omega = np.zeros(3) if omega is None else np.asarray(omega, dtype=float).copy()
        self._target_a, self._target_w = self.a_q, self.omega.copy()
        self._t = None

    def advance(self, t: float) -> None:
        """Let the last command act until time t (call before reading the states)."""
        if self._t is None or t <= self._t:
            self._t = t if self._t is None else self._t
            return
        dt = t - self._t
        self._t = t
        self.a_q = self._target_a + (self.a_q - self._target_a) * _decay(dt, self.thrust_tau)
        # on floats (the numpy expression's arithmetic, element by element)
        d = _decay(dt, self.rate_tau)
        w = zip(self.omega.tolist(), self._target_w.tolist(), strict=True)
        self.omega = np.array([target + (o - target) * d for o, target in w])

    def command(self, t: float, cmd: Command) -> None:
        """Record the command sent at t (it acts from t on)."""
        self.advance(t)
        self._target_a = cmd.a_q
        self._target_w = np.asarray(cmd.omega, dtype=float).copy()


def _decay(dt: float, tau: float) -> float:
    return math.exp(-dt / tau) if tau > 0 else 0.0
