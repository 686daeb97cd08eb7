"""Test harness: a real SITL server in a thread and a real pymavlink lockstep client.

Free ports everywhere: the client binds port 0 and the SITL sends to it; NatNet binds 0.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Callable, Iterator

from pymavlink import mavutil

from planner.config import PoleConfig, VehicleConfig
from sitl.config import load_sitl_config
from sitl.server import SitlServer

VEHICLE = VehicleConfig()
HOVER = VEHICLE.hover_thrust


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client(sysid: int = 245, compid: int = 191) -> mavutil.mavfile:
    """A pymavlink link listening on a free loopback port (the flightstack's side)."""
    conn = mavutil.mavlink_connection(
        "udpin:127.0.0.1:0", source_system=sysid, source_component=compid, dialect="common"
    )
    return conn


def client_port(conn: mavutil.mavfile) -> int:
    return conn.port.getsockname()[1]


@contextlib.contextmanager
def running_sitl(
    ports: list[int],
    overrides: dict | None = None,
    *,
    inject: list[dict] | None = None,
    duration: float | None = None,
    log_path=None,
    gcs_url: str | None = None,
) -> Iterator[SitlServer]:
    """A SITL for ``len(ports)`` vehicles sending to those client ports, in a thread."""
    o = {"vehicles": len(ports), "mocap": {"port": 0}}
    for k, v in (overrides or {}).items():
        o[k] = {**o[k], **v} if isinstance(v, dict) and isinstance(o.get(k), dict) else v
    cfg = load_sitl_config(None, o, inject=inject)
    srv = SitlServer(
        cfg,
        VEHICLE,
        PoleConfig(),
        mavlink_urls=[f"udpout:127.0.0.1:{p}" for p in ports],
        gcs_url=gcs_url,
        log_path=log_path,
        duration=duration,
    )
    errors: list[BaseException] = []

    def target() -> None:
        try:
            srv.run()
        except BaseException as exc:  # surfaced in the test thread
            errors.append(exc)

    th = threading.Thread(target=target, daemon=True)
    th.start()
    try:
        yield srv
    finally:
        srv.stop()
        th.join(timeout=10)
        if errors:
            raise errors[0]
        assert not th.is_alive(), "SITL thread did not stop"


def wait_for(conn, msg_type: str | list[str], cond: Callable | None = None, timeout: float = 5.0):
    """The first message of ``msg_type`` satisfying ``cond`` within ``timeout`` wall seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = conn.recv_match(type=msg_type, blocking=True, timeout=0.05)
        if m is not None and (cond is None or cond(m)):
            return m
    raise AssertionError(f"no {msg_type} within {timeout} s")


class LockstepClient:
    """Answers each SYSTEM_TIME tick marker with one SET_ATTITUDE_TARGET, runs a script.

    ``script(t, client)`` is called at each marker (sim time t) before the setpoint is
    sent, so commands it sends land in the same tick deterministically.
    ``setpoint(t) -> (rates_frd, thrust)`` or None (send nothing: setpoints stop).
    """

    def __init__(self, conn, target_system: int = 1) -> None:
        self.conn = conn
        self.target = target_system
        self.received: list = []
        self.t = 0.0
        self.markers = 0

    def run(
        self,
        until_t: float,
        setpoint: Callable[[float], tuple | None],
        script: Callable[[float, LockstepClient], None] | None = None,
        keep: tuple[str, ...] = (),
        wall_timeout: float = 60.0,
        done: Callable[[LockstepClient], bool] | None = None,
    ) -> None:
        """Until sim time ``until_t`` (or, with ``done``, until ``done(self)``)."""
        deadline = time.monotonic() + wall_timeout
        if self.markers == 0:  # udpin learns where to answer from the first datagram
            wait_for(self.conn, "HEARTBEAT", timeout=10)
        self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 0, 0)
        while self.t < until_t - 1e-9 and not (done is not None and done(self)):
            if time.monotonic() > deadline:
                raise AssertionError(f"lockstep client stuck at t = {self.t}")
            m = self.conn.recv_match(blocking=True, timeout=0.5)
            if m is None:
                continue
            if m.get_srcSystem() != self.target:
                continue
            kind = m.get_type()
            if kind in keep:
                self.received.append(m)
            if kind != "SYSTEM_TIME":
                continue
            self.markers += 1
            self.t = m.time_boot_ms / 1000.0
            if script is not None:
                script(self.t, self)
            sp = setpoint(self.t)
            if sp is not None:
                rates, thrust = sp
                self.conn.mav.set_attitude_target_send(
                    m.time_boot_ms, self.target, 1, 128, [1, 0, 0, 0], *rates, thrust
                )

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.target, 1, cmd, 0, *p)
