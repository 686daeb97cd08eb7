"""A scripted PX4-like vehicle for the link tests: a test double, not the SITL.

Why a double: these tests pin the link's own behaviour (the exact bytes of a
setpoint, retries after a lost ACK, the order of lockstep markers) against a
vehicle whose every packet the test controls and can drop. It speaks real MAVLink 2
bytes (pymavlink) over real UDP sockets on free ports, like the SITL does; the
tests against the real SITL live in ``test_link_sitl.py``.
"""

from __future__ import annotations

import socket
import threading
import time

from pymavlink.dialects.v20 import common as mavlink2

PX4_OFFBOARD = 6 << 16
PX4_MANUAL = 1 << 16


class _Null:
    def write(self, _data: bytes) -> None:
        pass


class ScriptedVehicle:
    """Free-running (real time) or lockstep vehicle double, in a background thread.

    ``drop_acks``: how many COMMAND_ACKs to swallow before answering (a lossy link);
    ``deny``: commands answered with MAV_RESULT_DENIED; ``silent_after``: wall seconds
    after which the vehicle stops sending heartbeats (link loss).
    """

    def __init__(
        self,
        link_port: int,
        sysid: int = 1,
        lockstep: bool = False,
        ticks: int = 0,
        tick_ms: int = 10,
        drop_acks: int = 0,
        deny: tuple[int, ...] = (),
        hb_period: float = 0.1,
        autopilot: int = mavlink2.MAV_AUTOPILOT_PX4,
        burst: int = 1,
        silent_after: float | None = None,
    ) -> None:
        self.addr = ("127.0.0.1", link_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.005)
        self.mav = mavlink2.MAVLink(_Null(), srcSystem=sysid, srcComponent=1)
        self.parser = mavlink2.MAVLink(_Null())
        self.parser.robust_parsing = True
        self.lockstep, self.ticks, self.tick_ms, self.burst = lockstep, ticks, tick_ms, burst
        self.drop_acks, self.deny = drop_acks, set(deny)
        self.hb_period, self.autopilot, self.silent_after = hb_period, autopilot, silent_after
        self.armed = False
        self.hover_thrust = 0.5
        self.custom_mode = PX4_MANUAL
        self.setpoints: list[tuple[bytes, object]] = []  # (raw datagram, decoded)
        self.commands: list[object] = []
        self.command_arrivals: list[tuple[int, int]] = []  # (markers sent, setpoints got)
        self.odometry: list[object] = []
        self.timesyncs: list[object] = []  # the client's TIMESYNC messages
        self.client_heartbeats: list[object] = []
        self.markers_sent: list[int] = []
        self.acks_dropped = 0
        self._stop = threading.Event()
        self._started = time.monotonic()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> ScriptedVehicle:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.sock.close()

    # ---------------------------------------------------------------- send

    def send(self, msg) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sock.sendto(buf, self.addr)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def heartbeat(self) -> None:
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        self.send(
            mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_QUADROTOR,
                self.autopilot,
                base,
                self.custom_mode,
                mavlink2.MAV_STATE_ACTIVE,
                3,
            )
        )

    def telemetry(self, ms: int, k: int) -> None:
        """Tick k's telemetry: position x = k (NED north), a pitch rate of k rad/s."""
        self.send(mavlink2.MAVLink_attitude_quaternion_message(ms, 1, 0, 0, 0, 0.0, float(k), 0.0))
        self.send(mavlink2.MAVLink_local_position_ned_message(ms, float(k), 2.0, -3.0, 0, 0, 0))

    # ---------------------------------------------------------------- receive

    def _drain(self) -> None:
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except (TimeoutError, BlockingIOError, OSError):
                return
            for msg in self.parser.parse_buffer(data) or []:
                self._handle(msg, data)

    def _handle(self, msg, raw: bytes) -> None:
        mtype = msg.get_type()
        if mtype == "SET_ATTITUDE_TARGET":
            self.setpoints.append((raw, msg))
        elif mtype == "HEARTBEAT":
            self.client_heartbeats.append(msg)
        elif mtype == "ODOMETRY":
            self.odometry.append(msg)
        elif mtype == "TIMESYNC":
            self.timesyncs.append(msg)
        elif mtype == "PARAM_REQUEST_READ":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            if name.rstrip("\x00") == "MPC_THR_HOVER":
                self.send(
                    mavlink2.MAVLink_param_value_message(
                        b"MPC_THR_HOVER", self.hover_thrust, mavlink2.MAV_PARAM_TYPE_REAL32, 1, 0
                    )
                )
        elif mtype == "COMMAND_LONG":
            self.commands.append(msg)
            self.command_arrivals.append((len(self.markers_sent), len(self.setpoints)))
            if self.drop_acks > 0:
                self.drop_acks -= 1
                self.acks_dropped += 1
                return
            result = mavlink2.MAV_RESULT_ACCEPTED
            if msg.command in self.deny:
                result = mavlink2.MAV_RESULT_DENIED
            elif msg.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = msg.param1 == 1.0
            elif msg.command == mavlink2.MAV_CMD_DO_SET_MODE:
                self.custom_mode = int(msg.param2) << 16 | int(msg.param3) << 24
            self.send(mavlink2.MAVLink_command_ack_message(msg.command, result))
            self.heartbeat()

    # ---------------------------------------------------------------- loops

    def _run(self) -> None:
        if self.lockstep:
            self._run_lockstep()
        else:
            self._run_realtime()

    def _run_realtime(self) -> None:
        last_hb = -1e9
        k = 0
        while not self._stop.is_set():
            now = time.monotonic()
            silent = self.silent_after is not None and now - self._started > self.silent_after
            if now - last_hb >= self.hb_period and not silent:
                self.heartbeat()
                last_hb = now
            k += 1
            if not silent:
                self.telemetry(int((now - self._started) * 1000), k)
            self._drain()

    def _run_lockstep(self) -> None:
        # As the SITL: wait for the client's first message, then tick.
        while not self._stop.is_set() and not self.client_heartbeats:
            self.heartbeat()
            self._drain()
            time.sleep(0.01)
        k = 0
        while not self._stop.is_set() and k < self.ticks:
            for _ in range(self.burst):
                k += 1
                ms = k * self.tick_ms
                if k % 10 == 1:
                    self.heartbeat()
                self.telemetry(ms, k)
                self.send(mavlink2.MAVLink_system_time_message(ms * 1000, ms))
                self.markers_sent.append(ms)
            deadline = time.monotonic() + 2.0
            while (
                len(self.setpoints) < k and time.monotonic() < deadline and not self._stop.is_set()
            ):
                self._drain()
        while not self._stop.is_set():
            self._drain()
