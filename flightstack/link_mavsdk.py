"""The MAVLink link through the real MAVSDK 4.x native binding (``--backend mavsdk``).

:class:`MavsdkLink` has the interface of :class:`flightstack.link.MavlinkLink` (it
shares its decoding, state, lockstep and command bookkeeping) but MAVSDK owns the
connection: discovery, its own heartbeats and ids, and the plugins:

- real time: ``Offboard.set_attitude_rate`` (deg/s FRD + thrust) streams the
  setpoints (MAVSDK also re-sends the last one at 20 Hz), ``Offboard.start`` switches
  to OFFBOARD, ``Action.arm/disarm/hold/land`` command, ``Param`` reads
  ``MPC_THR_HOVER`` to check the vehicle config's thrust mapping;
- telemetry and lockstep: ``MavlinkDirect.subscribe_message("")`` delivers every
  incoming message, in order, as JSON fields; SYSTEM_TIME among them is the tick
  marker. In lockstep the Offboard plugin's wall-clock re-sends would break "one
  setpoint per tick", so setpoints (with the tick's ``time_boot_ms``) and commands
  (sim-time retries) go out as raw messages through ``MavlinkDirect.send_message``.
- ODOMETRY always goes through ``MavlinkDirect`` as the same message the pymavlink
  backend sends.

MAVSDK's asyncio API runs on an event loop in a background thread; this class
exposes the synchronous interface. MavlinkDirect does not report sequence numbers,
so ``stats.seq_lost`` stays 0 with this backend.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import math
import os
import select
import threading
import time
from collections.abc import Callable, Coroutine
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from flightstack.link import LinkConfig, LinkError, MavlinkLink, PendingCommand
from flightstack.telemetry import CommandResult
from planner.config import VehicleConfig

log = logging.getLogger(__name__)

MAV_CMD_NAV_LAND = 21
#: MAVSDK Action/Offboard result names -> MAV_RESULT-like codes (-1: timeout).
_MAVSDK_RESULT_CODES = {
    "TIMEOUT": -1,
    "BUSY": 1,
    "COMMAND_DENIED": 2,
    "COMMAND_DENIED_LANDED_STATE_UNKNOWN": 2,
    "COMMAND_DENIED_NOT_LANDED": 2,
    "UNSUPPORTED": 3,
}


def mavsdk_url(url: str) -> str:
    """Our connection URL in MAVSDK 4's spelling (``udpin://``, ``tcpout://``, ``serial://``)."""
    for ours, theirs in (("udpin:", "udpin://"), ("udpout:", "udpout://"), ("tcp:", "tcpout://")):
        if url.startswith(ours) and not url.startswith(ours + "//"):
            return theirs + url[len(ours) :]
    if url.startswith("serial:"):
        url = url[7:]
    if url.startswith("/dev/"):
        return "serial://" + url
    if "://" in url:
        return url
    raise LinkError(
        f"bad connection URL {url!r}: use udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT "
        "or a serial device /dev/ttyX[:BAUD]"
    )


class _Wakeup:
    """A pipe the MAVSDK callback thread writes to, so the loop can select() on it."""

    def __init__(self) -> None:
        self.r, self.w = os.pipe()
        os.set_blocking(self.r, False)
        os.set_blocking(self.w, False)

    def fileno(self) -> int:
        return self.r

    def poke(self) -> None:
        try:
            os.write(self.w, b"x")
        except BlockingIOError:
            pass  # already readable

    def clear(self) -> None:
        try:
            while os.read(self.r, 4096):
                pass
        except BlockingIOError:
            pass

    def close(self) -> None:
        os.close(self.r)
        os.close(self.w)


def _to_pymavlink(name: str, sysid: int, compid: int, fields: dict) -> Any:
    """A MavlinkDirect JSON message as a pymavlink message object (for the shared decoder)."""
    msg_id = fields.get("message_id")
    cls = mavlink2.mavlink_map.get(msg_id) if isinstance(msg_id, int) else None
    if cls is None or cls.msgname != name:
        return None
    args = []
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    for fname in cls.fieldnames:
        if fname not in fields:  # e.g. a MAVLink 2 extension the sender left out
            alen = lengths.get(fname, 0)
            args.append([0] * alen if alen else 0)
            continue
        value = fields[fname]
        if isinstance(value, float | int) and not isinstance(value, bool):
            args.append(value)
        elif isinstance(value, list | str):
            args.append(value)
        elif value is None:
            args.append(math.nan)
        else:
            return None
    msg = cls(*args)
    msg._header = mavlink2.MAVLink_header(msg_id, seq=-1, srcSystem=sysid, srcComponent=compid)
    return msg


class MavsdkLink(MavlinkLink):
    """MAVLink link through MAVSDK 4.x; same interface as :class:`MavlinkLink`."""

    backend = "mavsdk"

    def __init__(
        self,
        url: str = "udpin:127.0.0.1:14540",
        vehicle: VehicleConfig | None = None,
        target_system: int = 1,
        link_cfg: LinkConfig | None = None,
        target_component: int = 1,
    ) -> None:
        self._mavsdk_url = mavsdk_url(url)  # a bad URL fails before any thread starts
        if link_cfg is not None and link_cfg.signing_key:
            raise LinkError(
                "--backend mavsdk cannot sign (MAVSDK has no MAVLink 2 signing): "
                "[link] signing_key must be empty, or fly with --backend pymavlink"
            )
        self._inbox: collections.deque = collections.deque()
        self._wake = _Wakeup()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._thread.start()
        self._mavsdk: Any = None
        self._system: Any = None
        self._offboard: Any = None
        self._direct: Any = None
        self._plugins: dict[str, Any] = {}
        self._rx_task: Any = None
        self.vehicle_hover_thrust: float | None = None
        super().__init__(url, vehicle, target_system, link_cfg, target_component)

    def _open(self, url: str) -> Any:
        return None  # MAVSDK owns the connection

    @property
    def local_address(self) -> tuple[str, int] | None:
        return None

    # ------------------------------------------------------------------ event loop

    def _run(self, coro: Coroutine, timeout_s: float | None = None) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout_s)

    def connect(self, timeout_s: float = 5.0) -> None:
        """Start MAVSDK, wait for the autopilot and its first HEARTBEAT (PX4)."""
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        t_end = time.monotonic() + timeout_s

        async def start() -> Any:
            config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
            config.system_id = self.cfg.sysid
            config.component_id = self.cfg.compid
            self._mavsdk = Mavsdk(config)
            try:
                await self._mavsdk.add_any_connection(self._mavsdk_url)
            except Exception as exc:
                raise LinkError(f"cannot open {self.url}: {exc}") from None
            return await self._mavsdk.first_autopilot(timeout_s=max(0.1, timeout_s))

        system = self._run(start())
        if system is None:
            raise LinkError(f"no vehicle heartbeat on {self.url} within {timeout_s:g} s")
        self._system = system
        self._start_plugins()
        while not self.state.connected:
            self._pump(stop_at_marker=False)
            if time.monotonic() > t_end:
                raise LinkError(f"no vehicle heartbeat on {self.url} within {timeout_s:g} s")
            self._wait_readable(0.05)
        self._read_hover_thrust()

    def _start_plugins(self) -> None:
        from mavsdk.plugins.mavlink_direct import MavlinkDirect
        from mavsdk.plugins.offboard import Offboard

        raw = self._system._system
        # The synchronous plugins for the hot path (plain C calls, thread-safe in
        # MAVSDK's core); the asyncio ones for the blocking actions.
        self._offboard = Offboard(raw)
        self._direct = MavlinkDirect(raw)

        def on_message(m: Any, _user_data: Any = None) -> None:
            self._inbox.append(m)
            self._wake.poke()

        self._direct_sub = self._direct.subscribe_message("", on_message)

    def _read_hover_thrust(self) -> None:
        from mavsdk.asyncio.plugins.param import ParamAsync

        async def get() -> float:
            return await ParamAsync(self._system).get_param_float("MPC_THR_HOVER")

        try:
            self.vehicle_hover_thrust = float(self._run(get(), timeout_s=3.0))
        except Exception as exc:  # a vehicle without the parameter is still flyable
            why = getattr(getattr(exc, "result", None), "name", None) or type(exc).__name__
            log.warning("cannot read MPC_THR_HOVER from the vehicle (%s)", why)
            return
        ours = float(self.vehicle.hover_thrust)
        if abs(self.vehicle_hover_thrust - ours) > 0.02:
            log.warning(
                "vehicle MPC_THR_HOVER = %.3f but vehicle config gives %.3f: thrust mapping "
                "mismatch",
                self.vehicle_hover_thrust,
                ours,
            )

    # ------------------------------------------------------------------ receive

    def fileno(self) -> int:
        return self._wake.fileno()

    def _wait_readable(self, timeout_s: float, meanwhile=None) -> None:
        if self._decoded or self._inbox:
            return
        fds = [self._wake] if meanwhile is None else [self._wake, meanwhile[0]]
        ready = select.select(fds, [], [], max(0.0, timeout_s))[0]
        if meanwhile is not None and meanwhile[0] in ready:
            meanwhile[1]()

    def _read_transport(self) -> bool:
        if not self._inbox:
            self._wake.clear()
            if not self._inbox:
                return False
        m = self._inbox.popleft()
        try:
            fields = json.loads(m.fields_json)
            msg = _to_pymavlink(m.message_name, m.system_id, m.component_id, fields)
        except (ValueError, TypeError, AttributeError):
            msg = None
        if msg is None:
            self.stats.bad_packets += 1
        else:
            self._decoded.append((msg, None))
        return True

    # ------------------------------------------------------------------ send

    def _send_now(self, msg: Any) -> bool:
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        if self._direct is None:
            return False
        fields = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
        text = json.dumps(fields, default=list)
        out = MavlinkMessage(
            msg.get_type(),
            self.cfg.sysid,
            self.cfg.compid,
            self.target_system,
            self.target_component,
            text,
        )
        try:
            self._direct.send_message(out)
        except Exception as exc:
            self.stats.send_errors += 1
            log.debug("MavlinkDirect refused %s: %s", msg.get_type(), exc)
            return False
        self.stats.count_sent(msg.get_type())
        return True

    def _send_odometry(
        self, time_usec: int, p_frd: np.ndarray, q_frd: np.ndarray, v_body: np.ndarray, quality: int
    ) -> bool:
        """MAVSDK's Mocap plugin sends ODOMETRY (LOCAL_FRD pose, BODY_FRD velocity)."""
        from mavsdk.plugins.mocap import (
            AngularVelocityBody,
            Covariance,
            Mocap,
            Odometry,
            PositionBody,
            Quaternion,
            SpeedBody,
        )

        if "mocap" not in self._plugins:
            self._plugins["mocap"] = Mocap(self._system._system)
        odom = Odometry(
            time_usec=time_usec,
            frame_id=Odometry.MavFrame.LOCAL_FRD,
            position_body=PositionBody(*map(float, p_frd)),
            q=Quaternion(*map(float, q_frd)),
            speed_body=SpeedBody(*map(float, v_body)),
            angular_velocity_body=AngularVelocityBody(math.nan, math.nan, math.nan),
            pose_covariance=Covariance([math.nan]),
            velocity_covariance=Covariance([math.nan]),
            estimator_type=Odometry.MavEstimatorType.MOCAP,
            quality_percent=quality,
        )
        try:
            self._plugins["mocap"].set_odometry(odom)
        except Exception as exc:
            self.stats.send_errors += 1
            log.debug("set_odometry failed: %s", exc)
            return False
        self.stats.count_sent("ODOMETRY")
        return True

    def _send_heartbeat(self) -> None:
        # MAVSDK sends its own heartbeat as a companion computer.
        self._last_hb_sent_sim = self._sim_time
        self._last_hb_sent_wall = time.monotonic()

    def _encode_setpoint(
        self, t: float, omega_flu: np.ndarray, a_q: float
    ) -> tuple[int, float, list[float], bool]:
        if self._lockstep or self._offboard is None:
            return super()._encode_setpoint(t, omega_flu, a_q)
        from mavsdk.plugins.offboard import AttitudeRate

        from planner import frames

        rates = frames.rates_flu_to_frd(omega_flu)
        thrust = float(min(1.0, max(0.0, self.vehicle.accel_to_thrust(a_q))))
        deg = np.degrees(rates)
        try:
            self._offboard.set_attitude_rate(
                AttitudeRate(float(deg[0]), float(deg[1]), float(deg[2]), thrust)
            )
            self.stats.count_sent("SET_ATTITUDE_TARGET")
            sent = True
        except Exception as exc:
            self.stats.send_errors += 1
            log.debug("set_attitude_rate failed: %s", exc)
            sent = False
        self._last_setpoint_wall = time.monotonic()
        return self._time_boot_ms(t), thrust, rates.tolist(), sent

    # ------------------------------------------------------------------ commands

    def request(self, action: str) -> PendingCommand:
        """Real time: the MAVSDK plugin call (Action, Offboard.start) runs on the event
        loop and :meth:`poll` completes the result; lockstep: raw COMMAND_LONG with
        sim-time retries, as the pymavlink backend."""
        if self._lockstep or self._system is None:
            return super().request(action)
        calls: dict[str, Callable[[], Any]] = {
            "arm": lambda: self._action().arm(),
            "disarm": lambda: self._action().disarm(),
            "offboard": lambda: self._offboard.start(),
            "hold": lambda: self._action().hold(),
            "land": lambda: self._action().land(),
        }
        if action not in calls:
            return super().request(action)  # raises the one-line ValueError
        label, command, _ = self.ACTIONS[action]
        if action == "land":
            label, command = "land", MAV_CMD_NAV_LAND
        future = asyncio.run_coroutine_threadsafe(self._in_executor(calls[action]), self._loop)
        pc = PendingCommand(command, label, (), self.now(), math.inf, future=future)
        self._commands.append(pc)
        return pc

    def _service_commands(self) -> None:
        for pc in list(self._commands):
            if pc.future is None or not pc.future.done():
                continue
            exc = None if pc.future.cancelled() else pc.future.exception()
            if exc is None:
                self._finish(pc, 0)
                continue
            result = getattr(exc, "result", None)
            name = getattr(result, "name", type(exc).__name__)
            self._finish(pc, _MAVSDK_RESULT_CODES.get(name, 4), name)
        super()._service_commands()

    async def _in_executor(self, call: Callable[[], Any]) -> Any:
        return await asyncio.get_running_loop().run_in_executor(None, call)

    def _action(self) -> Any:
        if "action" not in self._plugins:
            from mavsdk.plugins.action import Action

            self._plugins["action"] = Action(self._system._system)
        return self._plugins["action"]

    def land(self) -> CommandResult:
        res = super().land()
        if res.result_name == "UNSUPPORTED":  # a vehicle without MAV_CMD_NAV_LAND
            return self.set_mode("AUTO.LAND")
        return res

    # ------------------------------------------------------------------ close

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._direct is not None:
            try:
                self._direct.unsubscribe_message(self._direct_sub)
            except Exception:
                log.debug("unsubscribe failed", exc_info=True)
        if self._mavsdk is not None:
            try:
                self._mavsdk.destroy()
            except Exception:
                log.debug("MAVSDK destroy failed", exc_info=True)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)
        if not self._thread.is_alive():
            self._loop.close()  # stopped: its selector and self-pipe go now, not at exit
        self._wake.close()
