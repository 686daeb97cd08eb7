"""The estimator the offboard loop uses: vehicle filter + pole EKF + release detection.

Per mocap frame (:meth:`PoleVehicleEstimator.update_mocap`), at its capture time:
the vehicle filter is predicted through the buffered commands and corrected with
the vehicle body; the pole EKF of the current mode is predicted (attached: by
(47)-(48) driven by the vehicle's acceleration over the same interval) and
updated with the pole body. :meth:`~PoleVehicleEstimator.estimate` carries both
forward to ``now`` (latency compensation, see ``vehicle.py``). With ``[estimator]
jit`` the common frame and estimate are one compiled call each (``frame_step.py``);
the Python below keeps every decision and computes the same numbers otherwise.

Contact vs free flight, from the measurements and the known inputs only:

- *Force trigger*: the normal force (63) (3D) that the attached estimate and the
  vehicle's thrust imply drops below ``release_force``: the pole cannot be
  pulled, so it leaves now. The mode switches to ``free`` at once, the free
  state handed over continuously by ``attached_to_free`` (26), (27), (29), (43)
  with its covariance mapped through that function's Jacobian. For
  ``release_window`` s the attached filter keeps running as the competing
  hypothesis; both are scored on the same observable (the pole's absolute
  position and axis), and if the attached one wins by a log-likelihood ratio of
  ``release_revert_llr`` the release is undone (the pole stayed in its cup).
- *Gap fallback*: the measured lower tip p_p - L n is farther than
  ``release_gap`` from the vehicle for ``release_gap_frames`` frames (pole
  knocked off, thrust far off): free flight, no way back.

Caught: a free pole whose measured lower end, once well clear of our vehicle's cup
(twice ``release_gap``), is back within ``release_gap`` of it for
``release_gap_frames`` frames is on our vehicle again (attached, from the deflection
it is seen at): the catcher's side of a catch.

Ground: a free pole whose lowest point reaches the ground (``land_margin``) is
at rest there: v = Omega = 0 and p, n a slow random walk; for ``rest_settle`` s
a new pose seen in two rejected frames in a row (the SITL lays a landed pole
flat) restarts it where it lies, without counting as a reset. The first pole
frame decides the mode: attached if its lower tip sits on the vehicle
(``release_gap``), else free (e.g. the pole lying on the ground at start).

Gating: each filter rejects a frame whose NIS exceeds the ``gate_probability``
chi-square quantile; ``reset_after`` consecutive rejections restart that filter
from the measurement, and a reset raises :attr:`~PoleVehicleEstimator.diverged`
for ``divergence_hold`` s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightstack.estimation.config import EstimatorConfig
from flightstack.estimation.frame_step import ESTIMATE_SEGMENTS, FRAME_SEGMENTS, frame_calls
from flightstack.estimation.pole_ekf import (
    FREE_STEPS,
    AttachedPoleEKF,
    CompiledInnovation,
    FreePoleEKF,
    PoleEstimate,
    _Fast,
    axis_of,
    pole_functions,
)
from flightstack.estimation.prediction import PolePrediction, predict_pole
from flightstack.estimation.vehicle import _NROW, InputHistory, VehicleEstimate, VehicleFilter
from planner.config import PoleConfig, VehicleConfig

ATTACHED = "attached"
FREE = "free"


@dataclass(frozen=True)
class Divergence:
    """Whether the estimate can be trusted; truthy when it cannot."""

    diverged: bool
    reason: str = ""

    def __bool__(self) -> bool:
        return self.diverged


@dataclass(frozen=True)
class EstimatorEvent:
    """Something the run log's ``/events`` should show (release, revert, reset)."""

    t: float
    level: str  # "INFO" | "WARNING"
    message: str


class PoleVehicleEstimator:
    """Vehicle and pole estimates from mocap frames, latency compensated to ``now``.

    Usage (the offboard loop, every tick)::

        est = PoleVehicleEstimator(vehicle_cfg, pole_cfg, est_cfg)
        for frame in mocap.poll():
            est.update_mocap(frame)
        est.set_angular_rate(t_tel, omega_flu)     # from telemetry, when it arrives
        vehicle, pole = est.estimate(now)
        ... compute the setpoint ...
        est.set_inputs(now, a_q, omega_flu)        # what was commanded
    """

    def __init__(self, vehicle: VehicleConfig, pole: PoleConfig, cfg: EstimatorConfig):
        self.vehicle_cfg = vehicle
        self.pole_cfg = pole
        self.cfg = cfg
        self.inputs = InputHistory()
        self.vehicle = VehicleFilter(vehicle, cfg, self.inputs)
        self.attached = AttachedPoleEKF(pole, cfg)
        self.free = FreePoleEKF(pole, cfg)
        self._handover = _Fast(pole_functions(pole, cfg.jit).handover)
        # One compiled call per frame and per estimate in the common cases (frame_step.py).
        self._fused = frame_calls(vehicle, pole, cfg) if cfg.jit else None
        # the segment rows of a frame and of an estimate, before the call that fits is chosen
        self._frame_rows = np.zeros(_NROW * FRAME_SEGMENTS)
        self._estimate_rows = np.zeros(_NROW * ESTIMATE_SEGMENTS)
        self.mode: str | None = None  # None until the first pole frame
        self.t_frame: float | None = None
        self.t_pole: float | None = None  # newest accepted pole measurement
        self.release_time: float | None = None
        self._validating = False
        self._llr = 0.0
        self._gap_count = 0
        self._left_cup = False  # the free pole has been clear of our cup since it left it
        self._catch_count = 0  # frames in a row with the free pole's lower end in our cup
        self.last_gap = math.nan
        self.last_normal_force = math.nan
        self.pole_resets = 0
        self._last_reset_t: float | None = None
        self.frames = 0
        self._frame_dt = 0.005  # latest frame interval (mocap period)
        self._rest_time = -math.inf  # when the free pole came to rest on the ground
        self._now = -math.inf  # latest estimate() time
        self.frames_out_of_order = 0
        self.frames_without_pole = 0
        self._prediction: PolePrediction | None = None
        self._prediction_from: tuple | None = None  # (t, s_p, tip height) not yet computed
        self._prediction_t: float | None = None
        self.tip_height: float | None = None  # None: the rule of cfg.tip_height_offset
        self._tip_at_release: float | None = None
        self._events: list[EstimatorEvent] = []

    # ------------------------------------------------------------------ inputs

    def set_inputs(self, t: float, a_q: float, omega_flu) -> None:
        """The setpoint commanded at ``t``: mass-normalised thrust and FLU body rates."""
        self.inputs.set_inputs(t, a_q, omega_flu)

    def release_inputs(self, t: float) -> None:
        """From ``t`` the vehicle flies its own mode: the commands no longer act on it."""
        self.inputs.release(t)

    def set_angular_rate(self, t: float, omega_flu) -> None:
        """The vehicle's measured body rate (telemetry), FLU, at time ``t``."""
        self.inputs.set_rate(t, omega_flu)

    def pop_events(self) -> list[EstimatorEvent]:
        """Events since the last call (for ``/events``)."""
        out, self._events = self._events, []
        return out

    def _event(self, t: float, level: str, message: str) -> None:
        self._events.append(EstimatorEvent(t, level, message))

    # ------------------------------------------------------------------ frames

    def update_mocap(self, frame) -> None:
        """Process one mocap frame (``flightstack.mocap.MocapFrame``) at its capture time."""
        t = float(frame.t_capture)
        t_frame = self.t_frame
        if t_frame is not None:
            if t <= t_frame:
                self.frames_out_of_order += 1
                return
            self._frame_dt = min(t - t_frame, 0.05)
        self.frames += 1
        bodies, cfg = frame.bodies, self.cfg
        vb = bodies.get(cfg.vehicle_body)
        pb = bodies.get(cfg.pole_body)
        v_ok = vb is not None and vb.tracking_valid
        p_ok = pb is not None and pb.tracking_valid
        if v_ok and p_ok and self.vehicle.t is not None and self._fused_frame(t, vb, pb):
            return
        if not self.vehicle.initialised:
            if not v_ok:
                return
            self.vehicle.reset(t, np.asarray(vb.p, dtype=float), np.asarray(vb.q, dtype=float))
            self.t_frame = t
            segments: list = []
            v_accepted = True
        else:
            self.t_frame = t
            if v_ok:
                segments, v_accepted = self.vehicle.frame(
                    t, np.asarray(vb.p, dtype=float), np.asarray(vb.q, dtype=float)
                )
            else:
                segments, v_accepted = self.vehicle.advance(t), False
        if not p_ok:
            self.frames_without_pole += 1
            self._predict_pole(segments, t)
            return
        p_meas = np.asarray(pb.p, dtype=float)
        n_meas = axis_of(pb.q)
        if v_accepted:
            p_q, P_q = np.asarray(vb.p, dtype=float), self.cfg.noise_pos**2 * np.eye(3)
        else:
            p_q, P_q = self.vehicle.x_prior[0:3], self.vehicle.P_prior[0:3, 0:3]
        if self.mode is None:
            self._first_pole_frame(t, p_meas, n_meas, p_q)
            return
        if self.mode == ATTACHED:
            self._attached_frame(t, segments, p_meas, n_meas, p_q, P_q)
        else:
            self._free_frame(t, segments, p_meas, n_meas, p_q, P_q)

    def _fused_frame(self, t: float, vb, pb) -> bool:
        """The common frame (both bodies seen, attached or free without the release
        test, at most one free step) in one compiled call (``frame_step.py``), the
        same numbers as the per-filter path; False, with nothing changed, if not."""
        mode = self.mode
        if self._fused is None or mode is None or self._validating:
            return False
        rows = self._frame_rows
        k = self.vehicle.rows_into(rows, t)
        if k is None:
            return False
        if mode == ATTACHED:
            f = self.attached
            call = self._fused["attached"][k]
            s_in, rows_in, pv_in, qv_in, x_in, P_in, pp_in, qp_in = call.inputs
        else:
            f = self.free
            rest = t - f.t
            if rest > self.cfg.max_step:
                return False
            call = self._fused["rest" if f.resting else "free"][k]
            s_in, rows_in, pv_in, qv_in, x_in, P_in, h_in, pp_in, qp_in = call.inputs
            h_in[0] = rest if rest > 1e-9 else 0.0
        # the inputs written into the call's buffer in place (see PackedCall)
        p_v, q_v = np.asarray(vb.p, dtype=float), np.asarray(vb.q, dtype=float)
        p_meas = np.asarray(pb.p, dtype=float)
        rows_in[:] = rows[: len(rows_in)]
        s_in[:] = self.vehicle.packed_state()
        pv_in[:] = p_v
        qv_in[:] = q_v
        x_in[:] = f.ekf.x
        P_in[:] = f.ekf.P.ravel("F")
        pp_in[:] = p_meas
        qp_in[:] = pb.q
        call.run()
        out = call.outputs()
        s_prior, s_next, acc, n_meas, x, P, nis_v, nis = out[0:8]
        self.t_frame = t
        veh = self.vehicle
        v_accepted = veh.take_frame(t, s_prior, s_next, nis_v, p_v, q_v)
        p_q = p_v if v_accepted else veh.x_prior[0:3]
        # (segments and the vehicle's covariance only matter to the per-filter path)
        if mode == FREE:
            inn = CompiledInnovation(nis, 5, x, P.reshape((12, 12), order="F"), out[8], True)
            self._free_frame(t, None, p_meas, n_meas, p_q, None, fused=inn)
        elif veh.last_reset_t == t:  # the pole's update needs the reset vehicle
            P_q = veh.P_prior[0:3, 0:3]
            segments = veh.segments_of(rows, acc)
            self._attached_frame(t, segments, p_meas, n_meas, p_q, P_q)
        else:
            inn = CompiledInnovation(nis, 5, x, P.reshape((4, 4), order="F"), gated=True)
            self._attached_frame(t, None, p_meas, n_meas, p_q, None, (inn, out[8], out[9]))
        return True

    def _first_pole_frame(self, t, p_meas, n_meas, p_q) -> None:
        """Attached if the lower tip sits on the vehicle, else (after
        ``release_gap_frames`` such frames in a row: not one outlier) free or at rest."""
        self.t_pole = t
        gap = float(np.linalg.norm(p_meas - self.pole_cfg.L * n_meas - p_q))
        if gap <= self.cfg.release_gap:
            self.mode = ATTACHED
            self.attached.reset(t, (p_meas - p_q)[0:2], self.cfg.noise_pos * 2)
            return
        self._gap_count += 1
        if self._gap_count < self.cfg.release_gap_frames:
            return
        self._gap_count = 0
        self.mode = FREE
        self.free.reset(t, p_meas, n_meas)
        self._check_resting(t)

    def _check_resting(self, t: float) -> None:
        if self.free.resting:
            return
        x = self.free.x
        z_low = float(x[2] - self.pole_cfg.L * abs(x[8]))
        z_next = z_low + min(float(x[5]), 0.0) * self._frame_dt  # where it is at the next frame
        if z_next <= self.cfg.ground + self.cfg.land_margin:
            self.free.set_resting(2 * self._frame_dt)
            self._rest_time = t
            self._event(t, "INFO", f"pole at rest on the ground (lowest point {z_low:.3f} m)")

    def _predict_pole(self, segments, t: float) -> None:
        if self.mode == ATTACHED or self._validating:
            self.attached.predict(segments, t)
        if self.mode == FREE:
            self.free.predict(t)

    def _attached_update(self, p_meas, n_meas, p_q, P_q) -> bool:
        R_d = self.cfg.noise_pos**2 * np.eye(3) + P_q
        return self.attached.apply(self.attached.innovation(p_meas - p_q, n_meas, R_d))

    def _attached_frame(self, t, segments, p_meas, n_meas, p_q, P_q, fused=None) -> None:
        """``fused``: the compiled frame's (innovation, gap, F_N / m_p)."""
        att, cfg = self.attached, self.cfg
        if fused is None:
            att.predict(segments, t)
            accepted = self._attached_update(p_meas, n_meas, p_q, P_q)
        else:
            inn, gap, force = fused
            att.t = t
            accepted = att.apply(inn)
        if accepted:
            self.t_pole = t
        if att.consecutive_rejections >= cfg.reset_after:
            self._reset_pole(t, "attached", p_meas, n_meas, p_q)
            fused = None  # the force of the new state
        if fused is None:
            gap = float(np.linalg.norm(p_meas - self.pole_cfg.L * n_meas - p_q))
            R, a_q = self.vehicle.thrust_now()
            force = att.normal_force(R, a_q)
        self.last_gap, self.last_normal_force = gap, force
        self._gap_count = self._gap_count + 1 if gap > cfg.release_gap else 0
        if self._gap_count >= cfg.release_gap_frames:
            self._release(t, validate=False)
            self.free.reset(t, p_meas, n_meas)
            self._event(t, "WARNING", f"pole left the vehicle (tip {self.last_gap:.3f} m away)")
        elif force < cfg.release_force:
            self._release(t, validate=True)
            self._event(
                t, "INFO", f"pole released (normal force {self.last_normal_force:.2f} m/s^2)"
            )

    def _release(self, t: float, validate: bool) -> None:
        """Hand the attached state over to the free filter, continuously (26)-(29), (43)."""
        xv, Pv = self.vehicle.kf.x, self.vehicle.kf.P
        s_p, J = self._handover(xv[0:3], xv[3:6], self.attached.x)
        P_in = np.zeros((10, 10))
        P_in[0:6, 0:6] = Pv[0:6, 0:6]
        P_in[6:10, 6:10] = self.attached.P
        self.free.start(t, s_p, J @ P_in @ J.T)
        self._tip_at_release = float(s_p[2] - self.pole_cfg.L * abs(s_p[8]))
        self.prediction = None
        self.mode = FREE
        self.release_time = t
        self._validating = validate and self.cfg.release_window > 0
        self._llr = 0.0
        self._gap_count = 0
        self._left_cup, self._catch_count = False, 0

    def _free_frame(self, t, segments, p_meas, n_meas, p_q, P_q, fused=None) -> None:
        """``fused``: the compiled frame's innovation."""
        if self._validating and t - self.release_time > self.cfg.release_window + 1e-9:
            # Frames stopped within the window: it is over, the attached hypothesis
            # is dropped unscored (not carried through the gap, where its model
            # has long lost the pole).
            self._validating = False
        if fused is None:
            self.free.predict(t)
            inn_free = self.free.innovation(p_meas, n_meas)
        else:
            inn_free = fused
            self.free.t = t
        if self._validating:
            self.attached.predict(segments, t)
            inn_att = self.attached.absolute_innovation(
                self.vehicle.x_prior[0:3], self.vehicle.P_prior[0:3, 0:3], p_meas, n_meas
            )
            att_ok = self._attached_update(p_meas, n_meas, p_q, P_q)
        if self.free.apply(inn_free):
            self.t_pole = t
        elif (
            self.free.resting
            and t - self._rest_time <= self.cfg.rest_settle
            and self.free.consecutive_rejections >= 2  # a new pose, not one outlier
        ):
            # The landing itself (a bounce, falling flat): start again where it lies.
            self.free.reset(t, p_meas, n_meas)
            self.free.set_resting(0.0)
            self.t_pole = t
            self._event(t, "INFO", "pole settled on the ground")
        if self._validating and self._validate(t, inn_att, inn_free, att_ok):
            return
        if self.free.consecutive_rejections >= self.cfg.reset_after:
            self._reset_pole(t, "free", p_meas, n_meas, p_q)
        self._check_resting(t)
        if not self.free.resting and not self._validating:
            self._check_caught(t, p_meas, n_meas, p_q)

    def _check_caught(self, t, p_meas, n_meas, p_q) -> None:
        """Free -> attached: the measured lower end, once well clear of our cup (twice
        ``release_gap``: not the pole still leaving it), back within ``release_gap`` of
        it for ``release_gap_frames`` frames: our vehicle caught the pole."""
        L, cfg = self.pole_cfg.L, self.cfg
        up = n_meas if n_meas[2] >= 0.0 else -n_meas
        gap = float(np.linalg.norm(p_meas - L * up - p_q))
        if gap > 2.0 * cfg.release_gap:
            self._left_cup, self._catch_count = True, 0
            return
        if not self._left_cup:
            return
        self._catch_count = self._catch_count + 1 if gap <= cfg.release_gap else 0
        if self._catch_count < cfg.release_gap_frames:
            return
        self.mode = ATTACHED
        self.attached.reset(t, (p_meas - p_q)[0:2], cfg.noise_pos * 2)
        self.prediction = None
        self.t_pole = t
        self._left_cup, self._catch_count = False, 0
        self._event(t, "INFO", f"pole caught: on the vehicle again (lower end {gap:.3f} m "
                    "from the cup)")  # fmt: skip

    def _validate(self, t, inn_att, inn_free, att_ok: bool) -> bool:
        """Release test against the attached hypothesis; True if the release is undone."""
        if att_ok and not self.free.rejected:
            self._llr += inn_att.log_likelihood - inn_free.log_likelihood
        free_lost = (
            self.free.consecutive_rejections >= self.cfg.reset_after
            and self.attached.consecutive_rejections == 0
        )
        if self._llr > self.cfg.release_revert_llr or free_lost:
            self.mode = ATTACHED
            self._validating = False
            self.release_time = None
            self.prediction = None
            self._event(t, "WARNING", "release undone: the pole is still on the vehicle")
            return True
        if (
            t - self.release_time >= self.cfg.release_window
            or self.attached.consecutive_rejections >= self.cfg.reset_after
        ):
            self._validating = False  # the attached hypothesis is dropped
        return False

    def _reset_pole(self, t, which: str, p_meas, n_meas, p_q) -> None:
        if which == "attached":
            self.attached.reset(t, (p_meas - p_q)[0:2], self.cfg.noise_pos * 2)
        else:
            self.free.reset(t, p_meas, n_meas)
        self.pole_resets += 1
        self._last_reset_t = t
        self._event(
            t, "WARNING", f"pole EKF ({which}) reset after {self.cfg.reset_after} rejected frames"
        )

    # ------------------------------------------------------------------ output

    def estimate(self, now: float) -> tuple[VehicleEstimate, PoleEstimate]:
        """Vehicle and pole predicted to ``now`` (same clock as the frames' capture times)."""
        self._now = max(self._now, now)
        fused = self._fused_estimate(now)
        if fused is not None:
            return fused
        veh, segments = self.vehicle.predict_to(now)
        if self.mode is None or not veh.valid:
            return veh, PoleEstimate(
                now, ATTACHED, np.full(12, np.nan), None, np.full((4, 4), np.nan), None, False,
                valid=False,
            )  # fmt: skip
        if self.mode == ATTACHED:
            x, P = self.attached.predicted(segments)
            s_p = self._handover(veh.p, veh.v, x)[0]
            f = self.attached
            pole = PoleEstimate(now, ATTACHED, s_p, x, P, f.nis, f.rejected)
        else:
            s_p, P = self.free.predicted(max(now, self.free.t))
            f = self.free
            pole = PoleEstimate(now, FREE, s_p, None, P, f.nis, f.rejected)
            if not f.resting:
                self._update_prediction(now, s_p)
        return veh, pole

    def _fused_estimate(self, now: float) -> tuple[VehicleEstimate, PoleEstimate] | None:
        """:meth:`estimate`, vehicle and pole in one compiled call (``frame_step.py``),
        when the interval fits one call; None if not."""
        mode, veh = self.mode, self.vehicle
        if self._fused is None or mode is None or not now > veh.t:
            return None
        rows = self._estimate_rows
        k = veh.rows_into(rows, now)
        if k is None:
            return None
        if mode == ATTACHED:
            f = self.attached
            call = self._fused["attached_estimate"][k]
            s_in, rows_in, x_in, P_in = call.inputs
        else:
            f = self.free
            hs = f._steps(max(now, f.t))
            if len(hs) > FREE_STEPS:
                return None
            call = self._fused["rest_estimate" if f.resting else "free_estimate"][k]
            s_in, rows_in, x_in, P_in, h_in = call.inputs
            h_in[:] = hs + [0.0] * (FREE_STEPS - len(hs))
        # the inputs written into the call's buffer in place (see PackedCall)
        rows_in[:] = rows[: len(rows_in)]
        s_in[:] = veh.packed_state()
        x_in[:] = f.ekf.x
        P_in[:] = f.ekf.P.ravel("F")
        call.run()
        if mode == ATTACHED:
            s, _acc, acc, x, P, s_p = call.outputs()
            pole = PoleEstimate(
                now, ATTACHED, s_p, x, P.reshape((4, 4), order="F"), f.nis, f.rejected
            )
            return veh.estimate_of(now, s, acc), pole
        s, _acc, acc, s_p, P = call.outputs()
        pole = PoleEstimate(now, FREE, s_p, None, P.reshape((12, 12), order="F"), f.nis, f.rejected)
        if not f.resting:
            self._update_prediction(now, s_p)
        return veh.estimate_of(now, s, acc), pole

    def _update_prediction(self, now: float, s_p: np.ndarray) -> None:
        if (
            self._prediction_t is not None
            and now - self._prediction_t < 1.0 / self.cfg.prediction_rate - 1e-6
        ):
            return
        height = self.tip_height
        if height is None and self._tip_at_release is not None:
            height = self._tip_at_release + self.cfg.tip_height_offset
        self._prediction, self._prediction_from = None, (now, s_p.copy(), height)
        self._prediction_t = now

    @property
    def prediction(self) -> PolePrediction | None:
        """The flight predicted from the estimate at ``prediction_rate`` in free
        flight, computed when first read: ~1-2 ms that a loop which does not read
        it (the throw's) does not spend; the same result whenever it is read."""
        if self._prediction is None and self._prediction_from is not None:
            t, s_p, height = self._prediction_from
            self._prediction = predict_pole(
                t, s_p, self.pole_cfg, height, self.cfg.ground, self.cfg.prediction_horizon
            )
        return self._prediction

    @prediction.setter
    def prediction(self, value: PolePrediction | None) -> None:
        self._prediction, self._prediction_from = value, None
        self._prediction_t = None if value is None else value.t

    @property
    def diverged(self) -> Divergence:
        """For the safety monitor "estimator divergence" (see the module docstring)."""
        if self.t_frame is None or self.mode is None:
            return Divergence(False)
        now = max(self.t_frame, self._now)  # frames may have stopped coming
        for name, t_reset in (("pole", self._last_reset_t), ("vehicle", self.vehicle.last_reset_t)):
            if t_reset is not None and now - t_reset <= self.cfg.divergence_hold:
                why = ""
                if name == "vehicle":  # how far off those frames were, for the log's reader
                    lo, hi = self.vehicle.last_reset_nis
                    why = f" (NIS {lo:.1f}-{hi:.1f}, gate {self.vehicle.gate:.1f})"
                return Divergence(
                    True, f"{name} estimate reset at t = {t_reset:.3f} s after "
                    f"{self.cfg.reset_after} consecutive rejected mocap frames{why}",
                )  # fmt: skip
        if self.t_pole is not None and now - self.t_pole > self.cfg.max_extrapolation:
            return Divergence(True, f"no accepted pole frame for {now - self.t_pole:.3f} s")
        if self.mode == FREE:
            std = math.sqrt(float(np.max(np.diag(self.free.P)[0:3])))
            if std > self.cfg.max_pos_std:
                return Divergence(True, f"pole position std {std:.3f} m > {self.cfg.max_pos_std}")
        return Divergence(False)
