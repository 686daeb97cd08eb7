"""Typed records of the MAVLink link: telemetry received, setpoints and commands sent.

Every record is a :class:`runlog.Message` dataclass, so it owns its JSON schema and
can be written to the run log as is. Telemetry records keep MAVLink's own frames
and units (NED, FRD, as on the wire) plus the receive time ``t`` (the link's clock:
sim seconds in lockstep, ``time.monotonic`` seconds in real time), the sender's
ids and the MAVLink ``seq`` (for loss counting in analysis). Each telemetry class
names its run-log topic in ``TOPIC`` (``/telemetry/<MAVLink message name>``).

The converted vehicle state (our frame, FLU body) is :class:`VehicleLinkState`.
PX4's flight modes travel in HEARTBEAT ``custom_mode = main << 16 | sub << 24``
(DESIGN.md "Protocol facts"); :func:`px4_mode_name` and :func:`px4_custom_mode`
translate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from planner import frames
from runlog import Message

# --------------------------------------------------------------------------- PX4 modes

#: PX4 main modes (px4_custom_mode.h).
PX4_MAIN_MODES: dict[int, str] = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
}
#: PX4 AUTO sub modes.
PX4_AUTO_SUB_MODES: dict[int, str] = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
}


def px4_mode_name(custom_mode: int) -> str:
    """Flight mode name of a PX4 HEARTBEAT ``custom_mode`` ("OFFBOARD", "AUTO.LOITER", ...)."""
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    name = PX4_MAIN_MODES.get(main)
    if name is None:
        return f"UNKNOWN({main})"
    if main == 4:
        return f"AUTO.{PX4_AUTO_SUB_MODES.get(sub, f'UNKNOWN({sub})')}"
    return name


def px4_custom_mode(name: str) -> tuple[int, int]:
    """(main, sub) of a mode name, the inverse of :func:`px4_mode_name`."""
    if name.startswith("AUTO."):
        sub_name = name[5:]
        for sub, text in PX4_AUTO_SUB_MODES.items():
            if text == sub_name:
                return 4, sub
        raise ValueError(f"unknown PX4 AUTO sub mode {sub_name!r}")
    for main, text in PX4_MAIN_MODES.items():
        if text == name:
            return main, 0
    raise ValueError(f"unknown PX4 mode {name!r}")


LANDED_STATES: dict[int, str] = {
    0: "UNDEFINED",
    1: "ON_GROUND",
    2: "IN_AIR",
    3: "TAKEOFF",
    4: "LANDING",
}

MAV_RESULTS: dict[int, str] = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
    7: "COMMAND_LONG_ONLY",
    8: "COMMAND_INT_ONLY",
}


# --------------------------------------------------------------------------- telemetry


@dataclass
class TelemetryHeartbeat(Message):
    """HEARTBEAT of the vehicle, with the decoded PX4 mode."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.telemetry.Heartbeat"
    TOPIC: ClassVar[str] = "/telemetry/HEARTBEAT"
    t: float
    sysid: int
    compid: int
    seq: int
    type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int
    armed: bool
    flight_mode: str


@dataclass
class TelemetryAttitude(Message):
    """ATTITUDE: Euler angles of FRD body in NED (rad), FRD body rates (rad/s)."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.telemetry.Attitude"
    TOPIC: ClassVar[str] = "/telemetry/ATTITUDE"
    t: float
    sysid: int
    compid: int
    seq: int
    time_boot_ms: int
    roll: float
    pitch: float
    yaw: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float


@dataclass
class TelemetryAttitudeQuaternion(Message):
    """ATTITUDE_QUATERNION: q (w, x, y, z) of FRD body in NED, FRD body rates."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.telemetry.AttitudeQuaternion"
    TOPIC: ClassVar[str] = "/telemetry/ATTITUDE_QUATERNION"
    t: float
    sysid: int
    compid: int
    seq: int
    time_boot_ms: int
    q: list[float]
    rollspeed: float
    pitchspeed: float
    yawspeed: float


@dataclass
class TelemetryLocalPositionNed(Message):
    """LOCAL_POSITION_NED: position (m) and velocity (m/s) in NED."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.telemetry.LocalPositionNed"
    TOPIC: ClassVar[str] = "/telemetry/LOCAL_POSITION_NED"
    t: float
    sysid: int
    compid: int
    seq: int
    time_boot_ms: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float


@dataclass
class TelemetryExtendedSysState(Message):
    """EXTENDED_SYS_STATE: landed state."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.telemetry.ExtendedSysState"
    TOPIC: ClassVar[str] = "/telemetry/EXTENDED_SYS_STATE"
    t: float
    sysid: int
    compid: int
    seq: int
    vtol_state: int
    landed_state: int
    landed_state_name: str


@dataclass
class TelemetrySysStatus(Message):
    """SYS_STATUS: sensor bitmasks (vision = external ODOMETRY received), load, battery."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.telemetry.SysStatus"
    TOPIC: ClassVar[str] = "/telemetry/SYS_STATUS"
    t: float
    sysid: int
    compid: int
    seq: int
    sensors_present: int
    sensors_enabled: int
    sensors_health: int
    load: int
    voltage_battery: int
    battery_remaining: int
    vision_ok: bool


@dataclass
class TelemetrySystemTime(Message):
    """SYSTEM_TIME: in lockstep the SITL's tick marker (sim time)."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.telemetry.SystemTime"
    TOPIC: ClassVar[str] = "/telemetry/SYSTEM_TIME"
    t: float
    sysid: int
    compid: int
    seq: int
    time_boot_ms: int
    time_unix_usec: int


@dataclass
class TelemetryCommandAck(Message):
    """COMMAND_ACK: the vehicle's answer to one of our commands."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.telemetry.CommandAck"
    TOPIC: ClassVar[str] = "/telemetry/COMMAND_ACK"
    t: float
    sysid: int
    compid: int
    seq: int
    command: int
    result: int
    result_name: str


@dataclass
class TelemetryStatusText(Message):
    """STATUSTEXT: the vehicle's human-readable messages."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.telemetry.StatusText"
    TOPIC: ClassVar[str] = "/telemetry/STATUSTEXT"
    t: float
    sysid: int
    compid: int
    seq: int
    severity: int
    text: str


Telemetry = (
    TelemetryHeartbeat
    | TelemetryAttitude
    | TelemetryAttitudeQuaternion
    | TelemetryLocalPositionNed
    | TelemetryExtendedSysState
    | TelemetrySysStatus
    | TelemetrySystemTime
    | TelemetryCommandAck
    | TelemetryStatusText
)


# --------------------------------------------------------------------------- sent


@dataclass
class Setpoint(Message):
    """A body-rate + collective-thrust setpoint as sent (``/setpoint``).

    ``omega``/``a_q`` are what the controller asked for (FLU, m/s^2), ``omega_sent``/
    ``a_q_sent`` what went out after the vehicle's bounds were applied, ``thrust``
    the normalised thrust of ``a_q_sent`` by ``VehicleConfig.accel_to_thrust`` and
    ``rates_frd`` the body rates on the wire. ``phase`` is filled by the caller.
    ``sent`` is false when lockstep had no unanswered tick to send it for.
    ``thrust_scale``: the estimated k (real / configured thrust curve) the request
    was divided by before the bounds (``[control] thrust_scale``; 1 when not).
    """

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.Setpoint"
    TOPIC: ClassVar[str] = "/setpoint"
    t: float
    time_boot_ms: int
    omega: list[float]
    a_q: float
    omega_sent: list[float]
    a_q_sent: float
    thrust: float
    rates_frd: list[float]
    saturated: bool
    sent: bool = True
    phase: str = ""
    thrust_scale: float = 1.0


@dataclass
class CommandResult(Message):
    """Outcome of a COMMAND_LONG: MAV_RESULT, or ``result = -1`` / "TIMEOUT"."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.CommandResult"
    command: int
    name: str
    result: int
    result_name: str
    attempts: int
    elapsed_s: float

    @property
    def ok(self) -> bool:
        return self.result == 0

    def __str__(self) -> str:
        return f"{self.name}: {self.result_name} after {self.attempts} attempt(s)"


@dataclass
class LinkStats(Message):
    """Counters of one link (logged at the end of a run)."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.LinkStats"
    sent: dict[str, int] = field(default_factory=dict)
    received: dict[str, int] = field(default_factory=dict)
    seq_lost: int = 0
    seq_duplicates: int = 0
    seq_reordered: int = 0
    bad_packets: int = 0
    invalid_values: int = 0
    foreign_messages: int = 0
    command_retries: int = 0
    command_timeouts: int = 0
    setpoints_suppressed: int = 0
    setpoints_nonfinite: int = 0
    keepalive_setpoints: int = 0
    ticks: int = 0
    ticks_unanswered: int = 0
    send_errors: int = 0
    timesync_answered: int = 0  # the vehicle's TIMESYNC requests we answered

    def count_sent(self, name: str) -> None:
        self.sent[name] = self.sent.get(name, 0) + 1

    def count_received(self, name: str) -> None:
        self.received[name] = self.received.get(name, 0) + 1


# --------------------------------------------------------------------------- state


def _nan3() -> np.ndarray:
    return np.full(3, math.nan)


@dataclass
class VehicleLinkState:
    """What the link knows of the vehicle, in our frames (I: x fwd, y left, z up; FLU).

    Times are on the link's clock (sim s in lockstep, monotonic s in real time),
    except ``time_boot_s``, the vehicle's own latest stamp. Attitude, rates,
    position and velocity are kept as MAVLink sent them (``*_ned``, ``*_frd``) and
    converted when read (:attr:`attitude`, :attr:`omega`, :attr:`position`,
    :attr:`velocity`): the link stores them for every telemetry message, while
    the loop reads them seldom.
    """

    connected: bool = False
    sysid: int = 0
    armed: bool = False
    flight_mode: str = "UNKNOWN"
    custom_mode: int = 0
    system_status: int = 0
    last_heartbeat_time: float = -math.inf
    #: unit quaternion (w, x, y, z) of FRD body in NED; None before the first attitude
    q_ned_frd: tuple[float, float, float, float] | None = None
    rates_frd: tuple[float, float, float] | None = None
    position_ned: tuple[float, float, float] | None = None
    velocity_ned: tuple[float, float, float] | None = None
    attitude_time: float = -math.inf
    position_time: float = -math.inf
    landed_state: str = "UNDEFINED"
    #: SYS_STATUS says the vehicle's estimator gets our external vision (ODOMETRY).
    vision_ok: bool = False
    #: SYS_STATUS battery: remaining (%) and voltage (V); None: not reported (PX4 sends
    #: -1 and UINT16_MAX without a battery monitor) or no SYS_STATUS yet
    battery_pct: int | None = None
    battery_v: float | None = None
    #: SYS_STATUS: an RC receiver is there and has its transmitter (a safety pilot can
    #: switch modes and kill); None before the first SYS_STATUS
    rc_ok: bool | None = None
    time_boot_s: float = 0.0

    @property
    def attitude(self) -> np.ndarray:
        """FLU body in our frame, (w, x, y, z); identity before the first attitude."""
        if self.q_ned_frd is None:
            return np.array([1.0, 0.0, 0.0, 0.0])
        return frames.quat_from_ned_frd(self.q_ned_frd)

    @property
    def omega(self) -> np.ndarray:
        """FLU body rates (rad/s); NaN before the first attitude."""
        return _nan3() if self.rates_frd is None else frames.rates_frd_to_flu(self.rates_frd)

    @property
    def position(self) -> np.ndarray:
        """Position in our frame (m); NaN before the first LOCAL_POSITION_NED."""
        return _nan3() if self.position_ned is None else frames.vec_from_ned(self.position_ned)

    @property
    def velocity(self) -> np.ndarray:
        """Velocity in our frame (m/s); NaN before the first LOCAL_POSITION_NED."""
        return _nan3() if self.velocity_ned is None else frames.vec_from_ned(self.velocity_ned)
