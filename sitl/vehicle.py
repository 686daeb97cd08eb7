"""The MAVLink face of one vehicle: message handling, commands, parameters, telemetry.

Glue between :class:`sitl.mavlink_endpoint.MavlinkEndpoint` (bytes, hygiene, faults),
:class:`sitl.autopilot.Autopilot` (the commander) and :class:`sitl.params.ParamTable`.
What it answers, as PX4 does (../shared/DESIGN.md "Protocol facts"):

- COMMAND_LONG / COMMAND_INT with COMMAND_ACK: ARM_DISARM (400), DO_SET_MODE (176),
  NAV_LAND (21), NAV_LOITER_UNLIM (17), REQUEST_MESSAGE (512), SET_MESSAGE_INTERVAL
  (511), REQUEST_AUTOPILOT_CAPABILITIES (520); anything else MAV_RESULT_UNSUPPORTED;
- SET_MODE (acknowledged as DO_SET_MODE, like PX4), TIMESYNC, the parameter protocol;
- SET_ATTITUDE_TARGET with ``type_mask = 128`` only (FRD rates, thrust in [0, 1]);
  other masks and non-finite or absurd values are refused and counted;
- ODOMETRY / VISION_POSITION_ESTIMATE are taken as external vision, reported in
  SYS_STATUS (``MAV_SYS_STATUS_SENSOR_VISION_POSITION``) and by STATUSTEXT;
- streams (sim time, per link, changeable by SET_MESSAGE_INTERVAL): HEARTBEAT,
  ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, ODOMETRY, GLOBAL_POSITION_INT,
  SYS_STATUS, EXTENDED_SYS_STATE, HOME_POSITION.

Frame conversions only through :mod:`planner.frames`.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav

from planner import frames
from sitl.autopilot import (
    FORCE_DISARM_MAGIC,
    MAIN_AUTO,
    SUB_AUTO_LAND,
    SUB_AUTO_LOITER,
    Autopilot,
    decode_custom_mode,
)
from sitl.config import MavlinkConfig
from sitl.mavlink_endpoint import MavlinkEndpoint
from sitl.params import ParamTable

EARTH_RADIUS = 6378137.0
ATTITUDE_TARGET_RATES_THRUST = 128  # ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE only
MAX_RATE_CMD = 50.0  # rad/s; beyond this a setpoint is absurd, not aggressive

CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
)
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # "1.15.0 official", as PX4 packs it

_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)
_VISION = mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION

_SEVERITY = {
    "DEBUG": mav.MAV_SEVERITY_DEBUG,
    "INFO": mav.MAV_SEVERITY_INFO,
    "WARNING": mav.MAV_SEVERITY_WARNING,
    "ERROR": mav.MAV_SEVERITY_ERROR,
}


def _stream_rates(cfg: MavlinkConfig) -> dict[int, float]:
    """Default rate (Hz) of each streamed message id; 0 means not streamed by default."""
    return {
        mav.MAVLINK_MSG_ID_HEARTBEAT: cfg.heartbeat_hz,
        mav.MAVLINK_MSG_ID_ATTITUDE: cfg.attitude_hz,
        mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: cfg.attitude_hz,
        mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: cfg.position_hz,
        mav.MAVLINK_MSG_ID_ODOMETRY: cfg.position_hz,
        mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: cfg.global_position_hz,
        mav.MAVLINK_MSG_ID_SYS_STATUS: cfg.status_hz,
        mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: cfg.status_hz,
        mav.MAVLINK_MSG_ID_HOME_POSITION: cfg.home_hz,
        mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: 0.0,
        mav.MAVLINK_MSG_ID_SYSTEM_TIME: 0.0,
    }


class _Streams:
    """Per-link message intervals (sim time) and their next due times."""

    def __init__(self, defaults: dict[int, float]) -> None:
        self.defaults = defaults
        self.interval = {k: (1.0 / hz if hz > 0 else math.inf) for k, hz in defaults.items()}
        self.next_due = {k: 0.0 for k, iv in self.interval.items() if iv < math.inf}
        self._earliest = 0.0

    def set_interval(self, msgid: int, interval_us: float) -> bool:
        if msgid not in self.defaults or not math.isfinite(interval_us):
            return False
        if interval_us < 0:
            iv = math.inf
        elif interval_us == 0:
            hz = self.defaults[msgid]
            iv = 1.0 / hz if hz > 0 else math.inf
        else:
            iv = max(interval_us * 1e-6, 1e-3)
        self.interval[msgid] = iv
        if iv == math.inf:
            self.next_due.pop(msgid, None)
        else:
            self.next_due.setdefault(msgid, 0.0)
        self._earliest = min(self.next_due.values(), default=math.inf)
        return True

    def due(self, t: float) -> list[int]:
        if t + 1e-9 < self._earliest:  # most ticks: nothing due, no loop
            return []
        out = []
        for msgid, nxt in self.next_due.items():
            if t + 1e-9 >= nxt:
                out.append(msgid)
                iv = self.interval[msgid]
                # keep the phase; after a long pause restart instead of bursting
                nxt += iv
                self.next_due[msgid] = nxt if nxt > t else t + iv
        self._earliest = min(self.next_due.values())
        return out


class MavlinkVehicle:
    """One vehicle's MAVLink protocol over one or more links (offboard, GCS)."""

    def __init__(
        self,
        index: int,
        autopilot: Autopilot,
        params: ParamTable,
        endpoints: list[MavlinkEndpoint],
        config: MavlinkConfig,
        home_p: np.ndarray,
        *,
        unix_offset: float | None = None,
    ) -> None:
        self.index = index
        self.sysid = autopilot.sysid
        self.ap = autopilot
        self.params = params
        self.endpoints = endpoints
        self.config = config
        self.home_p = np.asarray(home_p, dtype=float)
        # SYSTEM_TIME's unix time: sim time in lockstep (None), sim + offset in real time
        self.unix_offset = unix_offset
        self._streams = {id(ep): _Streams(_stream_rates(config)) for ep in endpoints}
        self.stats: Counter[str] = Counter()
        self.new_setpoint = False
        self._motion_key: Any = None
        self._motion_cache: _Motion | None = None
        self._builders = self._make_builders()
        self._payloads = self._make_payload_builders()
        self._announced: tuple = (autopilot.mode, autopilot.armed)

    def set_system_time_rate(self, hz: float) -> None:
        """Stream SYSTEM_TIME on every link (real time; lockstep sends it as the tick marker)."""
        for ep in self.endpoints:
            self._streams[id(ep)].set_interval(mav.MAVLINK_MSG_ID_SYSTEM_TIME, 1e6 / hz)

    # ------------------------------------------------------------------ incoming

    def handle(self, ep: MavlinkEndpoint, msg: Any, t: float, truth: Any) -> None:
        """Act on one decoded message that arrived on ``ep`` at sim time ``t``."""
        if not ep.target_ok(msg):
            return
        name = msg.get_type()
        handler = getattr(self, "_on_" + name, None)
        if handler is None:
            self.stats["ignored"] += 1
            return
        handler(ep, msg, t, truth)

    def _on_HEARTBEAT(self, ep, msg, t, truth) -> None:
        self.stats["client_heartbeats"] += 1

    def _on_SET_ATTITUDE_TARGET(self, ep, msg, t, truth) -> None:
        if msg.type_mask != ATTITUDE_TARGET_RATES_THRUST:
            self.stats["setpoint_refused_mask"] += 1
            self.ap.setpoints_refused += 1
            return
        rates = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
        thrust = msg.thrust
        # NaN and inf fail every comparison: these are also the finiteness checks
        if not (
            abs(rates[0]) <= MAX_RATE_CMD
            and abs(rates[1]) <= MAX_RATE_CMD
            and abs(rates[2]) <= MAX_RATE_CMD
            and -1e-3 <= thrust <= 1.0 + 1e-3
        ):
            self.stats["setpoint_refused_value"] += 1
            self.ap.setpoints_refused += 1
            return
        self.ap.on_setpoint(t, rates, min(max(thrust, 0.0), 1.0))
        self.stats["setpoints"] += 1
        self.new_setpoint = True

    def _on_COMMAND_LONG(self, ep, msg, t, truth) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(ep, msg, msg.command, p, t, truth)

    def _on_COMMAND_INT(self, ep, msg, t, truth) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        self._command(ep, msg, msg.command, p, t, truth)

    def _on_SET_MODE(self, ep, msg, t, truth) -> None:
        main, sub = decode_custom_mode(msg.custom_mode)
        result = self.ap.request_mode(t, main, sub, truth)
        self._ack(ep, msg, mav.MAV_CMD_DO_SET_MODE, result, t)

    def _on_PARAM_REQUEST_LIST(self, ep, msg, t, truth) -> None:
        for i in range(len(self.params)):
            self._send_param(ep, self.params.by_index(i), t)

    def _on_PARAM_REQUEST_READ(self, ep, msg, t, truth) -> None:
        if msg.param_index >= 0:
            p = self.params.by_index(msg.param_index)
        else:
            p = self.params.get(_param_name(msg.param_id))
        if p is None:
            self.stats["param_unknown"] += 1
            return
        self._send_param(ep, p, t)

    def _on_PARAM_SET(self, ep, msg, t, truth) -> None:
        name = _param_name(msg.param_id)
        p = self.params.set(name, msg.param_value, msg.param_type)
        if p is None:
            self.stats["param_set_refused"] += 1
            p = self.params.get(name)
            if p is None:
                return
        # PX4 answers a refused set with the unchanged value, so the sender sees it
        self._send_param(ep, p, t)

    def _on_TIMESYNC(self, ep, msg, t, truth) -> None:
        if msg.tc1 == 0:
            ep.send(mav.MAVLink_timesync_message(tc1=self._now_ns(t), ts1=msg.ts1), t)

    def _on_ODOMETRY(self, ep, msg, t, truth) -> None:
        if all(math.isfinite(v) for v in (msg.x, msg.y, msg.z)):
            self.ap.on_vision(t, "ODOMETRY")
        else:
            self.stats["vision_invalid"] += 1

    def _on_VISION_POSITION_ESTIMATE(self, ep, msg, t, truth) -> None:
        if all(math.isfinite(v) for v in (msg.x, msg.y, msg.z)):
            self.ap.on_vision(t, "VISION_POSITION_ESTIMATE")
        else:
            self.stats["vision_invalid"] += 1

    # ------------------------------------------------------------------ commands

    def _command(self, ep, msg, cmd: int, p: tuple, t: float, truth) -> None:
        self.stats["commands"] += 1
        on_ground = bool(getattr(truth, "on_ground", False))
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                result = mav.MAV_RESULT_DENIED
            else:
                force = math.isfinite(p[1]) and int(p[1]) == FORCE_DISARM_MAGIC
                result = self.ap.request_arm(t, p[0] == 1.0, force, on_ground)
        elif cmd == mav.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(p[0]) and int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                result = mav.MAV_RESULT_UNSUPPORTED  # only PX4 custom modes are understood
            elif not (math.isfinite(p[1]) and math.isfinite(p[2])):
                result = mav.MAV_RESULT_DENIED
            else:
                result = self.ap.request_mode(t, int(p[1]), int(p[2]), truth)
        elif cmd == mav.MAV_CMD_NAV_LAND:
            result = self.ap.request_mode(t, MAIN_AUTO, SUB_AUTO_LAND, truth)
        elif cmd == mav.MAV_CMD_NAV_LOITER_UNLIM:
            result = self.ap.request_mode(t, MAIN_AUTO, SUB_AUTO_LOITER, truth)
        elif cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = math.isfinite(p[0]) and self._streams[id(ep)].set_interval(int(p[0]), p[1])
            result = mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_UNSUPPORTED
        elif cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            msgid = int(p[0]) if math.isfinite(p[0]) else -1
            reply = self._build(msgid, t, truth)
            result = mav.MAV_RESULT_ACCEPTED if reply is not None else mav.MAV_RESULT_UNSUPPORTED
            self._ack(ep, msg, cmd, result, t)
            if reply is not None:
                ep.send(reply, t)
            return
        elif cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(ep, msg, cmd, mav.MAV_RESULT_ACCEPTED, t)
            ep.send(self._build(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, t, truth), t)
            return
        else:
            self.stats["commands_unsupported"] += 1
            result = mav.MAV_RESULT_UNSUPPORTED
        self._ack(ep, msg, cmd, result, t)

    def announce_state(self, t: float) -> None:
        """A HEARTBEAT at once if mode or arming changed since the last one went out."""
        state = (self.ap.mode, self.ap.armed)
        if state != self._announced:
            self.send_heartbeat(t)

    def _ack(self, ep, msg, cmd: int, result: int, t: float) -> None:
        # the new state first: a client that sees the ACK has the heartbeat that shows it
        self.announce_state(t)
        ack = mav.MAVLink_command_ack_message(
            command=cmd,
            result=result,
            progress=0,
            result_param2=0,
            target_system=msg.get_srcSystem(),
            target_component=msg.get_srcComponent(),
        )
        ep.send(ack, t)

    def _send_param(self, ep, p, t: float) -> None:
        ep.send(
            mav.MAVLink_param_value_message(
                param_id=p.name.encode(),
                param_value=self.params.wire_value(p),
                param_type=p.ptype,
                param_count=len(self.params),
                param_index=self.params.index(p.name),
            ),
            t,
        )

    # ------------------------------------------------------------------ outgoing

    def send_statustext(self, text: str, level: str, t: float) -> None:
        msg = mav.MAVLink_statustext_message(
            severity=_SEVERITY.get(level, mav.MAV_SEVERITY_INFO), text=text[:50].encode()
        )
        for ep in self.endpoints:
            ep.send(msg, t)

    def send_telemetry(self, t: float, truth: Any) -> None:
        """Every stream message due at ``t`` on every link (faults apply)."""
        for ep in self.endpoints:
            for msgid in self._streams[id(ep)].due(t):
                raw = None if ep.signing else self._payloads.get(msgid)
                if raw is not None:  # the high-rate streams: payload bytes, no message object
                    ep.send_payload(msgid, raw[0], raw[1](t, truth), t)
                    continue
                msg = self._build(msgid, t, truth)
                if msg is not None:
                    ep.send(msg, t)

    def send_heartbeat(self, t: float) -> None:
        self._announced = (self.ap.mode, self.ap.armed)
        for ep in self.endpoints:
            ep.send(self._heartbeat(), t)

    def send_heartbeat_now(self) -> None:
        """Past the link's random faults (while the lockstep sim waits and sim time stands
        still), but not through an injected total loss: a heartbeat in the middle of a
        ``link_loss`` would restart the client's heartbeat watchdog."""
        for ep in self.endpoints:
            if not ep.link.down.outage:
                ep.send_now(self._heartbeat())

    def tick_marker(self, t: float) -> mav.MAVLink_message:
        return mav.MAVLink_system_time_message(
            time_unix_usec=self._now_ns(t) // 1000, time_boot_ms=_ms(t)
        )

    def flush(self, t: float, marker: bool = False) -> None:
        """Put out what is due on every link; with ``marker`` the lockstep tick marker
        (SYSTEM_TIME of ``t``) last (see MavlinkEndpoint.flush)."""
        payload = None
        for ep in self.endpoints:
            if not marker:
                ep.flush(t)
            elif ep.signing:
                ep.flush(t, self.tick_marker(t))
            else:  # the payload bytes once per tick, framed per link (no message object)
                if payload is None:
                    payload = (
                        mav.MAVLINK_MSG_ID_SYSTEM_TIME,
                        _SYSTEM_TIME_CRC,
                        self._system_time(t),
                    )
                ep.flush(t, payload)

    def _system_time(self, t: float) -> bytes:
        """SYSTEM_TIME's payload, the fields in wire order as the message's own pack()."""
        return _SYSTEM_TIME.pack(self._now_ns(t) // 1000, _ms(t))

    def _now_ns(self, t: float) -> int:
        if self.unix_offset is None:
            return round(t * 1e9)
        return round((t + self.unix_offset) * 1e9)

    def _heartbeat(self) -> mav.MAVLink_message:
        return mav.MAVLink_heartbeat_message(
            type=mav.MAV_TYPE_QUADROTOR,
            autopilot=mav.MAV_AUTOPILOT_PX4,
            base_mode=self.ap.base_mode,
            custom_mode=self.ap.custom_mode,
            system_status=self.ap.system_status,
            mavlink_version=3,
        )

    def _build(self, msgid: int, t: float, truth: Any) -> mav.MAVLink_message | None:
        """The message ``msgid`` describing the vehicle now, or None if we do not make it."""
        builder = self._builders.get(msgid)
        return None if builder is None else builder(t, truth)

    def _make_builders(self) -> dict:
        M = mav
        return {
            M.MAVLINK_MSG_ID_HEARTBEAT: lambda t, truth: self._heartbeat(),  # streamed
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            M.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            M.MAVLINK_MSG_ID_SYSTEM_TIME: lambda t, truth: self.tick_marker(t),
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            M.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            M.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            M.MAVLINK_MSG_ID_ODOMETRY: self._odometry,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
        }

    def _autopilot_version(self, t: float, truth: Any) -> mav.MAVLink_message:
        return mav.MAVLink_autopilot_version_message(
            capabilities=CAPABILITIES,
            flight_sw_version=FLIGHT_SW_VERSION,
            middleware_sw_version=0,
            os_sw_version=0,
            board_version=0,
            flight_custom_version=[0] * 8,
            middleware_custom_version=[0] * 8,
            os_custom_version=[0] * 8,
            vendor_id=0,
            product_id=0,
            uid=0x5117_0000 + self.sysid,
            uid2=[0] * 18,
        )

    def _home_position(self, t: float, truth: Any) -> mav.MAVLink_message:
        lat, lon, alt = self._geodetic(self.home_p)
        x, y, z = frames.vec_to_ned(self.home_p)
        return mav.MAVLink_home_position_message(
            latitude=lat, longitude=lon, altitude=alt, x=x, y=y, z=z,
            q=[1.0, 0.0, 0.0, 0.0], approach_x=0.0, approach_y=0.0, approach_z=0.0,
            time_usec=round(t * 1e6),
        )  # fmt: skip

    def _extended_sys_state(self, t: float, truth: Any) -> mav.MAVLink_message:
        if truth.on_ground:
            landed = mav.MAV_LANDED_STATE_ON_GROUND
        elif self.ap.mode == (MAIN_AUTO, SUB_AUTO_LAND):
            landed = mav.MAV_LANDED_STATE_LANDING
        else:
            landed = mav.MAV_LANDED_STATE_IN_AIR
        return mav.MAVLink_extended_sys_state_message(
            vtol_state=mav.MAV_VTOL_STATE_UNDEFINED, landed_state=landed
        )

    def _sys_status(self, t: float, truth: Any) -> mav.MAVLink_message:
        vision_ok = self.ap.vision_ok(t)
        rc = mav.MAV_SYS_STATUS_SENSOR_RC_RECEIVER if self.ap.config.rc_receiver else 0
        present = _SENSORS | _VISION | rc
        enabled = _SENSORS | rc | (_VISION if self.ap.last_vision_t is not None else 0)
        health = _SENSORS | rc | (_VISION if vision_ok else 0)
        return mav.MAVLink_sys_status_message(
            onboard_control_sensors_present=present,
            onboard_control_sensors_enabled=enabled,
            onboard_control_sensors_health=health,
            load=100, voltage_battery=self.ap.battery_mv, current_battery=-1,
            battery_remaining=math.floor(self.ap.battery_pct),
            drop_rate_comm=0, errors_comm=0, errors_count1=0, errors_count2=0,
            errors_count3=0, errors_count4=0,
        )  # fmt: skip

    def _motion(self, truth: Any) -> _Motion:
        """The truth in MAVLink's frames, converted once per truth sample."""
        if self._motion_key is not truth:
            self._motion_key = truth
            self._motion_cache = _Motion(truth)
        return self._motion_cache

    def _make_payload_builders(self) -> dict:
        """msgid -> (crc_extra, payload maker) of the streams sent at tens of Hz: the same
        values in the same order as the message classes' own pack() (a test compares)."""
        M = mav

        def attitude(t: float, truth: Any) -> bytes:
            m = self._motion(truth)
            return _ATTITUDE.pack(_ms(t), *m.euler, *m.w_frd)

        def attitude_quaternion(t: float, truth: Any) -> bytes:
            m = self._motion(truth)
            return _ATTITUDE_QUATERNION.pack(_ms(t), *m.q_ned, *m.w_frd, *_ZERO4)

        def local_position(t: float, truth: Any) -> bytes:
            m = self._motion(truth)
            return _LOCAL_POSITION_NED.pack(_ms(t), *m.p_ned, *m.v_ned)

        def odometry(t: float, truth: Any) -> bytes:
            m = self._motion(truth)
            return (
                _ODOMETRY_HEAD.pack(round(t * 1e6), *m.p_ned, *m.q_ned, *m.v_body, *m.w_frd)
                + _ODOMETRY_TAIL
            )

        return {
            M.MAVLINK_MSG_ID_ATTITUDE: (M.MAVLink_attitude_message.crc_extra, attitude),
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: (
                M.MAVLink_attitude_quaternion_message.crc_extra,
                attitude_quaternion,
            ),
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (
                M.MAVLink_local_position_ned_message.crc_extra,
                local_position,
            ),
            M.MAVLINK_MSG_ID_SYSTEM_TIME: (_SYSTEM_TIME_CRC, lambda t, truth: self._system_time(t)),
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: (
                M.MAVLink_global_position_int_message.crc_extra,
                lambda t, truth: _GLOBAL_POSITION_INT.pack(*self._global_position_fields(t, truth)),
            ),
        } | (
            {M.MAVLINK_MSG_ID_ODOMETRY: (M.MAVLink_odometry_message.crc_extra, odometry)}
            if _ODOMETRY_SPLIT
            else {}
        )

    def _attitude(self, t: float, truth: Any) -> mav.MAVLink_message:
        m = self._motion(truth)
        return mav.MAVLink_attitude_message(_ms(t), *m.euler, *m.w_frd)

    def _attitude_quaternion(self, t: float, truth: Any) -> mav.MAVLink_message:
        m = self._motion(truth)
        return mav.MAVLink_attitude_quaternion_message(_ms(t), *m.q_ned, *m.w_frd, _ZERO4)

    def _local_position(self, t: float, truth: Any) -> mav.MAVLink_message:
        m = self._motion(truth)
        return mav.MAVLink_local_position_ned_message(_ms(t), *m.p_ned, *m.v_ned)

    def _odometry(self, t: float, truth: Any) -> mav.MAVLink_message:
        M, m = mav, self._motion(truth)
        return M.MAVLink_odometry_message(
            round(t * 1e6), M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD, *m.p_ned, m.q_ned,
            *m.v_body, *m.w_frd, _COV_UNKNOWN, _COV_UNKNOWN, 0, M.MAV_ESTIMATOR_TYPE_VISION, 100,
        )  # fmt: skip

    def _global_position(self, t: float, truth: Any) -> mav.MAVLink_message:
        return mav.MAVLink_global_position_int_message(*self._global_position_fields(t, truth))

    def _global_position_fields(self, t: float, truth: Any) -> tuple[int, ...]:
        """GLOBAL_POSITION_INT's fields in declaration (= wire) order."""
        m = self._motion(truth)
        lat, lon, alt = self._geodetic(truth.p)
        rel = round(float(truth.p[2] - self.home_p[2]) * 1000)
        hdg = round(math.degrees(m.euler[2]) % 360.0 * 100) % 36000
        vx, vy, vz = (int(min(max(round(c * 100), -32768), 32767)) for c in m.v_ned)
        return _ms(t), lat, lon, alt, rel, vx, vy, vz, hdg

    def _geodetic(self, p) -> tuple[int, int, int]:
        """Flat-earth lat, lon (1e-7 deg) and AMSL altitude (mm) of a point of our frame."""
        n, e, d = frames.vec_to_ned(p)
        lat0 = math.radians(self.config.home_lat_deg)
        lat = self.config.home_lat_deg + math.degrees(n / EARTH_RADIUS)
        lon = self.config.home_lon_deg + math.degrees(e / (EARTH_RADIUS * math.cos(lat0)))
        alt = self.config.home_alt_m - d
        return round(lat * 1e7), round(lon * 1e7), round(alt * 1000)


_ZERO4 = [0.0, 0.0, 0.0, 0.0]
# payload layouts (MAVLink wire order) of the payload builders: pymavlink's own structs
_ATTITUDE = mav.MAVLink_attitude_message.unpacker
_ATTITUDE_QUATERNION = mav.MAVLink_attitude_quaternion_message.unpacker
_LOCAL_POSITION_NED = mav.MAVLink_local_position_ned_message.unpacker
_SYSTEM_TIME = mav.MAVLink_system_time_message.unpacker
_GLOBAL_POSITION_INT = mav.MAVLink_global_position_int_message.unpacker
_SYSTEM_TIME_CRC = mav.MAVLink_system_time_message.crc_extra
_COV_UNKNOWN = [math.nan] + [0.0] * 20  # MAVLink: NaN first element = covariance unknown
# ODOMETRY's payload in two parts of pymavlink's layout (a test checks the split): the
# per-sample fields, and the constant rest (covariances unknown, frames, estimator type,
# quality), packed once; another pymavlink's layout: the message object instead
_ODOMETRY_SPLIT = mav.MAVLink_odometry_message.unpacker.format == "<Qfff4fffffff21f21fBBBBb"
_ODOMETRY_HEAD = struct.Struct("<Q13f")  # time_usec; x, y, z; q; vx, vy, vz; body rates
_ODOMETRY_TAIL = struct.pack(
    "<21f21fBBBBb", *_COV_UNKNOWN, *_COV_UNKNOWN, mav.MAV_FRAME_LOCAL_NED,
    mav.MAV_FRAME_BODY_FRD, 0, mav.MAV_ESTIMATOR_TYPE_VISION, 100,
)  # fmt: skip


class _Motion:
    """One truth sample in NED / FRD (planner.frames), as floats; each part made when
    first used (the telemetry of a tick needs some of them)."""

    def __init__(self, truth: Any) -> None:
        self._truth = truth
        w, *xyz = _floats(truth.q)
        self.q_ned = [w, *frames.flip_yz(xyz)]  # frames.quat_to_ned_frd
        self.w_frd = frames.flip_yz(_floats(truth.omega))
        self.p_ned = frames.flip_yz(_floats(truth.p))
        self.v_ned = frames.flip_yz(_floats(truth.v))
        self._euler: tuple[float, float, float] | None = None

    @property
    def euler(self) -> tuple[float, float, float]:
        if self._euler is None:
            self._euler = frames.euler_zyx_from_quat(self.q_ned)
        return self._euler

    @property
    def v_body(self) -> tuple[float, float, float]:
        """Velocity in the FRD body frame."""
        return frames.vec_to_body(self.q_ned, self.v_ned)


def _floats(v) -> list[float]:
    return v.tolist() if type(v) is np.ndarray else [float(c) for c in v]


def _ms(t: float) -> int:
    return round(t * 1000)


def _param_name(raw: bytes | str) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.rstrip("\x00")
