"""The endpoint's own MAVLink 2 framing (unsigned) and the vehicle's stream payloads are
byte for byte pymavlink's."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav

from planner.config import VehicleConfig
from sitl import mavlink_endpoint as sitl_endpoint
from sitl.autopilot import Autopilot
from sitl.config import LinkDirectionConfig, load_sitl_config
from sitl.link_faults import FaultyLink
from sitl.mavlink_endpoint import MavlinkEndpoint
from sitl.params import default_params
from sitl.vehicle import MavlinkVehicle
from sitl.world import VehicleTruth
from tests.test_mavwire import messages_of

# everything the vehicle sends
SENT = [
    mav.MAVLink_heartbeat_message,
    mav.MAVLink_system_time_message,
    mav.MAVLink_attitude_message,
    mav.MAVLink_attitude_quaternion_message,
    mav.MAVLink_local_position_ned_message,
    mav.MAVLink_odometry_message,
    mav.MAVLink_global_position_int_message,
    mav.MAVLink_sys_status_message,
    mav.MAVLink_extended_sys_state_message,
    mav.MAVLink_home_position_message,
    mav.MAVLink_autopilot_version_message,
    mav.MAVLink_command_ack_message,
    mav.MAVLink_param_value_message,
    mav.MAVLink_statustext_message,
    mav.MAVLink_timesync_message,
]


def messages() -> st.SearchStrategy:
    return st.sampled_from(SENT).flatmap(messages_of)


@settings(max_examples=200, deadline=None)
@given(messages(), st.integers(0, 255), st.integers(1, 255), st.integers(0, 255))
def test_frames_equal_pymavlink(message, seq, sysid, compid):
    cls, fields = message
    clean = LinkDirectionConfig()
    ep = MavlinkEndpoint(
        "udpout:127.0.0.1:9", sysid, compid=compid, link=FaultyLink(clean, clean, 0, (0,))
    )
    try:
        ep.mav.seq = seq
        ours = ep.pack(cls(**fields))
    finally:
        ep.close()
    ref = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    ref.seq = seq
    assert ours == bytes(cls(**fields).pack(ref))
    assert ep.mav.seq == (seq + 1) % 256
    decoded = mav.MAVLink(None).decode(bytearray(ours))  # and it parses, CRC and all
    assert decoded.get_msgId() == cls.id and decoded.get_seq() == seq


def _vehicle() -> MavlinkVehicle:
    cfg = load_sitl_config(None, {"mocap": {"port": 0}})
    clean = LinkDirectionConfig()
    ep = MavlinkEndpoint("udpout:127.0.0.1:9", 1, link=FaultyLink(clean, clean, 0, (1,)))
    vc = VehicleConfig()
    params = default_params(
        sysid=1,
        com_of_loss_t=cfg.autopilot.com_of_loss_t,
        loss_action=cfg.autopilot.offboard_loss_action,
        hover_thrust=vc.hover_thrust,
    )
    ap = Autopilot(1, cfg.autopilot, vc, params, held=True)
    return MavlinkVehicle(0, ap, params, [ep], cfg.mavlink, np.zeros(3))


_finite = st.floats(-1e3, 1e3)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(0.0, 1e4),
    st.lists(_finite, min_size=3, max_size=3),
    st.lists(_finite, min_size=3, max_size=3),
    st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
        lambda q: sum(c * c for c in q) > 1e-3
    ),
    st.lists(_finite, min_size=3, max_size=3),
)
def test_stream_payloads_equal_message_objects(t, p, v, q, omega):
    """The telemetry streams sent as payload bytes are the frames of the message objects."""
    q = np.array(q) / np.linalg.norm(q)
    z3 = np.zeros(3)
    truth = VehicleTruth(t, np.array(p), np.array(v), q, np.array(omega), z3, False)
    veh = _vehicle()
    ep = veh.endpoints[0]
    try:
        for msgid, (crc_extra, payload) in veh._payloads.items():
            ep.link.down.pop_due(math.inf)
            seq = ep.mav.seq
            ep.send_payload(msgid, crc_extra, payload(t, truth), t)
            ep.mav.seq = seq
            ep.send(veh._build(msgid, t, truth), t)
            fast, ref = ep.link.down.pop_due(math.inf)
            assert fast == ref, msgid
    finally:
        ep.close()


def test_a_message_packed_unsigned_then_signed_is_signed():
    """One message object on an unsigned and then a signed link (as STATUSTEXT goes out
    on every link): the signed link still signs it."""
    clean = LinkDirectionConfig()
    plain = MavlinkEndpoint("udpout:127.0.0.1:9", 1, link=FaultyLink(clean, clean, 0, (0,)))
    signed = MavlinkEndpoint(
        "udpout:127.0.0.1:9", 1, link=FaultyLink(clean, clean, 0, (1,)), signing_key=b"k" * 32
    )
    try:
        msg = mav.MAVLink_statustext_message(severity=mav.MAV_SEVERITY_INFO, text=b"hello")
        assert not plain.pack(msg)[2] & 1
        frame = signed.pack(msg)
    finally:
        plain.close()
        signed.close()
    assert frame[2] & 1 and len(frame) == 12 + frame[1] + 13  # signed flag and signature
    checker = mav.MAVLink(None)
    checker.signing.secret_key = b"k" * 32
    assert checker.decode(bytearray(frame)).get_type() == "STATUSTEXT"  # signature verifies


_f32 = st.floats(width=32)


@settings(max_examples=200, deadline=None)
@given(
    st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 255), st.integers(0, 255)),
    st.integers(0, 255),
    st.lists(_f32, min_size=4, max_size=4),
    st.lists(_f32, min_size=4, max_size=4),
    st.tuples(st.integers(0, 255), st.integers(1, 255), st.integers(0, 255)),
    st.one_of(st.none(), st.tuples(st.integers(2, 60), st.integers(1, 255))),
)
def test_setpoint_decode_equals_pymavlink(ids, mask, q, rest, header, corrupt):
    """SET_ATTITUDE_TARGET decoded by the endpoint is pymavlink's message, field for field
    and header for header; a corrupted frame gets the counter pymavlink's error gives."""
    ms, ts, tc = ids
    sp = mav.MAVLink_set_attitude_target_message(ms, ts, tc, mask, q, *rest)
    _assert_decodes_as_pymavlink(sp, header, corrupt)


def _assert_decodes_as_pymavlink(msg, header, corrupt) -> None:
    """``msg`` framed with ``header`` (seq, sysid, compid), a byte XORed if ``corrupt``
    (position, value): the endpoint's decode is pymavlink's message (type, fields and
    their types, header, payload, CRC, bytes), or the counter pymavlink's error gives."""
    seq, sysid, compid = header
    sender = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    sender.seq = seq
    frame = bytearray(msg.pack(sender))
    if corrupt is not None:
        i, x = corrupt
        i = 2 + i % (len(frame) - 2)  # not the magic or the length byte
        frame[i] ^= x
    clean = LinkDirectionConfig()
    ep = MavlinkEndpoint("udpout:127.0.0.1:9", 1, link=FaultyLink(clean, clean, 0, (0,)))
    try:
        ours = ep._decode_frame(bytearray(frame))
    finally:
        ep.close()
    try:
        ref = mav.MAVLink(None).decode(bytearray(frame))
    except mav.MAVError as exc:
        assert isinstance(ours, str) and ("CRC" in str(exc)) == (ours == "bad_crc")
        return
    if isinstance(ref, mav.MAVLink_unknown):
        assert ours == "unknown_msgid"
        return
    assert not isinstance(ours, str)
    assert type(ours) is type(ref)
    assert str(ours.to_dict()) == str(ref.to_dict())  # str: NaN == NaN
    for name in ref.get_fieldnames():  # lists stay lists, ints stay ints
        assert type(getattr(ours, name)) is type(getattr(ref, name)), name
    assert vars(ours.get_header()) == vars(ref.get_header())
    assert (ours._payload, ours._crc, ours._signed) == (ref._payload, ref._crc, ref._signed)
    assert ours.get_msgbuf() == ref.get_msgbuf()


# what a client streams and the endpoint decodes by hand (sitl.mavlink_endpoint._FAST)
FAST = [
    mav.MAVLink_set_attitude_target_message,
    mav.MAVLink_odometry_message,
    mav.MAVLink_vision_position_estimate_message,
    mav.MAVLink_heartbeat_message,
]


@settings(max_examples=150, deadline=None)
@given(
    st.sampled_from(FAST).flatmap(messages_of),
    st.tuples(st.integers(0, 255), st.integers(1, 255), st.integers(0, 255)),
    st.one_of(st.none(), st.tuples(st.integers(2, 400), st.integers(1, 255))),
)
def test_fast_decode_equals_pymavlink(message, header, corrupt):
    """Every hand-decoded type, random field values (zeros: cut payloads; extensions),
    is pymavlink's message; a corrupted frame gets the counter pymavlink's error gives."""
    cls, fields = message
    assert cls.id in sitl_endpoint._FAST
    _assert_decodes_as_pymavlink(cls(**fields), header, corrupt)
