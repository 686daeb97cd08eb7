"""Two vehicles in one world: own system ids, ports, modes and mocap bodies; one lockstep clock."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from pymavlink import mavutil
from sitl_harness import HOVER, LockstepClient, client, client_port, running_sitl

from sitl.autopilot import custom_mode

M = mavutil.mavlink
pytestmark = pytest.mark.slow


def make_script(t_offboard):
    def script(t, c):
        if math.isclose(t, 0.10):
            c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if math.isclose(t, t_offboard):
            c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)

    return script


def test_two_vehicles():
    conns = [client(), client()]
    with running_sitl([client_port(c) for c in conns]) as srv:
        clients = [LockstepClient(conns[0], 1), LockstepClient(conns[1], 2)]
        # vehicle 1 hovers; vehicle 2 pitches nose up (FRD) after OFFBOARD
        setpoints = [
            lambda t: ((0.0, 0.0, 0.0), HOVER),
            lambda t: ((0.0, 0.5 if 1.5 <= t < 1.7 else 0.0, 0.0), HOVER),
        ]
        scripts = [make_script(1.2), make_script(1.4)]
        errors = []

        def fly(i):
            try:
                clients[i].run(2.5, setpoints[i], scripts[i], keep=("HEARTBEAT",))
            except BaseException as exc:
                errors.append(exc)

        threads = [threading.Thread(target=fly, args=(i,)) for i in range(2)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(timeout=60)
        assert not errors, errors
        # each link carries only its own vehicle
        for i, c in enumerate(clients):
            assert {m.get_srcSystem() for m in c.received} == {i + 1}
            assert c.markers >= 249
        assert clients[1].received[-1].custom_mode == custom_mode(6, 0)
        w = srv.world
        v1, v2 = w.vehicle(0), w.vehicle(1)
        assert np.linalg.norm(v1.v) < 0.1  # hovering
        assert v2.v[0] < -0.2  # nose up: backwards, as the FRD sign says
        assert abs(v2.p[1] - v1.p[1]) == pytest.approx(2.0, abs=0.05)  # vehicle_spacing
        assert srv.mavlink_addresses[0] != srv.mavlink_addresses[1]
        # NatNet knows vehicle2 (id 3) besides vehicle and pole
        names = [n for n, _ in srv.mocap.model.bodies]
        assert names == ["vehicle", "pole", "vehicle2"]
        assert srv.waiter.timeouts == 0  # both clients answered every marker


def test_port_offsets_follow_px4():
    from sitl.mavlink_endpoint import offset_url

    assert offset_url("udpout:127.0.0.1:14540", 0) == "udpout:127.0.0.1:14540"
    assert offset_url("udpout:127.0.0.1:14540", 3) == "udpout:127.0.0.1:14543"
