"""A PX4-like commander for one vehicle: arming, modes, offboard, failsafe, inner position hold.

What a MAVLink client sees (PX4 conventions, ../shared/DESIGN.md "Protocol facts"):

- modes by PX4 ``custom_mode = main << 16 | sub << 24``: MANUAL and STABILIZED (idle:
  level attitude at hover thrust), ALTCTL and POSCTL (both hold position), AUTO.LOITER
  (hold), AUTO.LAND, OFFBOARD;
- OFFBOARD is accepted only while SET_ATTITUDE_TARGET streams (> 2 Hz for about
  ``offboard_min_stream_s``); in OFFBOARD the last setpoint (FRD rates, normalised
  thrust) is the command;
- ``COM_OF_LOSS_T`` seconds without a setpoint in OFFBOARD is a failsafe: the vehicle
  switches to AUTO.LOITER or AUTO.LAND (``COM_OBL_ACT``) and flies it with the internal
  position controller; a hold without external vision (ODOMETRY / VISION_POSITION_ESTIMATE,
  the position source under mocap) lands instead, as PX4 does without a position;
- a hover start holds the vehicle (and pole) still until it is armed, in OFFBOARD and
  setpoints arrive; then :attr:`held` drops and the world lets go.

All times are sim seconds. The module is pure logic: the server feeds it truth and
messages and applies what :meth:`Autopilot.update` returns to the world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav

from planner import frames
from planner.config import VehicleConfig
from planner.models import G
from sitl.config import AutopilotConfig
from sitl.params import ParamTable

MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = (
    1, 2, 3, 4, 5, 6, 7,
)  # fmt: skip
SUB_AUTO_LOITER, SUB_AUTO_LAND = 3, 6

#: (main, sub) -> name; sub 0 for the non-AUTO modes.
MODE_NAMES = {
    (MAIN_MANUAL, 0): "MANUAL",
    (MAIN_ALTCTL, 0): "ALTCTL",
    (MAIN_POSCTL, 0): "POSCTL",
    (MAIN_AUTO, SUB_AUTO_LOITER): "AUTO.LOITER",
    (MAIN_AUTO, SUB_AUTO_LAND): "AUTO.LAND",
    (MAIN_OFFBOARD, 0): "OFFBOARD",
    (MAIN_STABILIZED, 0): "STABILIZED",
}
_HOLD_LIKE = {(MAIN_ALTCTL, 0), (MAIN_POSCTL, 0), (MAIN_AUTO, SUB_AUTO_LOITER)}
_IDLE_LIKE = {(MAIN_MANUAL, 0), (MAIN_STABILIZED, 0)}
FORCE_DISARM_MAGIC = 21196  # PX4: param2 of ARM_DISARM that forces a disarm in the air


def custom_mode(main: int, sub: int) -> int:
    """PX4's ``custom_mode`` encoding of HEARTBEAT."""
    return (main << 16) | (sub << 24)


def decode_custom_mode(cm: int) -> tuple[int, int]:
    return (cm >> 16) & 0xFF, (cm >> 24) & 0xFF


@dataclass
class AutopilotEvent:
    """Something worth an ``/events`` entry and a STATUSTEXT."""

    t: float
    kind: str  # "mode", "armed", "disarmed", "failsafe", "vision", "released", "rejected"
    text: str
    level: str = "INFO"


@dataclass
class Command:
    """What the autopilot tells the world's inner loop: FLU body rates, normalised thrust."""

    rates_flu: np.ndarray
    thrust: float


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of two 3-vectors, bit for bit (the same products and differences,
    a test compares) without its ~15 us of axis handling."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _clip(x: float, lo: float, hi: float) -> float:
    """``np.clip`` of one number (NaN stays NaN), without numpy's call overhead."""
    return min(max(x, lo), hi)


def _motors_off() -> Command:
    c = Command(np.zeros(3), 0.0)
    c.rates_flu.flags.writeable = False  # shared by every caller: must stay zero
    return c


#: The command of a disarmed or landed vehicle. One shared object, so that the server,
#: which passes a command to the world only when it is a new object, does not redo it
#: every tick while the vehicle sits disarmed.
MOTORS_OFF = _motors_off()


class Autopilot:
    """One vehicle's commander and internal position controller."""

    def __init__(
        self,
        sysid: int,
        config: AutopilotConfig,
        vehicle: VehicleConfig,
        params: ParamTable,
        *,
        held: bool,
    ) -> None:
        self.sysid = sysid
        self.config = config
        self.vehicle = vehicle
        self._hover_thrust = vehicle.hover_thrust  # a frozen config: solved once, not per tick
        self.params = params
        self.armed = False
        self.mode: tuple[int, int] = (MAIN_MANUAL, 0)
        self.held = held
        self.in_failsafe = False
        self.events: list[AutopilotEvent] = []
        # setpoint stream
        self.setpoint: Command | None = None
        self.last_setpoint_t: float | None = None
        self.stream_start_t: float | None = None
        self.setpoints_received = 0
        self.setpoints_refused = 0
        self.ever_offboard_t: float | None = None
        # vision (ODOMETRY / VISION_POSITION_ESTIMATE)
        self.last_vision_t: float | None = None
        self.vision_kind = ""
        self.vision_count = 0
        self._vision_ok = False
        # internal controller
        self._target_p: np.ndarray | None = None
        self._target_yaw = 0.0
        self._z_integral = 0.0
        self._land_integral = 0.0  # AUTO.LAND: descent-rate error, m
        self._ground_since: float | None = None
        self._last_t: float | None = None
        # hover thrust estimate: real / configured thrust curve, and the command in force
        self.thrust_scale = 1.0
        self._thrust_cmd: float | None = None
        # battery: charge in % (drains with the thrust while armed)
        self.battery_pct = float(config.battery_start_pct)

    # ------------------------------------------------------------------ state, as MAVLink shows it

    @property
    def mode_name(self) -> str:
        return MODE_NAMES[self.mode]

    @property
    def custom_mode(self) -> int:
        return custom_mode(*self.mode)

    @property
    def base_mode(self) -> int:
        bm = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            bm |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        return bm

    @property
    def system_status(self) -> int:
        if self.in_failsafe:
            return mav.MAV_STATE_CRITICAL
        return mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY

    def vision_ok(self, t: float) -> bool:
        return self.last_vision_t is not None and t - self.last_vision_t <= (
            self.config.vision_timeout_s
        )

    def stream_ok(self, t: float) -> bool:
        """Setpoints are arriving (faster than 2 Hz) right now."""
        return self.last_setpoint_t is not None and t - self.last_setpoint_t <= (
            self.config.stream_max_gap_s
        )

    # ------------------------------------------------------------------ inputs

    def on_setpoint(self, t: float, rates_frd, thrust: float) -> None:
        """A valid SET_ATTITUDE_TARGET (type_mask 128), already checked for sanity."""
        if not self.stream_ok(t):
            self.stream_start_t = t
        self.last_setpoint_t = t
        self.setpoints_received += 1
        self.setpoint = Command(frames.rates_frd_to_flu(rates_frd), float(thrust))

    def on_vision(self, t: float, kind: str) -> None:
        self.last_vision_t = t
        self.vision_kind = kind
        self.vision_count += 1

    def request_arm(self, t: float, arm: bool, force: bool, on_ground: bool) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM; returns a MAV_RESULT."""
        if arm:
            if not self.armed:
                self.armed = True
                self._ground_since = None
                self._emit(t, "armed", "armed")
            return mav.MAV_RESULT_ACCEPTED
        if not self.armed:
            return mav.MAV_RESULT_ACCEPTED
        if not (on_ground or self.held or force):
            self._emit(t, "rejected", "disarm refused: vehicle in the air", "WARNING")
            return mav.MAV_RESULT_DENIED
        self._disarm(t, "disarmed" + (" (forced)" if force and not on_ground else ""))
        return mav.MAV_RESULT_ACCEPTED

    def request_mode(self, t: float, main: int, sub: int, truth: Any = None) -> int:
        """DO_SET_MODE / SET_MODE with PX4 main and sub mode; returns a MAV_RESULT."""
        if main != MAIN_AUTO:
            sub = 0
        key = (main, sub)
        if key not in MODE_NAMES:
            self._emit(t, "rejected", f"mode {main}/{sub} not supported", "WARNING")
            return mav.MAV_RESULT_UNSUPPORTED
        if key == self.mode:
            return mav.MAV_RESULT_ACCEPTED
        if main == MAIN_OFFBOARD and not self._stream_long_enough(t):
            self._emit(t, "rejected", "OFFBOARD refused: no setpoint stream", "WARNING")
            return mav.MAV_RESULT_DENIED
        self._set_mode(t, key, truth, "requested")
        return mav.MAV_RESULT_ACCEPTED

    def pilot_switch(self, t: float, main: int | None, truth: Any) -> None:
        """A safety pilot's RC mode switch (main mode ``main``; None: AUTO.LAND, the
        pilot bringing it down). It needs no stream and no client: it simply wins."""
        key = (MAIN_AUTO, SUB_AUTO_LAND) if main is None else (main, 0)
        if key not in MODE_NAMES:
            raise ValueError(f"pilot switch: PX4 main mode {main} not emulated")
        if key != self.mode:
            self.in_failsafe = False
            self._set_mode(t, key, truth, "pilot's RC switch")

    def kill(self, t: float) -> None:
        """The kill switch: motors off at once, in the air or not."""
        if self.armed:
            self._disarm(t, "disarmed by the kill switch")

    def _stream_long_enough(self, t: float) -> bool:
        if not self.stream_ok(t) or self.stream_start_t is None:
            return False
        # 50 ms grace: a client that streams "for 1 s" by count is one tick short of it
        return t - self.stream_start_t >= self.config.offboard_min_stream_s - 0.05

    # ------------------------------------------------------------------ the periodic step

    def update(self, t: float, truth: Any) -> Command:
        """Run the commander at time ``t`` with the vehicle's truth; returns the command."""
        dt = 0.0 if self._last_t is None else max(0.0, t - self._last_t)
        self._last_t = t
        self._check_vision(t)
        if self.mode == (MAIN_OFFBOARD, 0):
            loss_t = float(self.params["COM_OF_LOSS_T"])
            if self.last_setpoint_t is None or t - self.last_setpoint_t > loss_t:
                action = (MAIN_AUTO, SUB_AUTO_LOITER)
                why = ""
                if int(self.params["COM_OBL_ACT"]) == 0:
                    action = (MAIN_AUTO, SUB_AUTO_LAND)
                elif self.config.hold_needs_vision and not self.vision_ok(t):
                    action, why = (MAIN_AUTO, SUB_AUTO_LAND), " (no position: no external vision)"
                self.in_failsafe = True
                self._emit(
                    t, "failsafe",
                    f"failsafe: no offboard setpoint for {loss_t:g} s, {MODE_NAMES[action]}{why}",
                    "WARNING",
                )  # fmt: skip
                self._set_mode(t, action, truth, "failsafe")
        if self.held and self.armed and self.mode == (MAIN_OFFBOARD, 0) and self.stream_ok(t):
            self.held = False
            self._emit(t, "released", "hover start: vehicle released")
        if not self.armed:
            self._thrust_cmd = None
            return MOTORS_OFF
        self._estimate_thrust_scale(dt, truth)
        if self.mode == (MAIN_OFFBOARD, 0) and self.setpoint is not None:
            cmd = self.setpoint
        else:
            cmd = self._internal(t, dt, truth)
        self._thrust_cmd = cmd.thrust
        self._drain_battery(dt, cmd.thrust)
        return cmd

    @property
    def battery_mv(self) -> int:
        """The pack's voltage (mV): linear from 3.5 V (empty) to 4.2 V (full) per cell."""
        return round(1000 * self.config.battery_cells * (3.5 + 0.7 * self.battery_pct / 100))

    def _drain_battery(self, dt: float, thrust: float) -> None:
        hover_s = 60.0 * self.config.battery_hover_min
        use = max(thrust, 0.0) / self._hover_thrust
        self.battery_pct = max(0.0, self.battery_pct - 100.0 * use * dt / hover_s)

    def _estimate_thrust_scale(self, dt: float, truth: Any) -> None:
        """PX4's hover thrust estimate (MPC_USE_HTE), in every mode: the thrust the
        vehicle makes (the accelerometer's specific force along the body z axis) over
        what the configured curve gives for the command in force, low-passed over
        ``hte_tau_s`` while it flies. The internal controller divides by it, so a
        thrust curve that is off costs its hold and its landing nothing."""
        tau, u = self.config.hte_tau_s, self._thrust_cmd
        if tau <= 0.0 or dt <= 0.0 or u is None or self.held or truth.on_ground:
            return
        believed = float(self.vehicle.thrust_to_accel(u))
        if believed < 0.3 * G:  # idle, or nearly: the ratio says nothing
            return
        k = min(1.0, dt / tau)
        ratio = float(truth.a_q) / believed
        self.thrust_scale = _clip(self.thrust_scale + k * (ratio - self.thrust_scale), 0.5, 2.0)

    # ------------------------------------------------------------------ internal controller

    def _internal(self, t: float, dt: float, truth: Any) -> Command:
        p = np.asarray(truth.p, dtype=float)
        if self._target_p is None:
            self._capture_target(truth)
        if self.mode == (MAIN_AUTO, SUB_AUTO_LAND):
            if truth.on_ground:
                if self._ground_since is None:
                    self._ground_since = t
                if t - self._ground_since >= self.config.auto_disarm_s:
                    self._disarm(t, "landed: auto-disarm")
                return MOTORS_OFF
            self._ground_since = None
            target = np.array([self._target_p[0], self._target_p[1], p[2]])
            # PI on the descent rate: with a thrust curve that is off, P alone would
            # stop the descent (PX4 estimates its hover thrust for the same reason)
            c = self.config
            v_ref = -c.land_speed
            if c.land_ki > 0.0:
                lim = 0.5 * G / c.land_ki
                err = v_ref - float(truth.v[2])
                self._land_integral = _clip(self._land_integral + err * dt, -lim, lim)
            a_corr = c.land_ki * self._land_integral
            return self._track(truth, target, np.array([0.0, 0.0, v_ref]), 0.0, a_corr)
        if self.mode in _IDLE_LIKE:
            if truth.on_ground:
                return MOTORS_OFF
            # centred sticks: level, hover thrust (no position loop)
            a = np.array([0.0, 0.0, G])
            return self._attitude(truth, a)
        if truth.on_ground and p[2] >= self._target_p[2] - 0.05:
            self._z_integral = 0.0
        self._z_integral = float(
            _clip(self._z_integral + (self._target_p[2] - p[2]) * dt, -2.0, 2.0)
        )
        return self._track(truth, self._target_p, np.zeros(3), self._z_integral)

    def _track(
        self, truth: Any, p_ref: np.ndarray, v_ref: np.ndarray, z_int: float, a_corr: float = 0.0
    ) -> Command:
        """PD(+I on height) on position: the wanted acceleration a = p'' + g e_z
        (``a_corr``: a vertical correction of the caller's, m/s^2).

        The vehicle model p'' = R e_z a_q - g e_z (the seed's vehicle dynamics, (4) of the
        paper) makes a the thrust vector: tilt e_z of the body toward it, a_q = a . R e_z.
        """
        c = self.config
        a = c.pos_kp * (p_ref - np.asarray(truth.p)) + c.pos_kd * (v_ref - np.asarray(truth.v))
        a[2] += G + c.pos_ki * z_int + a_corr
        a[2] = max(a[2], 0.3 * G)
        lim = math.tan(c.max_tilt) * a[2]
        horiz = math.hypot(a[0], a[1])
        if horiz > lim:
            a[:2] *= lim / horiz
        return self._attitude(truth, a)

    def _attitude(self, truth: Any, a_des: np.ndarray) -> Command:
        """Tilt the thrust axis toward ``a_des`` and hold the yaw; thrust = projection."""
        R = frames.quat_to_rotmat(truth.q)
        z_b = R[:, 2]
        z_des = a_des / np.linalg.norm(a_des)
        w = self.config.att_gain * (R.T @ cross(z_b, z_des))
        _, _, yaw = frames.euler_zyx_from_rotmat(R)
        yaw_err = (self._target_yaw - yaw + math.pi) % (2 * math.pi) - math.pi
        w[2] += 0.5 * self.config.att_gain * yaw_err
        m = self.vehicle.omega_max
        w = np.array([_clip(c, -m, m) for c in w.tolist()])
        a_q = float(
            _clip(a_des @ z_b / self.thrust_scale, self.vehicle.a_q_min, self.vehicle.a_q_max)
        )
        return Command(w, float(self.vehicle.accel_to_thrust(a_q)))

    def _capture_target(self, truth: Any) -> None:
        self._target_p = np.array(truth.p, dtype=float)
        _, _, self._target_yaw = frames.euler_zyx_from_rotmat(frames.quat_to_rotmat(truth.q))
        self._z_integral = 0.0
        self._land_integral = 0.0  # AUTO.LAND: descent-rate error, m

    # ------------------------------------------------------------------ helpers

    def _set_mode(self, t: float, key: tuple[int, int], truth: Any, why: str) -> None:
        old = self.mode_name
        self.mode = key
        if key == (MAIN_OFFBOARD, 0):
            self.in_failsafe = False
            if self.ever_offboard_t is None:
                self.ever_offboard_t = t
        self._target_p = None
        self._ground_since = None
        if truth is not None:
            self._capture_target(truth)
        self._emit(t, "mode", f"mode {old} -> {self.mode_name} ({why})")

    def _disarm(self, t: float, text: str) -> None:
        self.armed = False
        self.in_failsafe = False
        self._emit(t, "disarmed", text)

    def _check_vision(self, t: float) -> None:
        ok = self.vision_ok(t)
        if ok != self._vision_ok:
            self._vision_ok = ok
            if ok:
                self._emit(t, "vision", f"external vision: receiving {self.vision_kind}")
            else:
                self._emit(t, "vision", "external vision: lost", "WARNING")

    def _emit(self, t: float, kind: str, text: str, level: str = "INFO") -> None:
        self.events.append(AutopilotEvent(t, kind, text, level))

    def drain_events(self) -> list[AutopilotEvent]:
        out, self.events = self.events, []
        return out
