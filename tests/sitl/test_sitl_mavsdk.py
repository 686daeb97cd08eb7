"""The real MAVSDK (4.x) flies the SITL: discover, read MPC_THR_HOVER, arm, offboard, stop.

MAVSDK streams its setpoints on its own wall clock (20 Hz), so the SITL runs in real
time here, as PX4 SITL without lockstep would.
"""

from __future__ import annotations

import asyncio

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import AttitudeRate, OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
from sitl_harness import HOVER, free_udp_port, running_sitl

pytestmark = pytest.mark.slow


async def fly(port: int) -> dict:
    out: dict = {}
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK did not discover the SITL"
        out["sysid"] = await system.get_system_id()
        param, telemetry = ParamAsync(system), TelemetryAsync(system)
        action, offboard = ActionAsync(system), OffboardAsync(system)
        out["hover"] = await param.get_param_float("MPC_THR_HOVER")
        await action.arm()
        for _ in range(20):  # the heartbeat that shows it is on its way
            out["armed"] = await telemetry.armed()
            if out["armed"]:
                break
            await asyncio.sleep(0.05)
        await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, HOVER))
        await asyncio.sleep(1.2)  # PX4 wants about a second of setpoints first
        await offboard.start()
        for _ in range(20):
            out["mode_offboard"] = await telemetry.flight_mode()
            if out["mode_offboard"] == FlightMode.OFFBOARD:
                break
            await asyncio.sleep(0.05)
        out["pitch0"] = (await telemetry.attitude_euler()).pitch_deg
        # nose up in FRD: +20 deg/s pitch rate
        await offboard.set_attitude_rate(AttitudeRate(0.0, 20.0, 0.0, HOVER))
        await asyncio.sleep(0.5)
        out["pitch1"] = (await telemetry.attitude_euler()).pitch_deg
        out["v_north"] = (await telemetry.position_velocity_ned()).velocity.north_m_s
        await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, HOVER))
        await offboard.stop()
        for _ in range(40):  # the heartbeat shows the new mode within a few hundred ms
            out["mode_after_stop"] = await telemetry.flight_mode()
            if out["mode_after_stop"] == FlightMode.HOLD:
                break
            await asyncio.sleep(0.05)
    return out


def test_mavsdk_offboard_attitude_rate():
    port = free_udp_port()
    with running_sitl([port], {"clock": {"mode": "realtime"}}) as srv:
        out = asyncio.run(asyncio.wait_for(fly(port), timeout=40))
        ap = srv.vehicles[0].ap
        assert ap.setpoints_received > 20
    assert out["sysid"] == 1
    assert out["hover"] == pytest.approx(HOVER, abs=1e-6)
    assert out["armed"] is True
    assert out["mode_offboard"] == FlightMode.OFFBOARD
    assert out["pitch1"] > out["pitch0"] + 4.0  # ~10 deg after 0.5 s at 20 deg/s
    assert out["v_north"] < -0.1  # tilted back: accelerating south
    assert out["mode_after_stop"] == FlightMode.HOLD
