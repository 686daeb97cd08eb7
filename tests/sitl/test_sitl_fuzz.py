"""Property test: any well-formed MAVLink input with any field values never breaks the vehicle."""

from __future__ import annotations

import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav

from planner.config import VehicleConfig
from sitl.autopilot import MODE_NAMES, Autopilot
from sitl.config import AutopilotConfig, LinkDirectionConfig, MavlinkConfig
from sitl.link_faults import FaultyLink
from sitl.mavlink_endpoint import MavlinkEndpoint
from sitl.params import default_params
from sitl.vehicle import MavlinkVehicle
from sitl.world import VehicleTruth

VEH = VehicleConfig()
anyfloat = st.floats(allow_nan=True, allow_infinity=True, width=32)
u8 = st.integers(0, 255)
COMMANDS = [400, 176, 21, 17, 511, 512, 520, 183, 0, 65535]


def message():
    return st.one_of(
        st.builds(
            mav.MAVLink_command_long_message,
            st.sampled_from([0, 1]), st.sampled_from([0, 1]),
            st.sampled_from(COMMANDS) | st.integers(0, 65535), u8,
            anyfloat, anyfloat, anyfloat, anyfloat, anyfloat, anyfloat, anyfloat,
        ),
        st.builds(
            mav.MAVLink_command_int_message,
            st.sampled_from([0, 1]), st.sampled_from([0, 1]), u8,
            st.sampled_from(COMMANDS), u8, u8, anyfloat, anyfloat, anyfloat, anyfloat,
            st.integers(-(2**31), 2**31 - 1), st.integers(-(2**31), 2**31 - 1), anyfloat,
        ),
        st.builds(mav.MAVLink_set_mode_message, st.sampled_from([0, 1]), u8,
                  st.integers(0, 2**32 - 1)),
        st.builds(
            mav.MAVLink_set_attitude_target_message,
            st.integers(0, 2**32 - 1), st.sampled_from([0, 1]), st.sampled_from([0, 1]), u8,
            st.lists(anyfloat, min_size=4, max_size=4), anyfloat, anyfloat, anyfloat, anyfloat,
        ),
        st.builds(
            mav.MAVLink_param_set_message,
            st.sampled_from([0, 1]), st.sampled_from([0, 1]),
            st.sampled_from([b"COM_OF_LOSS_T", b"COM_OBL_ACT", b"MPC_THR_HOVER", b"X" * 16]),
            anyfloat, st.integers(1, 10),
        ),
        st.builds(mav.MAVLink_param_request_read_message, st.sampled_from([0, 1]),
                  st.sampled_from([0, 1]), st.binary(max_size=16), st.integers(-1, 40)),
        st.builds(mav.MAVLink_timesync_message, st.integers(-(2**63), 2**63 - 1),
                  st.integers(-(2**63), 2**63 - 1)),
        st.builds(
            mav.MAVLink_vision_position_estimate_message,
            st.integers(0, 2**63), anyfloat, anyfloat, anyfloat, anyfloat, anyfloat, anyfloat,
        ),
    )  # fmt: skip


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(msgs=st.lists(message(), min_size=1, max_size=12), on_ground=st.booleans())
def test_any_field_values_are_handled(msgs, on_ground):
    cfg = AutopilotConfig()
    params = default_params(
        sysid=1, com_of_loss_t=1.0, loss_action="hold", hover_thrust=VEH.hover_thrust
    )
    ap = Autopilot(1, cfg, VEH, params, held=True)
    link = FaultyLink(LinkDirectionConfig(), LinkDirectionConfig(), 0, (1, 0))
    ep = MavlinkEndpoint("udpout:127.0.0.1:9", 1, link=link)
    try:
        v = MavlinkVehicle(0, ap, params, [ep], MavlinkConfig(), [0.0, 0.0, 2.0])
        packer = mav.MAVLink(None, srcSystem=245, srcComponent=191)
        truth = VehicleTruth(0.0, *([0.0, 0.0, 2.0], [0.0] * 3, [1.0, 0, 0, 0], [0.0] * 3),
                             [0.0] * 3, on_ground)  # fmt: skip
        for k, m in enumerate(msgs):
            t = 0.01 * k
            for decoded in ep.decode_datagram(bytes(m.pack(packer))):
                v.handle(ep, decoded, t, truth)
            cmd = ap.update(t, truth)
            assert all(math.isfinite(x) for x in cmd.rates_flu) and 0.0 <= cmd.thrust <= 1.0
            v.send_telemetry(t, truth)
            ep.flush(t)
        assert ap.mode in MODE_NAMES
        assert 0.1 <= params["COM_OF_LOSS_T"] <= 60.0 and params["COM_OBL_ACT"] in (0, 1)
        assert params["MPC_THR_HOVER"] == VEH.hover_thrust
        if ap.setpoint is not None:
            assert all(math.isfinite(x) for x in ap.setpoint.rates_flu)
    finally:
        ep.close()
