"""The SITL as a PX4 vehicle to a pymavlink client: identity, arming, modes, params, commands."""

from __future__ import annotations

import math

import pytest
from pymavlink import mavutil
from sitl_harness import HOVER, LockstepClient, client, client_port, running_sitl

from sitl.autopilot import custom_mode
from sitl.params import decode_int

M = mavutil.mavlink
pytestmark = pytest.mark.slow


def hover(_t):
    return (0.0, 0.0, 0.0), HOVER


def acks(c: LockstepClient, command: int) -> list[int]:
    return [m.result for m in c.received if m.get_type() == "COMMAND_ACK" and m.command == command]


def test_identity_arming_and_modes():
    conn = client()
    with running_sitl([client_port(conn)]) as srv:
        c = LockstepClient(conn)
        hb = c.conn.wait_heartbeat(timeout=5)
        assert (hb.autopilot, hb.type) == (M.MAV_AUTOPILOT_PX4, M.MAV_TYPE_QUADROTOR)
        assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
        assert hb.custom_mode == custom_mode(1, 0)  # MANUAL

        def script(t, c):
            if math.isclose(t, 0.10):
                c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            if math.isclose(t, 0.30):  # stream too short: refused
                c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)
            if math.isclose(t, 1.30):
                c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)
            if math.isclose(t, 1.60):  # disarm in the air: refused
                c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            if math.isclose(t, 1.80):  # SET_MODE message to AUTO.LOITER (offboard.stop())
                c.conn.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode(4, 3))
            if math.isclose(t, 2.50):
                c.command(M.MAV_CMD_NAV_LAND)
            if math.isclose(t, 2.60):
                c.command(M.MAV_CMD_DO_SET_SERVO, 1, 1500)  # not a quad's business
            if math.isclose(t, 2.70):  # an unknown PX4 mode
                c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9)

        c.run(3.0, hover, script, keep=("COMMAND_ACK", "HEARTBEAT"))
        assert acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM) == [
            M.MAV_RESULT_ACCEPTED,
            M.MAV_RESULT_DENIED,
        ]
        assert acks(c, M.MAV_CMD_DO_SET_MODE) == [
            M.MAV_RESULT_DENIED,
            M.MAV_RESULT_ACCEPTED,
            M.MAV_RESULT_ACCEPTED,  # SET_MODE is acknowledged as DO_SET_MODE, as PX4 does
            M.MAV_RESULT_UNSUPPORTED,
        ]
        assert acks(c, M.MAV_CMD_NAV_LAND) == [M.MAV_RESULT_ACCEPTED]
        assert acks(c, M.MAV_CMD_DO_SET_SERVO) == [M.MAV_RESULT_UNSUPPORTED]
        modes = []
        for m in c.received:
            if m.get_type() == "HEARTBEAT" and (not modes or modes[-1] != m.custom_mode):
                modes.append(m.custom_mode)
        assert modes == [custom_mode(1, 0), custom_mode(6, 0), custom_mode(4, 3), custom_mode(4, 6)]
        armed = [m for m in c.received if m.get_type() == "HEARTBEAT"][-1]
        assert armed.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert armed.system_status == M.MAV_STATE_ACTIVE
        assert srv.vehicles[0].ap.mode_name == "AUTO.LAND"


def test_parameters():
    conn = client()
    with running_sitl([client_port(conn)]):
        c = LockstepClient(conn)

        def script(t, c):
            mav = c.conn.mav
            if math.isclose(t, 0.05):
                mav.param_request_list_send(1, 1)
            if math.isclose(t, 0.10):
                mav.param_request_read_send(1, 1, b"MPC_THR_HOVER", -1)
            if math.isclose(t, 0.15):
                mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 2.5, M.MAV_PARAM_TYPE_REAL32)
            if math.isclose(t, 0.20):  # read-only: answered with the unchanged value
                mav.param_set_send(1, 1, b"MPC_THR_HOVER", 0.9, M.MAV_PARAM_TYPE_REAL32)
            if math.isclose(t, 0.25):  # out of range: unchanged
                mav.param_set_send(1, 1, b"COM_OF_LOSS_T", -3.0, M.MAV_PARAM_TYPE_REAL32)
            if math.isclose(t, 0.30):
                mav.param_request_read_send(1, 1, b"", 1)  # by index
            if math.isclose(t, 0.35):
                mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)

        c.run(0.6, hover, script, keep=("PARAM_VALUE",))
        values = [(m.param_id, m.param_value, m.param_type, m.param_index) for m in c.received]
        count = c.received[0].param_count
        assert count >= 3 and all(m.param_count == count for m in c.received)
        listed = {v[0] for v in values[:count]}
        assert {"COM_OF_LOSS_T", "MPC_THR_HOVER", "COM_OBL_ACT"} <= listed
        rest = values[count:]
        assert rest[0][0] == "MPC_THR_HOVER" and rest[0][1] == pytest.approx(HOVER, abs=1e-6)
        assert rest[1][:2] == ("COM_OF_LOSS_T", 2.5)
        assert rest[2][0] == "MPC_THR_HOVER" and rest[2][1] == pytest.approx(HOVER, abs=1e-6)
        assert rest[3][:2] == ("COM_OF_LOSS_T", 2.5)
        assert rest[4][3] == 1 and rest[4][0] == values[1][0]
        assert len(rest) == 5  # the unknown name got no answer
        obl = next(v for v in values if v[0] == "COM_OBL_ACT")
        assert obl[2] == M.MAV_PARAM_TYPE_INT32 and decode_int(obl[1]) == 1  # byte-wise, Hold


def test_commands_streams_and_timesync():
    conn = client()
    with running_sitl([client_port(conn)]) as srv:
        c = LockstepClient(conn)

        def script(t, c):
            if math.isclose(t, 0.05):
                c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            if math.isclose(t, 0.10):
                c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
            if math.isclose(t, 0.15):
                c.command(M.MAV_CMD_REQUEST_MESSAGE, 9999)
            if math.isclose(t, 0.20):
                c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1)
            if math.isclose(t, 0.25):
                c.conn.mav.timesync_send(0, 123456)
            if math.isclose(t, 0.30):  # attitude setpoint (mask 0): refused and counted
                c.conn.mav.set_attitude_target_send(300, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5)
            if math.isclose(t, 0.35):  # addressed to system 7: dropped and counted
                c.conn.mav.command_long_send(
                    7, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
                )

        keep = ("COMMAND_ACK", "AUTOPILOT_VERSION", "HOME_POSITION", "ATTITUDE", "TIMESYNC")
        c.run(1.0, hover, script, keep=keep)
        got = {}
        for m in c.received:
            got.setdefault(m.get_type(), []).append(m)
        av = got["AUTOPILOT_VERSION"][0]
        for cap in ("MAVLINK2", "COMMAND_INT", "PARAM_FLOAT", "SET_ATTITUDE_TARGET"):
            assert av.capabilities & getattr(M, "MAV_PROTOCOL_CAPABILITY_" + cap)
        home = got["HOME_POSITION"][0]
        z0 = srv.config.physics.start_position[2]
        assert home.z == pytest.approx(-z0, abs=1e-6)  # the hover start point, NED
        results = {(m.command, m.result) for m in got["COMMAND_ACK"]}
        assert (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_UNSUPPORTED) in results
        assert (M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_RESULT_ACCEPTED) in results
        assert all(m.time_boot_ms <= 210 for m in got["ATTITUDE"])  # stream off from 0.2 s
        ts = got["TIMESYNC"][0]
        assert ts.ts1 == 123456 and ts.tc1 == 250_000_000  # sim time in lockstep, ns
        v = srv.vehicles[0]
        assert v.stats["setpoint_refused_mask"] == 1
        assert v.endpoints[0].stats["wrong_target"] == 1
        assert not v.ap.armed


def test_external_vision_is_reported_and_command_int_works():
    conn = client()
    with running_sitl([client_port(conn)]) as srv:
        c = LockstepClient(conn)

        def script(t, c):
            mav = c.conn.mav
            if 0.2 <= t < 0.6:  # 50 Hz... here every tick: ODOMETRY as a mocap bridge sends it
                mav.odometry_send(
                    round(t * 1e6), M.MAV_FRAME_LOCAL_FRD, M.MAV_FRAME_BODY_FRD, 0.0, 0.0, -2.0,
                    [1, 0, 0, 0], math.nan, math.nan, math.nan, math.nan, math.nan, math.nan,
                    [math.nan] + [0.0] * 20, [math.nan] + [0.0] * 20,
                )  # fmt: skip
            if math.isclose(t, 0.30):
                mav.command_int_send(
                    1, 1, 0, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1, 0, 0, 0, 0, 0, 0
                )

        keep = (
            "SYS_STATUS",
            "STATUSTEXT",
            "COMMAND_ACK",
            "EXTENDED_SYS_STATE",
            "GLOBAL_POSITION_INT",
        )
        c.run(1.6, hover, script, keep=keep)
        by = {}
        for m in c.received:
            by.setdefault(m.get_type(), []).append(m)
        vision = M.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        health = [bool(m.onboard_control_sensors_health & vision) for m in by["SYS_STATUS"]]
        assert health[0] is False and True in health and health[-1] is False  # on, then lost
        assert all(m.onboard_control_sensors_present & vision for m in by["SYS_STATUS"])
        texts = [m.text for m in by["STATUSTEXT"]]
        assert "external vision: receiving ODOMETRY" in texts
        assert "external vision: lost" in texts
        assert [(m.command, m.result) for m in by["COMMAND_ACK"]] == [
            (M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_ACCEPTED)
        ]
        assert srv.vehicles[0].ap.vision_count == 40
        # held in the hover start: in the air, at the start point's altitude
        assert by["EXTENDED_SYS_STATE"][-1].landed_state == M.MAV_LANDED_STATE_IN_AIR
        g = by["GLOBAL_POSITION_INT"][-1]
        z0 = srv.config.physics.start_position[2]
        assert g.relative_alt == 0 and g.alt == round((srv.config.mavlink.home_alt_m + z0) * 1000)
        assert g.lat == round(srv.config.mavlink.home_lat_deg * 1e7)
