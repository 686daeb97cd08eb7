"""The MAVLink link to one vehicle (pymavlink backend), shaped like a MAVSDK core.

One :class:`MavlinkLink` owns the transport (``udpin:``, ``udpout:``, ``tcp:`` or a
serial device), our HEARTBEAT as an onboard computer, the vehicle's heartbeat
watch, commands with COMMAND_ACK, retries and timeouts, setpoint streaming and
ODOMETRY forwarding. The state machine and controllers call it; they never touch
sockets. Frame conversions go through :mod:`planner.frames` only; thrust through
``VehicleConfig.accel_to_thrust``.

Clocks. The link keeps time on one base, :meth:`MavlinkLink.now`: ``time.monotonic``
in real time, sim seconds in lockstep (the latest SYSTEM_TIME tick marker, see
HELPERS.md "Lockstep protocol"). In lockstep the link queues every marker in
arrival order and stops decoding after a marker that the clock has not taken
yet, so the state the loop sees at tick k is exactly what the SITL sent up to
marker k; :meth:`MavlinkLink.wait_tick` (used by ``clock.LockstepClock``) hands
the markers out one by one. Exactly one SET_ATTITUDE_TARGET goes out per marker;
telemetry is stamped with its tick's time; anything else sent after the tick's
setpoint (commands, ODOMETRY, our heartbeat at 1 Hz of sim time) is held until the
next marker, so the SITL sees the same traffic in the same ticks on every run, and
goes out in one datagram with that tick's first message (normally its setpoint).

Blocking commands (:meth:`arm`, :meth:`set_offboard`, ...) keep the setpoint stream
alive while they wait, as MAVSDK's offboard plugin does: in real time the last
setpoint is re-sent at ``setpoint_rate_hz``; in lockstep it is sent for every tick
that passes during the wait, and the command timeout runs in sim time, so a lost
or delayed ACK neither stalls the SITL nor makes a run depend on the wall clock.
Non-blocking use: :meth:`send_command` returns a :class:`PendingCommand` that
:meth:`poll` completes.
"""

from __future__ import annotations

import collections
import errno
import logging
import math
import os
import select
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from pymavlink.dialects.v20 import common as mavlink2

import spinwait
from flightstack import mavcodec
from flightstack.errors import FlightstackError
from flightstack.telemetry import (
    LANDED_STATES,
    MAV_RESULTS,
    CommandResult,
    LinkStats,
    Setpoint,
    Telemetry,
    TelemetryAttitude,
    TelemetryAttitudeQuaternion,
    TelemetryCommandAck,
    TelemetryExtendedSysState,
    TelemetryHeartbeat,
    TelemetryLocalPositionNed,
    TelemetryStatusText,
    TelemetrySysStatus,
    TelemetrySystemTime,
    VehicleLinkState,
    px4_custom_mode,
    px4_mode_name,
)
from mavwire import SIGNING_EPOCH, is_signing_key
from planner import frames
from planner.config import VehicleConfig, param
from planner.errors import ConfigError
from planner.models import G

log = logging.getLogger(__name__)

MAV_AUTOPILOT_PX4 = 12
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_DO_SET_MODE = 176
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
#: SET_ATTITUDE_TARGET type_mask: ignore the attitude, use body rates + thrust.
TYPE_MASK_RATES_THRUST = 128
#: Bytes of frames sent in one datagram at most (one Ethernet MTU, as the SITL's).
MAX_DATAGRAM = 1400


#: The payload fields, in wire order, that the per-tick message handlers unpack
#: (``MavlinkLink._on_attitude`` ...); a test pins them to pymavlink's layouts.
WIRE_FIELDS: dict[str, tuple[str, ...]] = {
    "SYSTEM_TIME": ("time_unix_usec", "time_boot_ms"),
    "ATTITUDE": ("time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"),
    "ATTITUDE_QUATERNION": (
        "time_boot_ms",
        "q1",
        "q2",
        "q3",
        "q4",
        "rollspeed",
        "pitchspeed",
        "yawspeed",
        "repr_offset_q",
    ),
    "LOCAL_POSITION_NED": ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz"),
}


class LinkError(FlightstackError):
    """The link cannot do its job (no vehicle, port in use, lockstep stalled)."""


@dataclass(frozen=True)
class LinkConfig:
    """``[link]`` of ``experiment.toml``: MAVLink link rates, timeouts and our identity."""

    setpoint_rate_hz: float = param(
        100.0,
        unit="Hz",
        lo=10.0,
        hi=500.0,
        doc="SET_ATTITUDE_TARGET rate; equals the SITL's clock.tick_hz in lockstep",
    )
    odometry_rate_hz: float = param(
        50.0,
        unit="Hz",
        lo=1.0,
        hi=200.0,
        doc="ODOMETRY (mocap pose to the vehicle) rate",
        source="PX4 external vision: 30-50 Hz",
    )
    heartbeat_timeout_s: float = param(
        1.0, unit="s", lo=0.1, hi=10.0, doc="vehicle heartbeat silence that counts as link loss"
    )
    command_timeout_s: float = param(
        0.5, unit="s", lo=0.01, hi=10.0, doc="wait for COMMAND_ACK before a retry"
    )
    command_retries: int = param(
        3, unit="-", lo=0, hi=20, doc="re-sends of a COMMAND_LONG without ACK (attempts = 1 + this)"
    )
    sysid: int = param(245, unit="-", lo=1, hi=255, doc="our MAVLink system id")
    compid: int = param(
        191, unit="-", lo=1, hi=255, doc="our MAVLink component id (MAV_COMP_ID_ONBOARD_COMPUTER)"
    )
    tick_timeout_s: float = param(
        5.0,
        unit="s",
        lo=0.1,
        hi=600.0,
        doc="lockstep: wall time without a SYSTEM_TIME tick marker before the link gives up",
    )
    signing_key: str = param(
        "",
        unit="-",
        doc="MAVLink 2 signing secret, 64 hex digits (the vehicle's, e.g. the SITL's "
        "[mavlink] signing_key); empty: unsigned. Signed, every frame we send is signed "
        "and every unsigned or badly signed frame we get is dropped and counted",
    )
    lockstep_spin_s: float = param(
        0.002,
        unit="s",
        lo=0.0,
        hi=0.1,
        doc="lockstep: wall time the link polls for the next marker before it sleeps "
        "(a process woken from sleep runs its next tick 2-3x slower on a VM); "
        "only with 2 or more CPUs; 0 = always sleep",
        source="bench/README.md: lockstep demo",
    )

    def validate(self) -> None:
        key = self.signing_key
        if key and not is_signing_key(key):
            raise ConfigError(
                f"signing_key must be 64 hex digits (32 bytes), got {len(key)} characters"
            )


# --------------------------------------------------------------------------- transports


class _Transport:
    """Non-blocking byte transport. ``datagram``: each recv is one whole packet."""

    datagram = True
    url = ""
    ready = True

    def fileno(self) -> int:
        raise NotImplementedError

    def recv(self) -> tuple[bytes, Any] | None:
        raise NotImplementedError

    def send(self, data: bytes) -> bool:
        raise NotImplementedError

    def accept_peer(self, addr: Any) -> None:
        """The sender ``addr`` spoke valid MAVLink as our vehicle: reply to it."""

    def close(self) -> None:
        raise NotImplementedError


def _split_host_port(rest: str, url: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or int(port) > 65535:
        raise LinkError(f"bad connection URL {url!r}: expected HOST:PORT")
    return host or "0.0.0.0", int(port)


class _Udp(_Transport):
    def __init__(self, url: str, host: str, port: int, listen: bool) -> None:
        self.url = url
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # Deep buffer: lockstep must never lose a tick marker while the loop computes.
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self._peer: tuple[str, int] | None = None
        try:
            if listen:
                self._sock.bind((host, port))
            else:
                self._peer = (socket.gethostbyname(host), port)
                self._sock.bind(("0.0.0.0" if host not in ("127.0.0.1", "localhost") else host, 0))
        except OSError as exc:
            self._sock.close()
            raise LinkError(f"cannot open {url}: {exc.strerror or exc}") from None
        self._fixed_peer = not listen
        self._sock.setblocking(False)
        # recv() receives into this buffer and copies out each datagram: recvfrom(65535)
        # allocates 64 KiB per call (and per empty socket), ~40 % of its cost here
        self._view = memoryview(bytearray(65535))

    @property
    def local_address(self) -> tuple[str, int]:
        return self._sock.getsockname()

    def fileno(self) -> int:
        return self._sock.fileno()

    def recv(self) -> tuple[bytes, Any] | None:
        view = self._view
        try:
            n, addr = self._sock.recvfrom_into(view)
        except (BlockingIOError, InterruptedError):
            return None
        except ConnectionRefusedError:  # ICMP from an earlier send to a closed port
            return b"", None
        return bytes(view[:n]), addr

    @property
    def ready(self) -> bool:
        return self._peer is not None

    def accept_peer(self, addr: Any) -> None:
        if not self._fixed_peer and addr is not None:
            self._peer = addr

    def send(self, data: bytes) -> bool:
        if self._peer is None:
            return False
        try:
            self._sock.sendto(data, self._peer)
            return True
        except OSError:
            return False

    def close(self) -> None:
        self._sock.close()


class _Tcp(_Transport):
    datagram = False

    def __init__(self, url: str, host: str, port: int) -> None:
        self.url = url
        try:
            self._sock = socket.create_connection((host, port), timeout=5.0)
        except OSError as exc:
            raise LinkError(f"cannot connect to {url}: {exc.strerror or exc}") from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock.setblocking(False)

    def fileno(self) -> int:
        return self._sock.fileno()

    def recv(self) -> tuple[bytes, Any] | None:
        try:
            data = self._sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError:
            return None
        return (data, None) if data else None

    def send(self, data: bytes) -> bool:
        try:
            self._sock.sendall(data)
            return True
        except OSError:
            return False

    def close(self) -> None:
        self._sock.close()


class _Serial(_Transport):
    datagram = False

    def __init__(self, url: str, device: str, baud: int) -> None:
        import termios
        import tty

        self.url = url
        speed = getattr(termios, f"B{baud}", None)
        if speed is None:
            raise LinkError(f"bad connection URL {url!r}: unsupported baud rate {baud}")
        try:
            self._fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise LinkError(f"cannot open {url}: {exc.strerror or exc}") from None
        tty.setraw(self._fd)
        attrs = termios.tcgetattr(self._fd)
        attrs[4] = attrs[5] = speed
        termios.tcsetattr(self._fd, termios.TCSANOW, attrs)

    def fileno(self) -> int:
        return self._fd

    def recv(self) -> tuple[bytes, Any] | None:
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return None
        except OSError:
            return None
        return (data, None) if data else None

    def send(self, data: bytes) -> bool:
        try:
            os.write(self._fd, data)
            return True
        except OSError as exc:
            if exc.errno != errno.EAGAIN:
                log.warning("serial write failed: %s", exc)
            return False

    def close(self) -> None:
        os.close(self._fd)


def open_transport(url: str) -> _Transport:
    """Open ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT`` or ``DEVICE[:BAUD]``."""
    if url.startswith("udpin:"):
        return _Udp(url, *_split_host_port(url[6:], url), listen=True)
    if url.startswith("udpout:"):
        return _Udp(url, *_split_host_port(url[7:], url), listen=False)
    if url.startswith("udp:"):  # MAVProxy/mavutil convention: udp: listens
        return _Udp(url, *_split_host_port(url[4:], url), listen=True)
    if url.startswith("tcp:"):
        return _Tcp(url, *_split_host_port(url[4:], url))
    device = url[7:] if url.startswith("serial:") else url
    if device.startswith("/dev/") or device.upper().startswith("COM"):
        path, sep, baud = device.rpartition(":")
        if sep and baud.isdigit():
            return _Serial(url, path, int(baud))
        return _Serial(url, device, 57600)
    raise LinkError(
        f"bad connection URL {url!r}: use udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT "
        "or a serial device /dev/ttyX[:BAUD]"
    )


# --------------------------------------------------------------------------- commands


@dataclass
class PendingCommand:
    """A COMMAND_LONG in flight; :meth:`MavlinkLink.poll` retries and completes it."""

    command: int
    name: str
    params: tuple[float, ...]
    started: float
    deadline: float
    attempts: int = 1
    result: CommandResult | None = None
    future: Any = None  # a backend's own call in flight (MAVSDK plugins) instead of retries

    @property
    def done(self) -> bool:
        return self.result is not None


def _mode_action(mode: str) -> tuple[str, int, tuple[float, ...]]:
    """MAV_CMD_DO_SET_MODE to PX4 ``mode``: param1 custom-mode flag, param2 main, param3 sub."""
    main, sub = px4_custom_mode(mode)
    return f"set_mode {mode}", MAV_CMD_DO_SET_MODE, (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)


class _Sink:
    """Write target for pymavlink's MAVLink object (we send packed bytes ourselves)."""

    def write(self, data: bytes) -> None:  # pragma: no cover - never used
        raise RuntimeError("MAVLink.send is not used; the link packs and sends itself")


# --------------------------------------------------------------------------- the link


class MavlinkLink:
    """MAVLink link to one PX4-style vehicle (pymavlink backend).

    ``link_cfg.setpoint_rate_hz`` is the loop rate the caller drives; in lockstep the
    SITL's tick rate rules and must be equal.
    """

    backend = "pymavlink"

    def __init__(
        self,
        url: str = "udpin:127.0.0.1:14540",
        vehicle: VehicleConfig | None = None,
        target_system: int = 1,
        link_cfg: LinkConfig | None = None,
        target_component: int = 1,
    ) -> None:
        self.url = url
        self.vehicle = vehicle or VehicleConfig()
        self.cfg = link_cfg or LinkConfig()
        self.target_system = target_system
        self.target_component = target_component
        self.state = VehicleLinkState()
        self.stats = LinkStats()
        self._mav = mavlink2.MAVLink(
            _Sink(), srcSystem=self.cfg.sysid, srcComponent=self.cfg.compid
        )
        self._mav.robust_parsing = True
        self._signed = bool(self.cfg.signing_key)
        if self._signed:
            # pymavlink signs what it packs and drops (as BAD_DATA) what is unsigned or
            # badly signed; the hand-made codec (mavcodec) knows no signatures
            sg = self._mav.signing
            sg.secret_key = bytes.fromhex(self.cfg.signing_key)
            sg.sign_outgoing = True
            sg.link_id = 1
            sg.timestamp = int((time.time() - SIGNING_EPOCH) * 1e5)
        # A backend that sends message objects its own way (MAVSDK) overrides _send_now
        # and gets pymavlink messages; ours sends the per-tick ones hand-packed (mavcodec).
        self._hand_packed = type(self)._send_now is MavlinkLink._send_now and not self._signed
        self._transport = self._open(url)
        self._coalesce = self._hand_packed and self._transport.datagram
        self._boot = time.monotonic()
        self._lockstep = False
        self._sim_time = 0.0
        # Tick markers (time_boot_ms) not yet taken by the clock; queued from the start,
        # so markers that arrive before the LockstepClock exists are not lost.
        self._ticks: collections.deque[int] = collections.deque(maxlen=100_000)
        self._tick_ms: int | None = None  # the marker the loop is answering now
        self._tick_step_ms: int | None = None  # the spacing of the last two markers
        self._tick_answered = True
        self._decoded: collections.deque[tuple[Any, Any]] = collections.deque()  # (msg, addr)
        self._pending: list[Telemetry] = []  # applied, not yet returned by poll()
        # Lockstep: records and state times waiting for their tick's marker time.
        self._unstamped: list[Telemetry] = []
        self._unstamped_state: set[str] = set()
        self._commands: list[PendingCommand] = []
        self._outbox: list[Any] = []  # lockstep: held until the next marker (see _send)
        self._due: list[Any] = []  # the marker came: out with the tick's next message
        self._last_seq: dict[tuple[int, int], tuple[int, bytes]] = {}
        self._last_hb_sent_sim = -math.inf
        self._last_hb_sent_wall = -math.inf
        self._last_odom_time = -math.inf
        self._last_setpoint: tuple[list[float], float] | None = None
        self._last_setpoint_wall = -math.inf
        self._closed = False
        # Lockstep waits: one piece of background work run while polling (a run-log
        # message); see _wait_readable.
        self.idle_work: Callable[[], object] | None = None
        self._peer_seen: Any = None  # the last sender handed to accept_peer
        # What _apply does with each message type (others are counted only).
        self._handlers: dict[str, Callable[..., Telemetry | None]] = {
            "SYSTEM_TIME": self._on_system_time,
            "HEARTBEAT": self._on_heartbeat,
            "ATTITUDE": self._on_attitude,
            "ATTITUDE_QUATERNION": self._on_attitude_quaternion,
            "LOCAL_POSITION_NED": self._on_local_position_ned,
            "EXTENDED_SYS_STATE": self._on_extended_sys_state,
            "SYS_STATUS": self._on_sys_status,
            "COMMAND_ACK": self._on_command_ack,
            "STATUSTEXT": self._on_statustext,
            "PARAM_VALUE": self._on_param_value,
            "TIMESYNC": self._on_timesync,
        }
        #: parameters the vehicle sent (PARAM_VALUE), by name
        self.params: dict[str, float | int] = {}
        self._timesync_sent: dict[int, float] = {}  # our ts1 (ns) -> monotonic send time
        self.round_trips: list[float] = []  # TIMESYNC round trips answered (s)
        self.poll_budget = spinwait.PollBudget(self.cfg.lockstep_spin_s)

    def _open(self, url: str) -> _Transport:
        return open_transport(url)

    # ------------------------------------------------------------------ time

    @property
    def lockstep(self) -> bool:
        return self._lockstep

    def enable_lockstep(self) -> None:
        """Take time from the SITL's SYSTEM_TIME tick markers (called by LockstepClock)."""
        if not self._lockstep:
            # Times taken on the wall clock so far (connect) mean "sim start" now.
            st = self.state
            for name in ("last_heartbeat_time", "attitude_time", "position_time"):
                if math.isfinite(getattr(st, name)):
                    setattr(st, name, 0.0)
            for rec in self._pending:
                rec.t = 0.0
        self._lockstep = True

    def fileno(self) -> int:
        """A descriptor that turns readable when telemetry arrives (for select)."""
        return self._transport.fileno()

    def now(self) -> float:
        """The link's clock: latest tick time (lockstep) or ``time.monotonic()``."""
        return self._sim_time if self._lockstep else time.monotonic()

    @property
    def tick_time_boot_ms(self) -> int | None:
        """The lockstep tick being answered (its ``time_boot_ms`` goes into the setpoint)."""
        return self._tick_ms

    def _time_boot_ms(self, t: float) -> int:
        if self._lockstep and self._tick_ms is not None:
            return self._tick_ms
        base = 0.0 if self._lockstep else self._boot
        return max(0, round((t - base) * 1000.0))

    @property
    def local_address(self) -> tuple[str, int] | None:
        """Bound (host, port) of a UDP transport (useful with port 0)."""
        return getattr(self._transport, "local_address", None)

    # ------------------------------------------------------------------ connect

    def connect(self, timeout_s: float = 5.0) -> None:
        """Wait for the vehicle's HEARTBEAT (autopilot PX4), then announce ourselves."""
        wall_deadline = time.monotonic() + timeout_s
        other: str | None = None
        while True:
            self._service_heartbeat(force_wall=True)
            self._pump(stop_at_marker=False)
            if self.state.connected:
                break
            for rec in self._pending:
                if isinstance(rec, TelemetryHeartbeat) and rec.sysid == self.target_system:
                    other = f"system {rec.sysid} is not PX4 (autopilot {rec.autopilot})"
            remaining = wall_deadline - time.monotonic()
            if remaining <= 0:
                why = f" ({other})" if other else ""
                if not other and self._signed and self.stats.bad_packets:
                    why = (f" ({self.stats.bad_packets} frames dropped as unsigned or badly "
                           "signed: is [link] signing_key the vehicle's?)")  # fmt: skip
                raise LinkError(f"no vehicle heartbeat on {self.url} within {timeout_s:g} s{why}")
            self._wait_readable(min(remaining, 0.1))
        self._send_heartbeat()

    # ------------------------------------------------------------------ receive

    def poll(self) -> list[Telemetry]:
        """Non-blocking: drain the transport, update :attr:`state`, return new records.

        Also services our heartbeat and pending commands. In lockstep, whatever
        follows the current tick's marker belongs to the next tick: that is decoded
        by :meth:`wait_tick`, so the state never runs ahead of the tick.
        """
        if not self._lockstep or self._tick_ms is None:
            self._pump(stop_at_marker=self._lockstep)
        self._service()
        out, self._pending = self._pending, []
        return out

    def wait_tick(
        self, timeout_s: float | None = None, meanwhile: tuple[int, Callable[[], Any]] | None = None
    ) -> int:
        """Lockstep: block until the next SYSTEM_TIME marker; return its ``time_boot_ms``.

        Markers are handed out in arrival order, each exactly once. Raises
        :class:`LinkError` after ``timeout_s`` (default ``tick_timeout_s``) wall seconds.
        ``meanwhile = (fd, work)``: ``work()`` whenever descriptor ``fd`` turns readable
        during the wait (the mocap frames sent ahead of their tick, decoded and taken
        into the estimator while the SITL steps).
        """
        timeout_s = self.cfg.tick_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        if self._due:  # a tick without a message of ours: send what was due in it
            self._send_now(None)
        while not self._ticks:
            self._pump(stop_at_marker=True)
            if self._ticks:
                break
            self._service()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise LinkError(f"no SYSTEM_TIME tick marker on {self.url} within {timeout_s:g} s")
            self._wait_readable(min(remaining, 0.05), meanwhile)
        return self._take_tick()

    def next_tick_time(self) -> float | None:
        """Lockstep: the time of the next tick marker (the last one plus the markers'
        spacing), None before two markers have come."""
        if self._tick_ms is None or self._tick_step_ms is None:
            return None
        return (self._tick_ms + self._tick_step_ms) / 1000.0

    def _take_tick(self) -> int:
        ms = self._ticks.popleft()
        if not self._tick_answered:
            self.stats.ticks_unanswered += 1
        if self._tick_ms is not None:
            self._tick_step_ms = ms - self._tick_ms
        self._tick_ms = ms
        self._tick_answered = False
        self._sim_time = ms / 1000.0
        self.stats.ticks += 1
        outbox, self._outbox = self._outbox, []
        if self._coalesce:
            # Out with this tick's first message (normally its setpoint), in one
            # datagram as PX4 batches its messages: the SITL wakes once per tick, not
            # twice. The same frames, in the same order, in the same tick.
            self._due += outbox
        else:
            for msg in outbox:
                self._send_now(msg)
        return ms

    def _wait_readable(
        self, timeout_s: float, meanwhile: tuple[int, Callable[[], Any]] | None = None
    ) -> None:
        """Until the transport is readable or ``timeout_s``; ``meanwhile``: see wait_tick."""
        if self._decoded:
            return
        try:
            fds = [self._transport.fileno()]
            if meanwhile is not None:
                fds.append(meanwhile[0])
            budget = self.poll_budget
            spin = budget.spin_s if self._lockstep else 0.0
            if spin > 0.0:
                # Poll, then sleep: the SITL answers in well under a millisecond, and
                # a vCPU that slept comes back with cold caches (the tick that follows
                # took 2-3x as long). The wait does the run log's encoding meanwhile.
                spin = min(spin, timeout_s)
                t0 = time.monotonic()
                ready = spinwait.poll(fds, t0 + spin, self.idle_work)
                budget.record(bool(ready), time.monotonic() - t0)
                timeout_s -= spin
            else:
                if self._lockstep:
                    budget.waited()
                ready = []
            if not ready:
                ready = select.select(fds, [], [], max(0.0, timeout_s))[0]
        except (OSError, ValueError):
            time.sleep(max(0.0, timeout_s))
            return
        if meanwhile is not None and meanwhile[0] in ready:
            meanwhile[1]()

    def _read_transport(self) -> bool:
        """Decode one datagram/chunk into ``_decoded``; False when nothing is waiting."""
        got = self._transport.recv()
        if got is None:
            return False
        data, addr = got
        if not data:
            return True
        if self._transport.datagram and self._mav.buf_len() == 0 and not self._signed:
            fast = mavcodec.decode_datagram(data)
            if fast is not None:
                self._decoded.extend([(m, addr) for m in fast])
                return True
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # pymavlink raises assorted errors on hostile bytes
            msgs = []
            self.stats.bad_packets += 1
            self._reset_parser()
        if self._transport.datagram and self._mav.buf_len() > 0:
            # A datagram is a whole packet: leftovers are a truncated frame.
            self.stats.bad_packets += 1
            self._reset_parser()
        for m in msgs:
            self._decoded.append((m, addr))
        return True

    def _reset_parser(self) -> None:
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
        self._mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _pump(self, stop_at_marker: bool) -> None:
        decoded, ticks, apply = self._decoded, self._ticks, self._apply
        while True:
            if stop_at_marker and ticks:
                return
            if not decoded and not self._read_transport():
                return
            while decoded:
                msg, addr = decoded.popleft()
                try:
                    apply(msg, addr)
                except Exception as exc:  # a hostile value must not kill the loop
                    self.stats.invalid_values += 1
                    log.debug("dropped %s: %s", msg.get_type(), exc)
                if stop_at_marker and ticks:
                    return

    def _apply(self, msg: Any, addr: Any) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.stats.bad_packets += 1
            return
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if sysid != self.target_system:
            self.stats.foreign_messages += 1
            return
        if addr is not None and addr != self._peer_seen:  # once per sender, not per message
            self._transport.accept_peer(addr)
            self._peer_seen = addr
        seq = msg.get_seq()
        if not self._count_seq(sysid, compid, seq, msg):
            return  # a duplicated datagram (same seq, same bytes): applied once
        received = self.stats.received  # LinkStats.count_received, inlined
        received[mtype] = received.get(mtype, 0) + 1
        handler = self._handlers.get(mtype)
        if handler is None:
            return  # counted, not applied (ODOMETRY, GLOBAL_POSITION_INT, ...)
        t = self._sim_time if self._lockstep else time.monotonic()  # self.now(), inlined
        rec = handler(msg, t, sysid, compid, seq)
        if rec is not None:
            self._pending.append(rec)
            if self._lockstep and mtype != "SYSTEM_TIME":
                self._unstamped.append(rec)

    # Message handlers: (msg, t, sysid, compid, seq) -> the record to return (restamped
    # in lockstep), or None (a non-PX4 HEARTBEAT's record goes to _pending as it is).
    # The per-tick ones (SYSTEM_TIME, ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED)
    # unpack the payload in wire order (WIRE_FIELDS; one struct.unpack for a
    # hand-decoded message, see mavcodec.wire_values); the others read fields by name.

    def _on_system_time(self, msg: Any, t: float, sysid: int, compid: int, seq: int) -> Telemetry:
        usec, ms = mavcodec.wire_values(msg)
        ms = int(ms)
        if self._lockstep:
            self._restamp(ms / 1000.0)
            t = ms / 1000.0
        rec = TelemetrySystemTime(t, sysid, compid, seq, ms, int(usec))
        st = self.state
        st.time_boot_s = max(st.time_boot_s, ms / 1000.0)
        self._ticks.append(ms)
        return rec

    def _on_heartbeat(
        self, msg: Any, t: float, sysid: int, compid: int, seq: int
    ) -> Telemetry | None:
        if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
            return None  # another component of the system (camera, companion)
        armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        mode = (
            px4_mode_name(msg.custom_mode)
            if msg.base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            else "UNKNOWN"
        )
        rec = TelemetryHeartbeat(
            t, sysid, compid, seq, msg.type, msg.autopilot, msg.base_mode,
            msg.custom_mode, msg.system_status, armed, mode,
        )  # fmt: skip
        if msg.autopilot != MAV_AUTOPILOT_PX4:
            self._pending.append(rec)  # returned by poll(); not our vehicle's state
            return None
        st = self.state
        st.connected, st.sysid, st.armed, st.flight_mode = True, sysid, armed, mode
        st.custom_mode, st.system_status = msg.custom_mode, msg.system_status
        st.last_heartbeat_time = t
        self._unstamped_state.add("last_heartbeat_time")
        return rec

    def _on_attitude(
        self, msg: Any, t: float, sysid: int, compid: int, seq: int
    ) -> Telemetry | None:
        ms, roll, pitch, yaw, p, q, r = mavcodec.wire_values(msg)
        rates = (float(p), float(q), float(r))
        angles = (roll, pitch, yaw)
        if not all(map(math.isfinite, rates + angles)):
            self.stats.invalid_values += 1
            return None
        rec = TelemetryAttitude(t, sysid, compid, seq, ms, *angles, *rates)
        st = self.state
        st.rates_frd = rates
        if "ATTITUDE_QUATERNION" not in self.stats.received:
            q_ned = frames.rotmat_to_quat(frames.rotmat_from_euler_zyx(*angles))
            st.q_ned_frd = tuple(q_ned.tolist())
        st.attitude_time = t
        self._unstamped_state.add("attitude_time")
        st.time_boot_s = max(st.time_boot_s, ms / 1000.0)
        return rec

    def _on_attitude_quaternion(
        self, msg: Any, t: float, sysid: int, compid: int, seq: int
    ) -> Telemetry | None:
        v = mavcodec.wire_values(msg)  # time_boot_ms, q1..q4, rates, repr_offset_q[4]
        ms = v[0]
        w, x, y, z = float(v[1]), float(v[2]), float(v[3]), float(v[4])
        rates = (float(v[5]), float(v[6]), float(v[7]))
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        isfinite = math.isfinite
        if not (isfinite(rates[0]) and isfinite(rates[1]) and isfinite(rates[2])) or not (
            abs(norm - 1) <= 0.1  # NaN too
        ):
            self.stats.invalid_values += 1
            return None
        rec = TelemetryAttitudeQuaternion(t, sysid, compid, seq, ms, [w, x, y, z], *rates)
        st = self.state
        st.q_ned_frd = (w / norm, x / norm, y / norm, z / norm)
        st.rates_frd = rates
        st.attitude_time = t
        self._unstamped_state.add("attitude_time")
        st.time_boot_s = max(st.time_boot_s, ms / 1000.0)
        return rec

    def _on_local_position_ned(
        self, msg: Any, t: float, sysid: int, compid: int, seq: int
    ) -> Telemetry | None:
        v = mavcodec.wire_values(msg)  # time_boot_ms, x, y, z, vx, vy, vz
        ms = v[0]
        pv = [float(v[1]), float(v[2]), float(v[3]), float(v[4]), float(v[5]), float(v[6])]
        if not all(map(math.isfinite, pv)):
            self.stats.invalid_values += 1
            return None
        rec = TelemetryLocalPositionNed(t, sysid, compid, seq, ms, *pv)
        st = self.state
        st.position_ned = (pv[0], pv[1], pv[2])
        st.velocity_ned = (pv[3], pv[4], pv[5])
        st.position_time = t
        self._unstamped_state.add("position_time")
        st.time_boot_s = max(st.time_boot_s, ms / 1000.0)
        return rec

    def _on_extended_sys_state(
        self, msg: Any, t: float, sysid: int, compid: int, seq: int
    ) -> Telemetry:
        name = LANDED_STATES.get(msg.landed_state, f"UNKNOWN({msg.landed_state})")
        rec = TelemetryExtendedSysState(
            t, sysid, compid, seq, msg.vtol_state, msg.landed_state, name
        )
        self.state.landed_state = name
        return rec

    def _on_sys_status(self, msg: Any, t: float, sysid: int, compid: int, seq: int) -> Telemetry:
        vision = mavlink2.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        ok = bool(
            msg.onboard_control_sensors_enabled & vision
            and msg.onboard_control_sensors_health & vision
        )
        rec = TelemetrySysStatus(
            t, sysid, compid, seq, msg.onboard_control_sensors_present,
            msg.onboard_control_sensors_enabled, msg.onboard_control_sensors_health,
            msg.load, msg.voltage_battery, msg.battery_remaining, ok,
        )  # fmt: skip
        st = self.state
        st.vision_ok = ok
        st.battery_pct = msg.battery_remaining if 0 <= msg.battery_remaining <= 100 else None
        st.battery_v = msg.voltage_battery / 1000.0 if msg.voltage_battery != 0xFFFF else None
        rc = mavlink2.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        st.rc_ok = bool(
            msg.onboard_control_sensors_present & rc and msg.onboard_control_sensors_health & rc
        )
        return rec

    def _on_command_ack(self, msg: Any, t: float, sysid: int, compid: int, seq: int) -> Telemetry:
        name = MAV_RESULTS.get(msg.result, f"UNKNOWN({msg.result})")
        rec = TelemetryCommandAck(t, sysid, compid, seq, msg.command, msg.result, name)
        self._on_ack(msg.command, msg.result)
        return rec

    def _on_param_value(self, msg: Any, t: float, sysid: int, compid: int, seq: int) -> None:
        name = msg.param_id
        if not isinstance(name, str):
            name = bytes(name).decode(errors="replace")
        name = name.rstrip("\x00")
        value = float(msg.param_value)
        if msg.param_type != mavlink2.MAV_PARAM_TYPE_REAL32:
            # PX4 carries integers byte-wise in the float field (PARAM_ENCODE_BYTEWISE)
            value = struct.unpack("<i", struct.pack("<f", value))[0]
        self.params[name] = value
        return None

    def _on_timesync(self, msg: Any, t: float, sysid: int, compid: int, seq: int) -> None:
        if msg.tc1 == 0:
            # The vehicle's request (PX4 sends them): answer in the clock of our
            # ODOMETRY time_usec, so PX4 can put our vision samples on its own clock
            # (unsynchronised it stamps them on arrival).
            base = 0.0 if self._lockstep else self._boot
            now = self._sim_time if self._lockstep else time.monotonic()
            tc1 = max(1, round((now - base) * 1e9))
            self._send(mavlink2.MAVLink_timesync_message(tc1, int(msg.ts1)))
            self.stats.timesync_answered += 1
            return None
        sent = self._timesync_sent.pop(int(msg.ts1), None)
        if sent is not None:
            self.round_trips.append(time.monotonic() - sent)
        return None

    def _on_statustext(self, msg: Any, t: float, sysid: int, compid: int, seq: int) -> Telemetry:
        text = msg.text
        if not isinstance(text, str):
            text = bytes(text).decode(errors="replace")
        return TelemetryStatusText(t, sysid, compid, seq, msg.severity, text.rstrip("\x00"))

    def _restamp(self, t_marker: float) -> None:
        """Lockstep: what arrived before marker k was sent at the end of tick k, t_k."""
        for rec in self._unstamped:
            rec.t = t_marker
        for name in self._unstamped_state:
            setattr(self.state, name, t_marker)
        self._unstamped.clear()
        self._unstamped_state.clear()

    def _count_seq(self, sysid: int, compid: int, seq: int, msg: Any) -> bool:
        """Count loss from MAVLink ``seq``; False for an exact duplicate of the last frame."""
        if seq < 0:
            return True  # the backend does not see sequence numbers
        key = (sysid, compid)
        last = self._last_seq.get(key)
        raw = msg.get_msgbuf()
        if last is None:
            self._last_seq[key] = (seq, raw)
            return True
        d = (seq - last[0]) % 256
        if d == 0 and raw == last[1]:
            self.stats.seq_duplicates += 1
            return False
        if d < 128:
            if d > 1:
                self.stats.seq_lost += d - 1
            self._last_seq[key] = (seq, raw)
        else:
            self.stats.seq_reordered += 1  # keep counting from the newest
        return True

    # ------------------------------------------------------------------ heartbeat

    def heartbeat_age(self, now: float) -> float:
        """Seconds since the vehicle's last HEARTBEAT (inf before the first)."""
        return now - self.state.last_heartbeat_time

    def heartbeat_lost(self, now: float) -> bool:
        """The vehicle's heartbeat has been silent longer than ``heartbeat_timeout_s``."""
        return self.heartbeat_age(now) > self.cfg.heartbeat_timeout_s

    def _send_heartbeat(self) -> None:
        msg = mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink2.MAV_AUTOPILOT_INVALID,
            0,
            0,
            mavlink2.MAV_STATE_ACTIVE,
            3,
        )
        self._send(msg)
        self._last_hb_sent_sim = self._sim_time
        self._last_hb_sent_wall = time.monotonic()

    def _service_heartbeat(self, force_wall: bool = False) -> None:
        # Lockstep: 1 Hz of sim time only, so a run does not depend on the wall clock;
        # before the first tick (the SITL waits for us) wall time drives it.
        if self._lockstep and self._tick_ms is not None and not force_wall:
            if self._sim_time - self._last_hb_sent_sim >= 1.0:
                self._send_heartbeat()
        elif time.monotonic() - self._last_hb_sent_wall >= 1.0:
            self._send_heartbeat()

    def _service(self) -> None:
        self._service_heartbeat()
        self._service_commands()

    # ------------------------------------------------------------------ send

    def _send(self, msg: Any) -> bool:
        # Lockstep: between our setpoint for tick k and marker k+1 the SITL is already
        # stepping, so whether a message lands in tick k+1 or k+2 would depend on the
        # wall clock. Everything but the setpoint waits for the next marker instead
        # (sent while the SITL waits for that tick's setpoint: always the same tick).
        if (
            self._lockstep
            and self._tick_ms is not None
            and self._tick_answered
            and msg.get_type() != "SET_ATTITUDE_TARGET"
        ):
            self._outbox.append(msg)
            return True
        return self._send_now(msg)

    def _send_now(self, msg: Any | None) -> bool:
        """Pack and send ``msg`` (None: nothing more) after the messages due this tick."""
        if not self._transport.ready:
            return False  # udpin before the vehicle has spoken: nobody to send to
        msgs, self._due = self._due, []
        if msg is not None:
            msgs.append(msg)
        ok = True
        mav = self._mav
        batch: list[tuple[str, bytes]] = []
        size = 0  # bytes in batch
        for m in msgs:
            try:
                buf = m.pack(mav)
            except Exception as exc:
                raise LinkError(f"cannot encode {m.get_type()}: {exc}") from None
            mav.seq = (mav.seq + 1) % 256
            if batch and size + len(buf) > MAX_DATAGRAM:
                self._send_batch(batch)
                batch, size = [], 0
            batch.append((m.get_type(), buf))
            size += len(buf)
        if batch:
            ok = self._send_batch(batch)
        return ok

    def _send_batch(self, batch: list[tuple[str, bytes]]) -> bool:
        data = batch[0][1] if len(batch) == 1 else b"".join([buf for _, buf in batch])
        ok = self._transport.send(data)
        if ok:
            sent = self.stats.sent  # LinkStats.count_sent, inlined
            for name, _ in batch:
                sent[name] = sent.get(name, 0) + 1
        else:
            self.stats.send_errors += len(batch)
        return ok

    def send_rates_thrust(self, t: float, omega_flu: ArrayLike, a_q: float) -> Setpoint:
        """Send SET_ATTITUDE_TARGET (type_mask 128): FLU rates -> FRD, a_q -> thrust.

        Rates are clipped to ``±omega_max`` and a_q to ``[a_q_min, a_q_max]`` of the
        vehicle config (``saturated`` says so); non-finite input is replaced by a
        level hover command and counted. In lockstep only one setpoint goes out per
        tick marker; a second one in the same tick is held (``sent = False``).
        """
        v = self.vehicle
        # Plain floats: numpy on three numbers costs more than the arithmetic (np.clip's
        # result for finite input).
        omega = np.asarray(omega_flu, dtype=float).reshape(3).tolist()
        a_req = float(a_q)
        if not (all(map(math.isfinite, omega)) and math.isfinite(a_req)):
            self.stats.setpoints_nonfinite += 1
            log.warning("non-finite setpoint %s, %s replaced by level hover", omega, a_req)
            omega_sent = [0.0, 0.0, 0.0]
            a_sent = G
            saturated = True
        else:
            lim = float(v.omega_max)
            omega_sent = [min(max(w, -lim), lim) for w in omega]
            a_sent = min(max(a_req, v.a_q_min), v.a_q_max)
            saturated = omega_sent != omega or a_sent != a_req
        self._last_setpoint = (omega_sent, a_sent)
        ms, thrust, rates_frd, sent = self._encode_setpoint(t, omega_sent, a_sent)
        # positional, in field order (by keyword the call costs twice as much): t,
        # time_boot_ms, omega, a_q, omega_sent, a_q_sent, thrust, rates_frd, saturated, sent
        return Setpoint(
            float(t), ms, omega, a_req, omega_sent, a_sent, thrust, rates_frd, saturated, sent
        )

    def _encode_setpoint(
        self, t: float, omega_flu: ArrayLike, a_q: float
    ) -> tuple[int, float, list[float], bool]:
        rates = frames.rates_flu_to_frd(omega_flu).tolist()
        thrust = float(min(1.0, max(0.0, self.vehicle.accel_to_thrust(a_q))))
        ms = self._time_boot_ms(t)
        if self._lockstep and self._tick_answered:
            self.stats.setpoints_suppressed += 1
            return ms, thrust, rates, False
        args = (
            ms & 0xFFFFFFFF,
            self.target_system,
            self.target_component,
            TYPE_MASK_RATES_THRUST,
            (1.0, 0.0, 0.0, 0.0),
        )
        if self._hand_packed:
            msg = mavcodec.pack_set_attitude_target(*args, rates, thrust)
        else:
            msg = mavlink2.MAVLink_set_attitude_target_message(
                *args[:4], list(args[4]), *rates, thrust
            )
        self._send_now(msg)  # what _send does with a setpoint: never held
        self._tick_answered = True
        self._last_setpoint_wall = time.monotonic()
        return ms, thrust, rates, True

    def _keepalive(self, done: Callable[[], bool]) -> None:
        """Keep the stream alive during a blocking wait (re-send the last setpoint).

        Lockstep: answer the current tick if the loop has not, then take and answer
        further ticks only while the wait goes on, so a command acknowledged before
        the next marker leaves that marker to the clock.
        """
        if self._last_setpoint is None:
            return
        if self._lockstep:
            while not done():
                if self._tick_answered:
                    if not self._ticks:
                        return
                    self._take_tick()
                    self._service_commands()  # retries and timeouts run in sim time
                    if done():
                        return
                self._encode_setpoint(self._sim_time, *self._last_setpoint)
                self.stats.keepalive_setpoints += 1
                self._pump(stop_at_marker=True)
        elif time.monotonic() - self._last_setpoint_wall >= 1.0 / self.cfg.setpoint_rate_hz:
            self._encode_setpoint(time.monotonic(), *self._last_setpoint)
            self.stats.keepalive_setpoints += 1

    def send_odometry(
        self, t: float, p: ArrayLike, q: ArrayLike, v: ArrayLike, quality: int = 100
    ) -> bool:
        """Forward the mocap pose as ODOMETRY at about ``odometry_rate_hz``.

        Pose in MAV_FRAME_LOCAL_FRD (our frame flipped, heading not north-aligned),
        velocity in MAV_FRAME_BODY_FRD, as PX4's external-vision docs ask. Returns
        False when skipped by the rate limit or on non-finite input.
        """
        if t - self._last_odom_time < 0.999 / self.cfg.odometry_rate_hz:
            return False
        p_frd = frames.vec_to_ned(p)
        q_frd = frames.quat_to_ned_frd(q)
        v_world_frd = frames.vec_to_ned(v)
        q_list = q_frd.tolist()
        if not all(map(math.isfinite, p_frd.tolist() + q_list)):
            self.stats.invalid_values += 1
            return False
        norm = math.sqrt(sum(c * c for c in q_list))  # np.linalg.norm: ~10 us
        if norm < 1e-6:
            self.stats.invalid_values += 1
            return False
        q_frd = q_frd / norm
        v_body = frames.quat_to_rotmat(q_frd).T @ v_world_frd
        base = 0.0 if self._lockstep else self._boot
        self._last_odom_time = t
        return self._send_odometry(
            max(0, round((t - base) * 1e6)), p_frd, q_frd, v_body, int(quality)
        )

    def _send_odometry(
        self, time_usec: int, p_frd: np.ndarray, q_frd: np.ndarray, v_body: np.ndarray, quality: int
    ) -> bool:
        if self._hand_packed:
            msg = mavcodec.pack_odometry(
                time_usec,
                mavlink2.MAV_FRAME_LOCAL_FRD,
                mavlink2.MAV_FRAME_BODY_FRD,
                p_frd.tolist(),
                q_frd.tolist(),
                v_body.tolist(),
                mavlink2.MAV_ESTIMATOR_TYPE_MOCAP,
                quality,
            )
            return self._send(msg)
        nan21 = [math.nan] * 21
        msg = mavlink2.MAVLink_odometry_message(
            time_usec,
            mavlink2.MAV_FRAME_LOCAL_FRD,
            mavlink2.MAV_FRAME_BODY_FRD,
            *map(float, p_frd),
            [float(x) for x in q_frd],
            *map(float, v_body),
            math.nan,
            math.nan,
            math.nan,
            nan21,
            nan21,
            0,
            mavlink2.MAV_ESTIMATOR_TYPE_MOCAP,
            quality,
        )
        return self._send(msg)

    # ------------------------------------------------------------------ commands

    def send_command(self, name: str, command: int, *params: float) -> PendingCommand:
        """Send a COMMAND_LONG now; :meth:`poll` retries it and completes the result."""
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        now = self.now()
        pc = PendingCommand(command, name, p, now, now + self.cfg.command_timeout_s)
        self._send_command_long(pc)
        self._commands.append(pc)
        return pc

    def _send_command_long(self, pc: PendingCommand) -> None:
        msg = mavlink2.MAVLink_command_long_message(
            self.target_system,
            self.target_component,
            pc.command,
            pc.attempts - 1,  # confirmation: 0 first, then counts re-sends
            *pc.params,
        )
        self._send(msg)

    def _on_ack(self, command: int, result: int) -> None:
        for pc in self._commands:
            if pc.command == command and not pc.done and pc.future is None:
                if result == mavlink2.MAV_RESULT_IN_PROGRESS:
                    pc.deadline = self.now() + self.cfg.command_timeout_s
                    return
                self._finish(pc, result)
                return

    def _finish(self, pc: PendingCommand, result: int, name: str | None = None) -> None:
        if name is None:
            name = "TIMEOUT" if result < 0 else MAV_RESULTS.get(result, f"UNKNOWN({result})")
        if pc.future is not None and not pc.future.done():
            pc.future.cancel()
        pc.result = CommandResult(
            pc.command, pc.name, result, name, pc.attempts, self.now() - pc.started
        )
        self._commands.remove(pc)

    def _service_commands(self) -> None:
        if not self._commands:
            return  # the usual tick: nothing in flight
        now = self.now()
        for pc in list(self._commands):
            if pc.future is not None or now < pc.deadline:
                continue
            if pc.attempts > self.cfg.command_retries:
                self.stats.command_timeouts += 1
                self._finish(pc, -1)
                continue
            pc.attempts += 1
            pc.deadline = now + self.cfg.command_timeout_s
            self.stats.command_retries += 1
            self._send_command_long(pc)

    def wait(self, pc: PendingCommand) -> CommandResult:
        """Block until ``pc`` is acknowledged or timed out, keeping setpoints streaming."""
        # A wall-clock bound too: in lockstep a dead SITL sends no ticks.
        wall_limit = time.monotonic() + (self.cfg.command_retries + 1) * (
            self.cfg.command_timeout_s + self.cfg.tick_timeout_s
        )
        self._block_until(lambda: pc.done, wall_limit)
        if not pc.done:
            self.stats.command_timeouts += 1
            self._finish(pc, -1)
        assert pc.result is not None
        return pc.result

    def _block_until(self, done: Callable[[], bool], wall_limit: float) -> None:
        """Keep the link serviced (telemetry, keepalive setpoints) until ``done()``."""
        while not done():
            # Lockstep without a setpoint to hold: markers queue up for the clock (the
            # loop answers them afterwards) and decoding goes on past them to the ACK.
            self._pump(stop_at_marker=self._lockstep and self._last_setpoint is not None)
            if done():
                return
            self._keepalive(done)
            self._service()
            if done() or time.monotonic() > wall_limit:
                return
            self._wait_readable(0.002 if not self._lockstep else 0.05)

    def command(self, name: str, command: int, *params: float) -> CommandResult:
        """Send a COMMAND_LONG and wait for its result (see :meth:`wait`)."""
        return self.wait(self.send_command(name, command, *params))

    def read_param(self, name: str, timeout_s: float = 3.0) -> float | int | None:
        """The vehicle's parameter ``name`` (PARAM_REQUEST_READ, re-sent each command
        timeout), or None if it does not answer within ``timeout_s`` (wall)."""
        self.params.pop(name, None)
        wall_limit = time.monotonic() + timeout_s
        while name not in self.params and time.monotonic() < wall_limit:
            self._send(
                mavlink2.MAVLink_param_request_read_message(
                    self.target_system, self.target_component, name.encode(), -1
                )
            )
            resend = min(wall_limit, time.monotonic() + self.cfg.command_timeout_s)
            self._block_until(lambda: name in self.params, resend)
        return self.params.get(name)

    def round_trip(self, n: int = 5, timeout_s: float = 2.0) -> list[float]:
        """Round trips (s) of ``n`` TIMESYNC requests answered within ``timeout_s`` (wall)."""
        start = len(self.round_trips)
        wall_limit = time.monotonic() + timeout_s
        for _ in range(n):
            ts1 = time.monotonic_ns()
            self._timesync_sent[ts1] = time.monotonic()
            self._send(mavlink2.MAVLink_timesync_message(0, ts1))
            done = len(self.round_trips) + 1
            # a lost request or answer costs one command timeout (a late answer still
            # counts while the others go out)
            self._block_until(
                lambda done=done: len(self.round_trips) >= done,
                min(wall_limit, time.monotonic() + self.cfg.command_timeout_s),
            )
            if time.monotonic() >= wall_limit:
                break
        self._timesync_sent.clear()
        return self.round_trips[start:]

    #: The vehicle actions: name -> (label, command, params).
    ACTIONS: dict[str, tuple[str, int, tuple[float, ...]]] = {
        "arm": ("arm", MAV_CMD_COMPONENT_ARM_DISARM, (1.0,)),
        "disarm": ("disarm", MAV_CMD_COMPONENT_ARM_DISARM, (0.0,)),
        "offboard": _mode_action("OFFBOARD"),
        "hold": _mode_action("AUTO.LOITER"),
        "land": _mode_action("AUTO.LAND"),
    }

    def request(self, action: str) -> PendingCommand:
        """Start ``action`` ("arm", "disarm", "offboard", "hold", "land") without waiting.

        :meth:`poll` retries it and fills ``result``; the loop goes on streaming.
        The blocking :meth:`arm` ... :meth:`land` are ``wait(request(...))``.
        """
        try:
            name, command, params = self.ACTIONS[action]
        except KeyError:
            raise ValueError(
                f"unknown action {action!r}: one of {', '.join(self.ACTIONS)}"
            ) from None
        return self.send_command(name, command, *params)

    def arm(self) -> CommandResult:
        return self.wait(self.request("arm"))

    def disarm(self) -> CommandResult:
        return self.wait(self.request("disarm"))

    def set_mode(self, mode: str) -> CommandResult:
        """MAV_CMD_DO_SET_MODE with PX4's (main, sub) of ``mode`` ("OFFBOARD", "AUTO.LAND")."""
        return self.command(*_mode_action(mode)[:2], *_mode_action(mode)[2])

    def set_offboard(self) -> CommandResult:
        return self.wait(self.request("offboard"))

    def hold(self) -> CommandResult:
        return self.wait(self.request("hold"))

    def land(self) -> CommandResult:
        return self.wait(self.request("land"))

    # ------------------------------------------------------------------ close

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self._due:
                self._send_now(None)
            self._transport.close()

    def __enter__(self) -> MavlinkLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
