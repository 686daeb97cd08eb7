"""Vehicle estimate from the vehicle rigid body's mocap frames, latency compensated.

Filter: a linear Kalman filter (filterpy) on ``x = (p, v, k)``, 7 states, run at
the frames' capture times. ``k`` scales the commanded thrust: the vehicle model
p'' = k R e_z a_q - g e_z (the seed's vehicle dynamics, (4) of the paper) is
linear in ``x`` for a known attitude R and thrust a_q, so a thrust-curve
mismatch is estimated rather than left to the process noise. The thrust the
vehicle actually produces lags the command by ``VehicleConfig.thrust_tau``
(first order, solved exactly over each command segment).

Attitude: the measured quaternion, smoothed by a complementary filter that
propagates the previous attitude with the body rate and pulls it toward each
measurement by ``ATTITUDE_GAIN``. The body rate is the commanded one through the
emulated rate loop (first order ``rate_tau``, acceleration limited to
``ang_accel_max``: :func:`lag_rate`), its state reset to each telemetry rate;
while the telemetry contradicts that model (``RATE_MISMATCH``: the autopilot is
flying its own mode) the last telemetry rate is held instead.

Ground: within ``GROUND_MARGIN`` of ``[estimator] ground``, not climbing (faster
than 0.1 m/s) and with less than hover thrust, the vehicle stands on the ground
(acceleration 0), so a disarmed or idling vehicle is not predicted to sink.

Latency: frames are stamped with their capture time; the filter state lives at
the newest capture time and :meth:`VehicleFilter.predict_to` carries a copy
forward to ``now`` through the buffered commands (a delayed-state filter: in
lockstep the mocap latency is constant and frames arrive in order, so no
measurement ever has to be inserted into the past; an out-of-order frame is
dropped and counted).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2

from flightstack.estimation.config import EstimatorConfig
from planner import frames
from planner.config import VehicleConfig
from planner.models import G
from runlog import Message

TOPIC_VEHICLE = "/estimate/vehicle"
_EZ = np.array([0.0, 0.0, 1.0])
_GVEC = np.array([0.0, 0.0, G])
_EYE7 = np.eye(7)
_ZERO3 = np.zeros(3)
GROUND_MARGIN = 0.05  # m: a vehicle this close to the ground may be standing on it
_K_BOUNDS = (0.5, 2.0)  # thrust scale factor: beyond this the thrust mapping is wrong, not off


@dataclass
class VehicleEstimateMsg(Message):
    """``/estimate/vehicle``: position, velocity, attitude and body rate at ``t``."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.VehicleEstimate"
    t: float
    p: list[float]
    v: list[float]
    q: list[float]  # (w, x, y, z), FLU body to our frame
    omega: list[float]  # FLU body rates, rad/s
    thrust_scale: float
    cov_diag: list[float]  # variances of (p, v, k)


@dataclass(frozen=True)
class VehicleEstimate:
    """The vehicle at time ``t`` (our frame, SI units)."""

    t: float
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray  # (w, x, y, z)
    omega: np.ndarray  # FLU body rates
    acc: np.ndarray  # p'' from the thrust model
    thrust_scale: float
    cov: np.ndarray  # 7x7 of (p, v, k)
    valid: bool = True

    @property
    def R(self) -> np.ndarray:
        return frames.quat_to_rotmat(self.q)

    def message(self) -> VehicleEstimateMsg:
        return VehicleEstimateMsg(
            t=self.t,
            p=self.p.tolist(),
            v=self.v.tolist(),
            q=self.q.tolist(),
            omega=self.omega.tolist(),
            thrust_scale=self.thrust_scale,
            cov_diag=np.diag(self.cov).tolist(),
        )


@dataclass
class InputHistory:
    """Commanded (a_q, FLU rates) and telemetry rates, with their times, for a short while."""

    keep: float = 1.0  # s of history kept
    commands: deque = field(default_factory=deque)  # (t, a_q, omega (3,))
    rates: deque = field(default_factory=deque)  # telemetry body rates (t, omega (3,))

    def set_inputs(self, t: float, a_q: float, omega) -> None:
        w = np.asarray(omega, dtype=float).reshape(3)
        if self.commands and t < self.commands[-1][0]:
            return  # a command from the past cannot be applied any more
        self.commands.append((float(t), float(a_q), w))
        while len(self.commands) > 2 and self.commands[1][0] < t - self.keep:
            self.commands.popleft()

    def set_rate(self, t: float, omega) -> None:
        if self.rates and t <= self.rates[-1][0]:
            return
        self.rates.append((float(t), np.asarray(omega, dtype=float).reshape(3)))
        while len(self.rates) > 1 and self.rates[0][0] < t - self.keep:
            self.rates.popleft()

    def rate_at(self, t: float) -> np.ndarray | None:
        """The telemetry rate sampled at exactly ``t`` (a breakpoint), if any."""
        for tr, w in reversed(self.rates):
            if abs(tr - t) < 1e-9:
                return w
            if tr < t:
                return None
        return None

    def command_at(self, t: float) -> tuple[float, np.ndarray] | None:
        """The command in force at ``t`` (the first one if ``t`` precedes all)."""
        if not self.commands:
            return None
        # newest first: t is nearly always within the last few commands
        for c in reversed(self.commands):
            if c[0] <= t:
                return c[1], c[2]
        c = self.commands[0]
        return c[1], c[2]

    def breakpoints(self, t0: float, t1: float) -> list[float]:
        """Times in (t0, t1) where the command changes or a rate was measured, with
        t0 and t1 at the ends."""
        inner = set()
        for c in reversed(self.commands):  # newest first, up to t0 (times ascend)
            if c[0] <= t0:
                break
            if c[0] < t1:
                inner.add(c[0])
        for r in reversed(self.rates):
            if r[0] <= t0 + 1e-9:
                break
            if r[0] < t1 - 1e-9:
                inner.add(r[0])
        if not inner:
            return [t0, t1]
        return [t0, *sorted(inner), t1]


def lag_rate(w: np.ndarray, w_cmd: np.ndarray, h: float, tau: float, amax: float) -> np.ndarray:
    """Body rate after ``h`` s of the emulated rate loop: first order with time
    constant ``tau`` whose angular acceleration saturates at ``amax``, per axis
    (the SITL's inner loop, issue 3), solved exactly for a constant command."""
    out = np.empty(3)
    for i in range(3):
        e = float(w_cmd[i] - w[i])
        sign = 1.0 if e >= 0 else -1.0
        if tau <= 0:
            out[i] = w[i] + sign * min(abs(e), amax * h)
            continue
        t_lin = (abs(e) - amax * tau) / amax  # saturated until |e| = amax tau
        if t_lin >= h:
            out[i] = w[i] + sign * amax * h
        elif t_lin > 0:
            out[i] = w_cmd[i] - sign * amax * tau * math.exp(-(h - t_lin) / tau)
        else:
            out[i] = w_cmd[i] - e * math.exp(-h / tau)
    return out


@dataclass
class _Shape:
    """What the thrust model needs at one time: attitude, lagged thrust and rate."""

    q: np.ndarray
    a_eff: float
    w_eff: np.ndarray
    # False while the telemetry contradicts the commanded rates (the autopilot flies
    # its own mode, e.g. AUTO.LAND): the rate is then held at the last telemetry.
    commands_in_force: bool = True


def _quat_times_exp(q: np.ndarray, w: np.ndarray, h: float) -> tuple[float, float, float, float]:
    """q * exp(w h) (Hamilton product with the rotation by w h), as floats: the
    attitude carried through an interval at a constant rate (no numpy calls)."""
    px, py, pz = float(w[0]) * h, float(w[1]) * h, float(w[2]) * h
    th = math.sqrt(px * px + py * py + pz * pz)
    if th < 1e-12:
        ew, ex, ey, ez = 1.0, 0.5 * px, 0.5 * py, 0.5 * pz
    else:
        sn = math.sin(0.5 * th) / th
        ew, ex, ey, ez = math.cos(0.5 * th), sn * px, sn * py, sn * pz
    w1, x1, y1, z1 = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    return (
        w1 * ew - x1 * ex - y1 * ey - z1 * ez,
        w1 * ex + x1 * ew + y1 * ez - z1 * ey,
        w1 * ey - x1 * ez + y1 * ew + z1 * ex,
        w1 * ez + x1 * ey - y1 * ex + z1 * ew,
    )


def _attitude_error(q0: np.ndarray, q1: np.ndarray) -> tuple[float, float, float]:
    """log(q0^-1 q1), the rotation vector from q0 to q1 (shortest way), on floats."""
    a, b, c, d = float(q0[0]), -float(q0[1]), -float(q0[2]), -float(q0[3])
    e, f, g, h = float(q1[0]), float(q1[1]), float(q1[2]), float(q1[3])
    w = a * e - b * f - c * g - d * h
    x = a * f + b * e + c * h - d * g
    y = a * g - b * h + c * e + d * f
    z = a * h + b * g - c * f + d * e
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return 2.0 * x, 2.0 * y, 2.0 * z
    k = 2.0 * math.atan2(s, w) / s
    return k * x, k * y, k * z


class VehicleFilter:
    """Kalman filter of (p, v, k) with a complementary attitude filter (module docstring)."""

    RATE_MISMATCH = 0.3  # rad/s: telemetry this far from the rate loop model disowns the commands
    ATTITUDE_GAIN = 0.2  # share of each attitude measurement: ~1/3 of its noise

    def __init__(self, vehicle: VehicleConfig, cfg: EstimatorConfig, inputs: InputHistory):
        self.vehicle = vehicle
        self.cfg = cfg
        self.inputs = inputs
        self.kf = KalmanFilter(dim_x=7, dim_z=3)
        self.kf.H = np.hstack([np.eye(3), np.zeros((3, 4))])
        self.kf.R = np.eye(3) * cfg.noise_pos**2
        self.t: float | None = None
        self.shape: _Shape | None = None
        self.gate = float(chi2.ppf(cfg.gate_probability, 3))
        self.nis: float | None = None
        self.rejected = False
        self.consecutive_rejections = 0
        self.resets = 0
        self.last_reset_t: float | None = None
        self.frames_used = 0
        self.x_prior = np.zeros(7)
        self.P_prior = np.eye(7)
        self.frames_rejected = 0
        self._q: dict[float, np.ndarray] = {}  # Q per step size

    @property
    def initialised(self) -> bool:
        return self.t is not None

    # ------------------------------------------------------------------ model

    def _telemetry_reset(
        self, w_model: np.ndarray, w_cmd: np.ndarray, in_force: bool, measured
    ) -> tuple[np.ndarray, bool]:
        """The rate after a telemetry sample (if any) and whether the commands are in
        force: disowned when the model misses the telemetry by ``RATE_MISMATCH``,
        owned again when the command itself matches it."""
        if measured is None or np.array_equal(measured, w_model):  # none, or applied already
            return w_model, in_force
        ref = w_model if in_force else w_cmd
        return measured, float(np.max(np.abs(measured - ref))) <= self.RATE_MISMATCH

    def _advance_shape(self, shape: _Shape, t0: float, t1: float) -> tuple[_Shape, np.ndarray]:
        """Carry attitude and lags from t0 to t1 under one command; returns the
        new shape and the mean thrust vector R e_z a_eff over the interval."""
        h = t1 - t0
        cmd = self.inputs.command_at(t0)
        a_cmd, w_cmd = (shape.a_eff, shape.w_eff) if cmd is None else cmd
        tau_a = self.vehicle.thrust_tau
        ea = math.exp(-h / tau_a) if tau_a > 0 else 0.0
        a1 = a_cmd + (shape.a_eff - a_cmd) * ea
        a_mean = a_cmd + (shape.a_eff - a_cmd) * (tau_a / h * (1.0 - ea) if h > 0 else 1.0)
        # The rate loop's state is reset to each telemetry rate (at breakpoints).
        w0, in_force = self._telemetry_reset(
            shape.w_eff, w_cmd, shape.commands_in_force, self.inputs.rate_at(t0)
        )
        w1 = lag_rate(
            w0, w_cmd if in_force else w0, h, self.vehicle.rate_tau, self.vehicle.ang_accel_max
        )
        w = 0.5 * (w0 + w1)
        w1, in_force = self._telemetry_reset(w1, w_cmd, in_force, self.inputs.rate_at(t1))
        qw, qx, qy, qz = _quat_times_exp(shape.q, w, 0.5 * h)
        # thrust axis R(q_mid) e_z of the normalised mid-interval attitude
        n2 = qw * qw + qx * qx + qy * qy + qz * qz
        k = 2.0 * a_mean / n2
        c = np.array(
            [k * (qx * qz + qw * qy), k * (qy * qz - qw * qx), a_mean - k * (qx * qx + qy * qy)]
        )
        qw, qx, qy, qz = _quat_times_exp(shape.q, w, h)
        r = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        return _Shape(np.array([qw / r, qx / r, qy / r, qz / r]), a1, w1, in_force), c

    def _transition(
        self, h: float, c: np.ndarray, gravity: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        F = _EYE7.copy()
        F[0, 3] = F[1, 4] = F[2, 5] = h
        F[0:3, 6] = 0.5 * h * h * c
        F[3:6, 6] = h * c
        u = np.zeros(7)
        if gravity:
            u[2], u[5] = -0.5 * h * h * G, -h * G
        Q = self._q.get(h)
        if Q is None:
            Q = self._q[h] = self._noise(h)
        return F, u, Q

    def _noise(self, h: float) -> np.ndarray:
        """Q over h: white acceleration noise on p, v; random walk of k."""
        if len(self._q) > 64:  # step sizes: a handful in lockstep, more in real time
            self._q.clear()
        qa = self.cfg.vehicle_accel_noise**2
        Q = np.zeros((7, 7))
        Q[0:3, 0:3] = qa * h**3 / 3 * np.eye(3)
        Q[0:3, 3:6] = Q[3:6, 0:3] = qa * h**2 / 2 * np.eye(3)
        Q[3:6, 3:6] = qa * h * np.eye(3)
        Q[6, 6] = self.cfg.vehicle_thrust_scale_noise**2 * h
        Q.flags.writeable = False  # shared by every step of this size
        return Q

    def propagate(
        self, x: np.ndarray, P: np.ndarray, shape: _Shape, t0: float, t1: float
    ) -> tuple[np.ndarray, np.ndarray, _Shape, list[tuple[float, np.ndarray]]]:
        """Predict (x, P, shape) from t0 to t1; also the (h, acceleration) segments
        the pole's attached model is driven with."""
        segments = []
        ts = self.inputs.breakpoints(t0, t1)
        for ta, tb in zip(ts[:-1], ts[1:], strict=True):
            rest = tb - ta
            while rest > 1e-9:
                h = min(rest, self.cfg.max_step)
                shape, c = self._advance_shape(shape, tb - rest, tb - rest + h)
                acc = float(x[6]) * c - _GVEC
                if x[2] <= self.cfg.ground + GROUND_MARGIN and acc[2] < 0 and x[5] <= 0.1:
                    # On the ground with less than hover thrust: it holds the vehicle
                    # (and the thrust scale learns nothing from it).
                    F, u, Q = self._transition(h, np.zeros(3), gravity=False)
                    x = x.copy()
                    x[3:6] = 0.0
                    acc = np.zeros(3)
                else:
                    F, u, Q = self._transition(h, c)
                segments.append((h, acc))
                x = F @ x + u
                P = F @ P @ F.T + Q
                rest -= h
        return x, P, shape, segments

    # ------------------------------------------------------------------ frames

    def _initial_shape(self, t: float, q: np.ndarray) -> _Shape:
        cmd = self.inputs.command_at(t)
        a, w = (G, np.zeros(3)) if cmd is None else cmd
        return _Shape(q, a, w.copy())

    def reset(self, t: float, p: np.ndarray, q: np.ndarray) -> None:
        """Start again from one measurement: p measured, v unknown (1 m/s), k = 1."""
        self.kf.x = np.concatenate([p, np.zeros(3), [1.0]])
        self.kf.P = np.diag([self.cfg.noise_pos**2] * 3 + [1.0] * 3 + [0.05**2])
        self.t = t
        self.shape = self._initial_shape(t, q)
        self.consecutive_rejections = 0
        self.x_prior, self.P_prior = self.kf.x.copy(), self.kf.P.copy()

    def advance(self, t: float) -> list[tuple[float, np.ndarray]]:
        """Predict the filter to capture time ``t`` (keeping the prior for the pole's
        release test); returns the (h, acceleration) segments of the interval."""
        x, P, shape, segments = self.propagate(self.kf.x, self.kf.P, self.shape, self.t, t)
        self.kf.x, self.kf.P, self.shape, self.t = x, P, shape, t
        self.x_prior, self.P_prior = x.copy(), P.copy()
        return segments

    def correct(self, p: np.ndarray, q: np.ndarray) -> bool:
        """Gate and apply one vehicle pose at the filter time; returns whether it
        was accepted. ``reset_after`` consecutive rejections restart the filter."""
        y = p - self.kf.x[0:3]
        S = self.kf.P[0:3, 0:3] + self.kf.R
        S_inv = np.linalg.inv(S)
        self.nis = float(y @ S_inv @ y)
        self.rejected = self.nis > self.gate
        if self.rejected:
            self.frames_rejected += 1
            self.consecutive_rejections += 1
            if self.consecutive_rejections >= self.cfg.reset_after:
                self.resets += 1
                self.last_reset_t = self.t
                self.reset(self.t, p, q)
            return False
        self.consecutive_rejections = 0
        self.frames_used += 1
        # filterpy's KalmanFilter.update written out for H = [I 0] (the same
        # gain and Joseph form; its generic version costs ~50 us more per frame).
        P, R = self.kf.P, self.kf.R
        K = P[:, 0:3] @ S_inv
        x = self.kf.x + K @ y
        x[6] = min(max(x[6], _K_BOUNDS[0]), _K_BOUNDS[1])
        I_KH = _EYE7.copy()
        I_KH[:, 0:3] -= K
        self.kf.x = x
        self.kf.P = I_KH @ P @ I_KH.T + K @ R @ K.T
        # Complementary attitude filter: propagated attitude pulled toward the measurement.
        shape = self.shape
        err = _attitude_error(shape.q, q)
        qw, qx, qy, qz = _quat_times_exp(shape.q, err, self.ATTITUDE_GAIN)
        r = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        shape.q = np.array([qw / r, qx / r, qy / r, qz / r])
        return True

    def predict_to(self, now: float) -> tuple[VehicleEstimate, list[tuple[float, np.ndarray]]]:
        """The estimate carried forward from the newest frame to ``now``, and the
        acceleration segments of that interval."""
        segments: list[tuple[float, np.ndarray]] = []
        if not self.initialised:
            nan3 = np.full(3, np.nan)
            return VehicleEstimate(
                now, nan3, nan3, np.array([1.0, 0, 0, 0]), np.zeros(3), nan3, 1.0,
                np.full((7, 7), np.nan), valid=False,
            ), segments  # fmt: skip
        if now > self.t:
            x, P, shape, segments = self.propagate(self.kf.x, self.kf.P, self.shape, self.t, now)
        else:
            x, P, shape = self.kf.x, self.kf.P, self.shape
        omega = shape.w_eff
        acc = float(x[6]) * frames.quat_to_rotmat(shape.q)[:, 2] * shape.a_eff - _GVEC
        return VehicleEstimate(
            t=now, p=x[0:3].copy(), v=x[3:6].copy(), q=shape.q.copy(), omega=omega.copy(),
            acc=acc, thrust_scale=float(x[6]), cov=P.copy(),
        ), segments  # fmt: skip

    def thrust_now(self) -> tuple[np.ndarray, float]:
        """Rotation and effective mass-normalised thrust k a_eff at the filter time."""
        return frames.quat_to_rotmat(self.shape.q), float(self.kf.x[6]) * self.shape.a_eff
