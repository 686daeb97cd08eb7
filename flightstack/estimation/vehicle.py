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

Own mode: once the loop hands the vehicle to its autopilot (AUTO.LAND),
:meth:`InputHistory.release` says no command of ours is in force: the model holds
the thrust and rate it had (the loop's hold setpoints would have pulled the
thrust scale to its bound), and within ``GROUND_MARGIN`` a sinking vehicle's
acceleration noise ramps up to ``TOUCHDOWN_ACCEL_NOISE``, since the touchdown
stops it within a frame in a way no model here knows.

Latency: frames are stamped with their capture time; the filter state lives at
the newest capture time and :meth:`VehicleFilter.predict_to` carries a copy
forward to ``now`` through the buffered commands (a delayed-state filter: in
lockstep the mocap latency is constant and frames arrive in order, so no
measurement ever has to be inserted into the past; an out-of-order frame is
dropped and counted).
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass, field
from typing import ClassVar

import casadi as ca
import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2

from flightstack.estimation.config import EstimatorConfig
from flightstack.estimation.pole_ekf import _CACHE, _Fast
from planner import frames
from planner.config import VehicleConfig
from planner.models import G
from runlog import Message

TOPIC_VEHICLE = "/estimate/vehicle"
_EZ = np.array([0.0, 0.0, 1.0])
_GVEC = np.array([0.0, 0.0, G])
_EYE7 = np.eye(7)
GROUND_MARGIN = 0.05  # m: a vehicle this close to the ground may be standing on it
# m/s^2/sqrt(Hz): the acceleration noise this close to the ground, sinking, with no
# command of ours in force (its own mode lands it): the touchdown stops it within a
# frame, which the held-thrust model cannot know (at 0.3 every frame after it was
# rejected). It ramps in with the sink rate (:func:`touchdown_share`), so once the
# vehicle stands still the usual noise smooths the estimate again.
TOUCHDOWN_ACCEL_NOISE = 10.0
TOUCHDOWN_SINK = (0.1, 0.5)  # m/s: sink rates at which that noise begins and is whole


def touchdown_share(vz: float) -> float:
    """The share of ``TOUCHDOWN_ACCEL_NOISE``'s variance at vertical velocity ``vz``."""
    lo, hi = TOUCHDOWN_SINK
    return min(max((-vz - lo) / (hi - lo), 0.0), 1.0)


_K_BOUNDS = (0.5, 2.0)  # thrust scale factor: beyond this the thrust mapping is wrong, not off

# With ``[estimator] jit`` the filter's arithmetic runs in two compiled CasADi
# functions (one call per frame, one per estimate) instead of ~40 small numpy and
# float operations per command segment: the same equations as VehicleFilter's,
# written once more on SX symbols (branches as if_else, module end), tested equal.
#
# Packed state ``s`` (65): x (7), P (49, column-major), attitude q (4), lagged
# thrust a_eff, rate w_eff (3), commands_in_force (1 or 0).
# One segment row (15): h, commanded a_q, commanded rate (3), has_command,
# telemetry rate at the start (flag, 3), at the end (flag, 3), active (0: padding).
_NS = 65
_NROW = 15
SEGMENTS = 8  # segments per compiled call; longer intervals take several calls
_NO_RATES = (0.0,) * 8 + (1.0,)  # a row's end: no telemetry rate at either end, active
_NO_COMMAND = (0.0,) * 5  # a row's command part (a_q, rate, has_command) before any command
_NO_COMMAND_ROW = np.array([0.0, *_NO_COMMAND, *_NO_RATES])  # its whole row, h = 0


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
    # The filter's gate on the newest frame, to read a rejection or a reset offline:
    nis: float | None = None  # the newest frame's NIS (3 dof; the default gate 21.1)
    frames_rejected: int = 0  # mocap frames the gate has rejected since the start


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

    def message(self, nis: float | None = None, frames_rejected: int = 0) -> VehicleEstimateMsg:
        """The log record; ``nis`` and ``frames_rejected`` from the filter's gate."""
        return VehicleEstimateMsg(
            t=self.t,
            p=self.p.tolist(),
            v=self.v.tolist(),
            q=self.q.tolist(),
            omega=self.omega.tolist(),
            thrust_scale=self.thrust_scale,
            cov_diag=self.cov.diagonal().tolist(),
            nis=nis,
            frames_rejected=frames_rejected,
        )


@dataclass
class InputHistory:
    """Commanded (a_q, FLU rates) and telemetry rates, with their times, for a short while."""

    keep: float = 1.0  # s of history kept
    # (t, a_q, omega (3,), (a_q, *omega, 1.0) as floats: a compiled segment row's
    # command part, and that row without telemetry rates and h = 0 as an array);
    # a_q and omega None from a :meth:`release`
    commands: deque = field(default_factory=deque)
    rates: deque = field(default_factory=deque)  # telemetry body rates (t, omega (3,))

    def set_inputs(self, t: float, a_q: float, omega) -> None:
        w = np.asarray(omega, dtype=float).reshape(3)
        if self.commands and t < self.commands[-1][0]:
            return  # a command from the past cannot be applied any more
        a = float(a_q)
        part = (a, *w.tolist(), 1.0)
        self._append((float(t), a, w, part, np.array([0.0, *part, *_NO_RATES])))

    def _append(self, entry: tuple) -> None:
        """A command entry, and the history trimmed to ``keep`` behind it."""
        self.commands.append(entry)
        t = entry[0]
        while len(self.commands) > 2 and self.commands[1][0] < t - self.keep:
            self.commands.popleft()

    def release(self, t: float) -> None:
        """From ``t`` no command of ours is in force (the autopilot flies its own mode,
        e.g. AUTO.LAND): the model holds the thrust and rate it had, as before the
        first command, until the next :meth:`set_inputs`."""
        if self.commands and (t < self.commands[-1][0] or self.commands[-1][1] is None):
            return
        self._append((float(t), None, None, _NO_COMMAND, _NO_COMMAND_ROW.copy()))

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
        c = self.entry_at(t)
        return None if c is None or c[1] is None else (c[1], c[2])

    def entry_at(self, t: float) -> tuple | None:
        """The ``commands`` entry of :meth:`command_at`."""
        if not self.commands:
            return None
        # newest first: t is nearly always within the last few commands
        for c in reversed(self.commands):
            if c[0] <= t:
                return c
        return self.commands[0]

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


class Segments:
    """The (h, acceleration) steps of one propagation, what the attached pole
    model is driven with; iterates as (h, acc (3,)) pairs."""

    __slots__ = ("acc", "h")

    def __init__(self, h: np.ndarray, acc: np.ndarray):
        self.h, self.acc = h, acc

    def __iter__(self):
        return zip(self.h, self.acc, strict=True)

    def __len__(self) -> int:
        return len(self.h)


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
        self._s: np.ndarray | None = None
        self._shape: _Shape | None = None
        self.gate = float(chi2.ppf(cfg.gate_probability, 3))
        self.nis: float | None = None
        self.rejected = False
        self.consecutive_rejections = 0
        self._run_nis = (math.inf, 0.0)  # (min, max) NIS of the rejections in a row
        self.resets = 0
        self.last_reset_t: float | None = None
        self.last_reset_nis = (math.nan, math.nan)  # that run's (min, max) at the last reset
        self.frames_used = 0
        self._s_prior: np.ndarray | None = None
        self.x_prior = np.zeros(7)
        self.P_prior = np.eye(7)
        self.frames_rejected = 0
        self._q: dict[float, np.ndarray] = {}  # Q per step size
        # The compiled path (module end); its packed state, None when stale.
        self._fast = cfg.jit
        if self._fast:
            frame_fn, predict_fn = vehicle_functions(vehicle, cfg)
            self._frame_fn, self._predict_fn = _Fast(frame_fn), _Fast(predict_fn)

    @property
    def initialised(self) -> bool:
        return self.t is not None

    # On the compiled path the state lives packed (``_s``, the prior ``_s_prior``);
    # shape and prior are unpacked when first read, which most frames do not.

    @property
    def shape(self) -> _Shape | None:
        """Attitude and lags at the filter time."""
        if self._shape is None and self._s is not None:
            s = self._s
            self._shape = _Shape(s[56:60], float(s[60]), s[61:64], bool(s[64]))
        return self._shape

    @shape.setter
    def shape(self, value: _Shape | None) -> None:
        self._shape = value

    @property
    def x_prior(self) -> np.ndarray:
        """(p, v, k) predicted to the newest frame, before its correction."""
        if self._x_prior is None:
            self._x_prior = self._s_prior[0:7]
        return self._x_prior

    @x_prior.setter
    def x_prior(self, value: np.ndarray) -> None:
        self._x_prior = value

    @property
    def P_prior(self) -> np.ndarray:
        """The covariance of :attr:`x_prior`."""
        if self._P_prior is None:
            self._P_prior = self._s_prior[7:56].reshape((7, 7), order="F")
        return self._P_prior

    @P_prior.setter
    def P_prior(self, value: np.ndarray) -> None:
        self._P_prior = value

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
        self, h: float, c: np.ndarray, gravity: bool = True, touchdown: float = 0.0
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
        if touchdown > 0.0:  # the variance ramps from the usual to the touchdown's
            qa0, qa1 = self.cfg.vehicle_accel_noise**2, TOUCHDOWN_ACCEL_NOISE**2
            Q = Q + self._noise(h, touchdown * (qa1 - qa0), k_noise=False)
        return F, u, Q

    def _noise(self, h: float, qa: float | None = None, k_noise: bool = True) -> np.ndarray:
        """Q over h: white acceleration noise (``qa``, default the config's) on p, v;
        random walk of k."""
        if len(self._q) > 64:  # step sizes: a handful in lockstep, more in real time
            self._q.clear()
        if qa is None:
            qa = self.cfg.vehicle_accel_noise**2
        Q = np.zeros((7, 7))
        Q[0:3, 0:3] = qa * h**3 / 3 * np.eye(3)
        Q[0:3, 3:6] = Q[3:6, 0:3] = qa * h**2 / 2 * np.eye(3)
        Q[3:6, 3:6] = qa * h * np.eye(3)
        Q[6, 6] = self.cfg.vehicle_thrust_scale_noise**2 * h if k_noise else 0.0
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
                commanded = self.inputs.command_at(tb - rest) is not None
                shape, c = self._advance_shape(shape, tb - rest, tb - rest + h)
                acc = float(x[6]) * c - _GVEC
                if (
                    commanded
                    and x[2] <= self.cfg.ground + GROUND_MARGIN
                    and acc[2] < 0
                    and x[5] <= 0.1
                ):
                    # On the ground with less than hover thrust: it holds the vehicle
                    # (and the thrust scale learns nothing from it). Not without a
                    # command (its own mode lands it: the held thrust says nothing).
                    F, u, Q = self._transition(h, np.zeros(3), gravity=False)
                    x = x.copy()
                    x[3:6] = 0.0
                    acc = np.zeros(3)
                else:
                    near = not commanded and x[2] <= self.cfg.ground + GROUND_MARGIN
                    share = touchdown_share(float(x[5])) if near else 0.0
                    F, u, Q = self._transition(h, c, touchdown=share)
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
        self._run_nis = (math.inf, 0.0)
        self.x_prior, self.P_prior = self.kf.x.copy(), self.kf.P.copy()
        self._s = None

    def advance(self, t: float) -> list[tuple[float, np.ndarray]]:
        """Predict the filter to capture time ``t`` (keeping the prior for the pole's
        release test); returns the (h, acceleration) segments of the interval."""
        if self._fast:
            (s, _acc, _acc_end), segments = self._run(self.t, t, self._predict_fn)
            self.t = t
            self._set_state(s)
            self.x_prior, self.P_prior = self.kf.x, self.kf.P
            return segments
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
        if not self._gate(float(y @ S_inv @ y), p, q):
            return False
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

    def _gate(self, nis: float, p: np.ndarray, q: np.ndarray) -> bool:
        """Whether a pose of this NIS is accepted (counting, and resetting after
        ``reset_after`` rejections in a row)."""
        self.nis = nis
        self.rejected = nis > self.gate
        if self.rejected:
            self.frames_rejected += 1
            self.consecutive_rejections += 1
            lo, hi = self._run_nis
            self._run_nis = (min(lo, nis), max(hi, nis))
            if self.consecutive_rejections >= self.cfg.reset_after:
                self.resets += 1
                self.last_reset_t = self.t
                self.last_reset_nis = self._run_nis
                self.reset(self.t, p, q)
            return False
        self.consecutive_rejections = 0
        self._run_nis = (math.inf, 0.0)
        self.frames_used += 1
        return True

    def frame(self, t: float, p: np.ndarray, q: np.ndarray) -> tuple[Segments, bool]:
        """:meth:`advance` to ``t``, then :meth:`correct` with the pose (p, q): the
        segments and whether the pose was accepted (compiled: one call)."""
        if not self._fast:
            segments = self.advance(t)
            return segments, self.correct(p, q)
        (s_prior, _acc, s_post, nis), segments = self._run(self.t, t, self._frame_fn, p, q)
        return segments, self.take_frame(t, s_prior, s_post, float(nis[0]), p, q)

    def take_frame(
        self, t: float, s_prior: np.ndarray, s_post: np.ndarray, nis: float, p, q
    ) -> bool:
        """A compiled frame's outputs (packed prior and posterior at ``t``, the
        pose's NIS) gated and taken as :meth:`frame` does; whether it was accepted."""
        self.t = t
        self._s_prior, self._x_prior, self._P_prior = s_prior, None, None
        if self._gate(nis, p, q):
            self._set_state(s_post)
            return True
        if self.last_reset_t != t:  # (a reset has set its own state)
            self._set_state(s_prior)
        return False

    # ------------------------------------------------------------------ compiled path

    def packed_state(self) -> np.ndarray:
        """The packed state (see ``_NS``) of kf.x, kf.P and the shape."""
        if self._s is None:
            sh = self.shape
            self._s = np.concatenate(
                [self.kf.x, self.kf.P.ravel(order="F"), sh.q, [sh.a_eff], sh.w_eff,
                 [1.0 if sh.commands_in_force else 0.0]]
            )  # fmt: skip
        return self._s

    def _set_state(self, s: np.ndarray) -> None:
        """kf.x, kf.P and the shape as views of a packed state that nothing else holds."""
        self._s, self._shape = s, None
        self.kf.x, self.kf.P = s[0:7], s[7:56].reshape((7, 7), order="F")

    def _rows(self, t0: float, t1: float) -> list[float]:
        """The steps :meth:`propagate` takes from t0 to t1, as flat segment rows."""
        inputs, max_step = self.inputs, self.cfg.max_step
        entry_at = inputs.entry_at
        rates = bool(inputs.rates)  # the offboard loop sends none
        rows: list[float] = []
        ts = inputs.breakpoints(t0, t1)
        for ta, tb in zip(ts[:-1], ts[1:], strict=True):
            rest = tb - ta
            while rest > 1e-9:
                h = min(rest, max_step)
                s0 = tb - rest
                c = entry_at(s0)
                rows.append(h)
                rows += _NO_COMMAND if c is None else c[3]
                if rates:
                    for r in (inputs.rate_at(s0), inputs.rate_at(s0 + h)):
                        rows += (0.0, 0.0, 0.0, 0.0) if r is None else (1.0, r[0], r[1], r[2])
                    rows.append(1.0)
                else:
                    rows += _NO_RATES
                rest -= h
        return rows

    def rows_into(self, buf: np.ndarray, t1: float) -> int | None:
        """:meth:`_rows` from the filter time to ``t1`` written into ``buf`` (for a
        compiled call's rows input, as ``frame_step`` takes them), zero-padded; the
        number of rows, or None (``buf`` partly written) if they do not fit."""
        if not self._fast:
            return None
        inputs = self.inputs
        if inputs.rates:  # telemetry rates in the rows: the general way
            rows = self._rows(self.t, t1)
            n = len(rows)
            if n > len(buf):
                return None
            buf[:n] = rows
            buf[n:] = 0.0
            return n // _NROW
        # The offboard loop's case: each row is its command's (InputHistory.commands)
        # with h in front; the same steps as _rows, without a list of floats to convert.
        max_step, entry_at, t0 = self.cfg.max_step, inputs.entry_at, self.t
        # the breakpoints without rates: command times in (t0, t1), each once, ascending
        # (newest first, the deque's times ascend: equal times come together)
        inner: list[float] = []
        for c in reversed(inputs.commands):
            tc = c[0]
            if tc <= t0:
                break
            if tc < t1 and (not inner or inner[-1] != tc):
                inner.append(tc)
        ts = [t0, *reversed(inner), t1]
        k, end = 0, len(buf)
        ta = t0
        for i in range(1, len(ts)):
            tb = ts[i]
            rest = tb - ta
            while rest > 1e-9:
                if k == end:
                    return None
                h = rest if rest < max_step else max_step  # min(rest, max_step)
                c = entry_at(tb - rest)
                buf[k : k + _NROW] = _NO_COMMAND_ROW if c is None else c[4]
                buf[k] = h
                k += _NROW
                rest -= h
            ta = tb
        buf[k:] = 0.0
        return k // _NROW

    @staticmethod
    def segments_of(rows: list[float], acc: np.ndarray) -> Segments:
        """The segments of one compiled call's (padded) rows and its 3 x n acc."""
        h = np.array(rows[0::_NROW])
        n = int(np.count_nonzero(rows[_NROW - 1 :: _NROW]))
        return Segments(h[:n], acc.reshape(-1, 3)[:n])

    def estimate_of(self, now: float, s: np.ndarray, acc: np.ndarray) -> VehicleEstimate:
        """The estimate at ``now`` of a packed state that nothing else holds."""
        # (positional: keywords cost a third more, and this runs every tick)
        # t, p, v, q, omega, acc, thrust_scale, cov
        return VehicleEstimate(
            now, s[0:3], s[3:6], s[56:60], s[61:64], acc, float(s[6]),
            s[7:56].reshape((7, 7), order="F"),
        )  # fmt: skip

    def _run(self, t0: float, t1: float, last: _Fast, *args) -> tuple[list[np.ndarray], Segments]:
        """Propagate the packed state from t0 to t1, ``SEGMENTS`` rows per call, the
        last call through ``last`` (with ``args``); its outputs and the segments."""
        rows = self._rows(t0, t1)
        n = len(rows) // _NROW
        width = _NROW * SEGMENTS
        s = self.packed_state()
        hs, accs = [], []
        while len(rows) > width:
            chunk, rows = rows[:width], rows[width:]
            s, acc, _ = self._predict_fn.flat(s, chunk)
            hs += chunk[0::_NROW]
            accs.append(acc)
        out = last.flat(s, rows + [0.0] * (width - len(rows)), *args)
        hs += rows[0::_NROW]
        accs.append(out[1])
        acc = (accs[0] if len(accs) == 1 else np.concatenate(accs)).reshape(-1, 3)[:n]
        return out, Segments(np.array(hs), acc)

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
        if now > self.t and self._fast:
            (s, _acc, acc), segments = self._run(self.t, now, self._predict_fn)
            return self.estimate_of(now, s, acc), segments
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


# --------------------------------------------------------------------------- compiled path


def _sx_quat_times_exp(q, w, h):
    """:func:`_quat_times_exp` on SX."""
    p = w * h
    th = ca.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2])
    small = th < 1e-12
    sn = ca.if_else(small, 0.5, ca.sin(0.5 * th) / th)
    ew = ca.if_else(small, 1.0, ca.cos(0.5 * th))
    ex, ey, ez = sn * p[0], sn * p[1], sn * p[2]
    w1, x1, y1, z1 = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        w1 * ew - x1 * ex - y1 * ey - z1 * ez,
        w1 * ex + x1 * ew + y1 * ez - z1 * ey,
        w1 * ey - x1 * ez + y1 * ew + z1 * ex,
        w1 * ez + x1 * ey - y1 * ex + z1 * ew,
    )


def _sx_unit(q):
    return q / ca.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])


def _sx_attitude_error(q0, q1):
    """:func:`_attitude_error` on SX."""
    a, b, c, d = q0[0], -q0[1], -q0[2], -q0[3]
    e, f, g, h = q1[0], q1[1], q1[2], q1[3]
    w = a * e - b * f - c * g - d * h
    v = ca.vertcat(a * f + b * e + c * h - d * g, a * g - b * h + c * e + d * f,
                   a * h + b * g - c * f + d * e)  # fmt: skip
    flip = w < 0
    w = ca.if_else(flip, -w, w)
    v = ca.if_else(flip, -v, v)
    s = ca.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    return ca.if_else(s < 1e-12, 2.0, 2.0 * ca.atan2(s, w) / s) * v


def _sx_lag_rate(w, w_cmd, h, tau: float, amax: float):
    """:func:`lag_rate` on SX."""
    e = w_cmd - w
    sign = ca.if_else(e >= 0, 1.0, -1.0)
    if tau <= 0:
        return w + sign * ca.fmin(ca.fabs(e), amax * h)
    t_lin = (ca.fabs(e) - amax * tau) / amax
    return ca.if_else(
        t_lin >= h,
        w + sign * amax * h,
        ca.if_else(
            t_lin > 0,
            w_cmd - sign * amax * tau * ca.exp(-(h - t_lin) / tau),
            w_cmd - e * ca.exp(-h / tau),
        ),
    )


def _sx_telemetry_reset(w_model, w_cmd, in_force, flag, measured):
    """:meth:`VehicleFilter._telemetry_reset` on SX (``flag``: a sample exists)."""
    differs = (
        (measured[0] != w_model[0]) + (measured[1] != w_model[1]) + (measured[2] != w_model[2])
    )
    applies = ca.logic_and(flag > 0, differs > 0)
    ref = ca.if_else(in_force > 0, w_model, w_cmd)
    d = ca.fabs(measured - ref)
    ok = ca.fmax(ca.fmax(d[0], d[1]), d[2]) <= VehicleFilter.RATE_MISMATCH
    return ca.if_else(applies, measured, w_model), ca.if_else(applies, ok, in_force)


def _sx_segment(s, row, vehicle: VehicleConfig, cfg: EstimatorConfig):
    """One step of :meth:`VehicleFilter.propagate` (``_advance_shape`` + the KF
    predict, ground included) on the packed state; an inactive row keeps ``s``."""
    x, P = s[0:7], ca.reshape(s[7:56], 7, 7)
    q, a_eff, w_eff, in_force = s[56:60], s[60], s[61:64], s[64]
    h, has_cmd = row[0], row[5] > 0
    a_cmd = ca.if_else(has_cmd, row[1], a_eff)
    w_cmd = ca.if_else(has_cmd, row[2:5], w_eff)
    tau_a = vehicle.thrust_tau
    ea = ca.exp(-h / tau_a) if tau_a > 0 else 0.0
    a1 = a_cmd + (a_eff - a_cmd) * ea
    a_mean = a_cmd + (a_eff - a_cmd) * ca.if_else(h > 0, tau_a / h * (1.0 - ea), 1.0)
    w0, in_force = _sx_telemetry_reset(w_eff, w_cmd, in_force, row[6], row[7:10])
    target = ca.if_else(in_force > 0, w_cmd, w0)
    w1 = ca.vertcat(*[
        _sx_lag_rate(w0[i], target[i], h, vehicle.rate_tau, vehicle.ang_accel_max)
        for i in range(3)
    ])  # fmt: skip
    w = 0.5 * (w0 + w1)
    w1, in_force = _sx_telemetry_reset(w1, w_cmd, in_force, row[10], row[11:14])
    qm = _sx_quat_times_exp(q, w, 0.5 * h)
    qw, qx, qy, qz = qm[0], qm[1], qm[2], qm[3]
    k = 2.0 * a_mean / (qw * qw + qx * qx + qy * qy + qz * qz)
    c = ca.vertcat(k * (qx * qz + qw * qy), k * (qy * qz - qw * qx),
                   a_mean - k * (qx * qx + qy * qy))  # fmt: skip
    q1 = _sx_unit(_sx_quat_times_exp(q, w, h))
    acc = x[6] * c - ca.DM(_GVEC)
    on_ground = ca.logic_and(
        ca.logic_and(x[2] <= cfg.ground + GROUND_MARGIN, acc[2] < 0),
        ca.logic_and(x[5] <= 0.1, has_cmd),
    )
    c = ca.if_else(on_ground, ca.SX.zeros(3), c)
    x = ca.if_else(on_ground, ca.vertcat(x[0:3], ca.SX.zeros(3), x[6]), x)
    acc = ca.if_else(on_ground, ca.SX.zeros(3), acc)
    F = ca.SX.eye(7)
    for i in range(3):
        F[i, 3 + i] = h
        F[i, 6] = 0.5 * h * h * c[i]
        F[3 + i, 6] = h * c[i]
    g = ca.if_else(on_ground, 0.0, G)
    u = ca.vertcat(0, 0, -0.5 * h * h * g, 0, 0, -h * g, 0)
    near = ca.logic_and(x[2] <= cfg.ground + GROUND_MARGIN, ca.logic_not(has_cmd))
    lo, hi = TOUCHDOWN_SINK
    share = ca.if_else(near, ca.fmin(ca.fmax((-x[5] - lo) / (hi - lo), 0.0), 1.0), 0.0)
    qa0 = cfg.vehicle_accel_noise**2
    qa = qa0 + share * (TOUCHDOWN_ACCEL_NOISE**2 - qa0)
    i3 = ca.SX.eye(3)
    Q = ca.SX.zeros(7, 7)
    Q[0:3, 0:3] = qa * h**3 / 3 * i3
    Q[0:3, 3:6] = qa * h**2 / 2 * i3
    Q[3:6, 0:3] = qa * h**2 / 2 * i3
    Q[3:6, 3:6] = qa * h * i3
    Q[6, 6] = cfg.vehicle_thrust_scale_noise**2 * h
    s_new = ca.vertcat(F @ x + u, ca.vec(F @ P @ F.T + Q), q1, a1, w1, in_force)
    active = row[14] > 0
    return ca.if_else(active, s_new, s), ca.if_else(active, acc, ca.SX.zeros(3))


def _sx_correct(s, p, q_meas, cfg: EstimatorConfig):
    """:meth:`VehicleFilter.correct`'s update (not its gate) on SX: (s after, NIS)."""
    x, P = s[0:7], ca.reshape(s[7:56], 7, 7)
    R = cfg.noise_pos**2 * ca.SX.eye(3)
    y = p - x[0:3]
    S_inv = ca.inv_minor(P[0:3, 0:3] + R)
    nis = ca.bilin(S_inv, y, y)
    K = P[:, 0:3] @ S_inv
    xn = x + K @ y
    xn[6] = ca.fmin(ca.fmax(xn[6], _K_BOUNDS[0]), _K_BOUNDS[1])
    I_KH = ca.SX.eye(7)
    I_KH[:, 0:3] -= K
    Pn = I_KH @ P @ I_KH.T + K @ R @ K.T
    q = s[56:60]
    q1 = _sx_unit(_sx_quat_times_exp(q, _sx_attitude_error(q, q_meas), VehicleFilter.ATTITUDE_GAIN))
    return ca.vertcat(xn, ca.vec(Pn), q1, s[60:65]), nis


@functools.lru_cache(maxsize=8)
def vehicle_functions_symbolic(
    vehicle: VehicleConfig, cfg: EstimatorConfig, segments: int = SEGMENTS
) -> tuple[ca.Function, ca.Function]:
    """The filter: ``frame(s, rows, p, q) -> (s prior, acc, s after, NIS)``
    (propagate through up to ``segments`` rows, then the correction, whose gate
    the caller applies) and ``predict(s, rows) -> (s, acc, acc at the end)``.

    The segment is one SX function looped by ``mapaccum`` in an MX function, so
    compiled code holds it once: in the flight loop the caches are cold at every
    call, and code size, not arithmetic, is what that costs."""
    s, row = ca.SX.sym("s", _NS), ca.SX.sym("row", _NROW)
    seg = ca.Function("veh_segment", [s, row], list(_sx_segment(s, row, vehicle, cfg)))
    p, q = ca.SX.sym("p", 3), ca.SX.sym("q", 4)
    correct = ca.Function("veh_correct", [s, p, q], list(_sx_correct(s, p, q, cfg)))
    qe = _sx_unit(s[56:60])
    axis = ca.vertcat(2 * (qe[1] * qe[3] + qe[0] * qe[2]), 2 * (qe[2] * qe[3] - qe[0] * qe[1]),
                      1 - 2 * (qe[1] * qe[1] + qe[2] * qe[2]))  # fmt: skip
    acc_of = ca.Function("veh_acc", [s], [s[6] * axis * s[60] - ca.DM(_GVEC)])

    prop = seg.mapaccum("veh_segments", segments)
    sm, rows = ca.MX.sym("s", _NS), ca.MX.sym("rows", _NROW, segments)
    pm, qm = ca.MX.sym("p", 3), ca.MX.sym("q", 4)
    s_all, acc = prop(sm, rows)
    s_end = s_all[:, segments - 1]
    s_post, nis = correct(s_end, pm, qm)
    frame = ca.Function("veh_frame", [sm, rows, pm, qm], [s_end, acc, s_post, nis])
    predict = ca.Function("veh_predict", [sm, rows], [s_end, acc, acc_of(s_end)])
    return frame, predict


@functools.lru_cache(maxsize=8)
def vehicle_functions(
    vehicle: VehicleConfig, cfg: EstimatorConfig
) -> tuple[ca.Function, ca.Function]:
    """:func:`vehicle_functions_symbolic`, compiled (cached on disk, see ``pole_ekf``)."""
    (frame, predict), _ = _CACHE.by_label(
        ["veh_frame", "veh_predict"],
        lambda: vehicle_functions_symbolic(vehicle, cfg),
        cfg.jit,
        repr((vehicle, cfg)),
    )
    return frame, predict
