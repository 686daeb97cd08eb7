"""MavsdkLink (real MAVSDK 4.x native binding) against the scripted vehicle double.

The double (link_double.py) stands in for the SITL, which is another helper's; the
tests against the SITL itself are in test_link_sitl.py.
"""

from __future__ import annotations

import socket
import time

import pytest
from link_double import ScriptedVehicle

from flightstack.clock import LockstepClock
from flightstack.link import LinkConfig, LinkError
from flightstack.link_mavsdk import MavsdkLink, mavsdk_url
from planner.config import VehicleConfig


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _link(port: int, **cfg) -> MavsdkLink:
    return MavsdkLink(
        f"udpin:127.0.0.1:{port}", VehicleConfig(), target_system=1, link_cfg=LinkConfig(**cfg)
    )


def _poll_until(link, cond, timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        link.poll()
        time.sleep(0.005)


def test_url_translation():
    assert mavsdk_url("udpin:127.0.0.1:14540") == "udpin://127.0.0.1:14540"
    assert mavsdk_url("udpout:10.0.0.2:14550") == "udpout://10.0.0.2:14550"
    assert mavsdk_url("tcp:127.0.0.1:5760") == "tcpout://127.0.0.1:5760"
    assert mavsdk_url("/dev/ttyUSB0:921600") == "serial:///dev/ttyUSB0:921600"
    with pytest.raises(LinkError, match="bad connection URL"):
        mavsdk_url("nowhere")


def test_mavsdk_link_arms_streams_and_switches_modes():
    port = _free_port()
    with ScriptedVehicle(port) as veh, _link(port) as link:
        link.connect(timeout_s=5.0)
        assert link.state.connected and link.state.flight_mode == "MANUAL"
        assert link.vehicle_hover_thrust == pytest.approx(0.5)
        _poll_until(link, lambda: link.stats.received.get("LOCAL_POSITION_NED", 0) > 2)
        assert link.state.position[1] == pytest.approx(-2.0)  # NED y=2 is our y=-2
        assert link.arm().ok
        _poll_until(link, lambda: link.state.armed)
        sp = link.send_rates_thrust(link.now(), [0.5, 1.5, -2.0], 12.0)
        assert sp.sent
        _poll_until(link, lambda: veh.setpoints)
        m = veh.setpoints[-1][1]
        assert m.type_mask & 128  # MAVSDK: body rates + thrust, attitude ignored
        assert (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate) == pytest.approx(
            (0.5, -1.5, 2.0), abs=1e-5
        )
        assert m.thrust == pytest.approx(VehicleConfig().accel_to_thrust(12.0), abs=1e-6)
        assert link.set_offboard().ok
        _poll_until(link, lambda: link.state.flight_mode == "OFFBOARD")
        assert link.hold().ok
        _poll_until(link, lambda: link.state.flight_mode == "AUTO.LOITER")
        res = link.land()
        assert res.ok, res
        assert link.disarm().ok
        _poll_until(link, lambda: not link.state.armed)
        assert link.send_odometry(link.now(), [1.0, 2.0, 3.0], [1.0, 0, 0, 0], [0.5, 0, 0])
        _poll_until(link, lambda: veh.odometry)
        o = veh.odometry[-1]
        assert (o.frame_id, o.child_frame_id) == (20, 12)
        assert (o.x, o.y, o.z, o.vx) == pytest.approx((1.0, -2.0, -3.0, 0.5))


def test_mavsdk_link_lockstep_follows_markers_through_mavlink_direct():
    port = _free_port()
    n = 40
    with ScriptedVehicle(port, lockstep=True, ticks=n) as veh, _link(port) as link:
        link.connect(timeout_s=5.0)
        clock = LockstepClock(link)
        times, xs = [], []
        for _ in range(n):
            now = clock.next_tick()
            link.poll()
            times.append(round(now * 1000))
            xs.append(link.state.position[0])
            assert link.send_rates_thrust(now, [0.0, 0.1, 0.0], 9.81).sent
        assert times == [10 * k for k in range(1, n + 1)]
        assert xs == [float(k) for k in range(1, n + 1)]
        deadline = time.monotonic() + 2
        while len(veh.setpoints) < n and time.monotonic() < deadline:
            time.sleep(0.01)
        stamps = [m.time_boot_ms for _, m in veh.setpoints]
        assert stamps == veh.markers_sent
        assert all(m.body_pitch_rate == pytest.approx(-0.1) for _, m in veh.setpoints)


def test_mavsdk_request_runs_the_plugin_call_in_the_background():
    port = _free_port()
    with ScriptedVehicle(port, deny=(400,)) as veh, _link(port) as link:
        link.connect(timeout_s=5.0)
        pc = link.request("arm")
        _poll_until(link, lambda: pc.done)
        assert not pc.result.ok and pc.result.result_name == "COMMAND_DENIED"
        assert not veh.armed


def test_mavsdk_connect_without_vehicle_is_a_one_line_link_error():
    port = _free_port()
    with _link(port) as link:
        with pytest.raises(LinkError, match=f"no vehicle heartbeat on udpin:127.0.0.1:{port}"):
            link.connect(timeout_s=0.5)
    with pytest.raises(LinkError, match="bad connection URL"):
        MavsdkLink("pigeon:1")
