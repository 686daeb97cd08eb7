"""The hand-packed and hand-decoded MAVLink frames against pymavlink's own codec."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from flightstack import mavcodec
from tests.test_mavwire import frame_of as _frame_of
from tests.test_mavwire import same as _same
from tests.test_mavwire import sender as _mav


def _parser() -> mavlink2.MAVLink:
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    return parser


f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
u8 = st.integers(0, 255)
ids = st.tuples(u8, st.integers(1, 255), st.integers(1, 255))  # seq, sysid, compid


@given(
    ids,
    st.integers(0, 2**32 - 1),
    u8,
    u8,
    u8,
    st.tuples(f32, f32, f32, f32),
    st.tuples(f32, f32, f32),
    f32,
)
@settings(max_examples=300, deadline=None)
def test_set_attitude_target_bytes_equal_pymavlink(hdr, ms, ts, tc, mask, q, rates, thrust):
    ours = mavcodec.pack_set_attitude_target(ms, ts, tc, mask, q, rates, thrust)
    theirs = mavlink2.MAVLink_set_attitude_target_message(ms, ts, tc, mask, list(q), *rates, thrust)
    assert ours.get_type() == theirs.get_type() == "SET_ATTITUDE_TARGET"
    assert ours.pack(_mav(*hdr)) == bytes(theirs.pack(_mav(*hdr)))


@given(
    ids,
    st.integers(0, 2**64 - 1),
    st.tuples(f32, f32, f32),
    st.tuples(f32, f32, f32, f32),
    st.tuples(f32, f32, f32),
    st.integers(0, 100),
)
@settings(max_examples=200, deadline=None)
def test_odometry_bytes_equal_pymavlink(hdr, usec, p, q, v, quality):
    local, body = mavlink2.MAV_FRAME_LOCAL_FRD, mavlink2.MAV_FRAME_BODY_FRD
    mocap = mavlink2.MAV_ESTIMATOR_TYPE_MOCAP
    ours = mavcodec.pack_odometry(usec, local, body, p, q, v, mocap, quality)
    nan21 = [math.nan] * 21
    nan = math.nan
    theirs = mavlink2.MAVLink_odometry_message(
        usec, local, body, *p, list(q), *v, nan, nan, nan, nan21, nan21, 0, mocap, quality
    )
    assert ours.pack(_mav(*hdr)) == bytes(theirs.pack(_mav(*hdr)))


def _assert_same_messages(ours: list, theirs: list) -> None:
    assert [m.get_type() for m in ours] == [m.get_type() for m in theirs]
    for a, b in zip(ours, theirs, strict=True):
        assert (a.get_srcSystem(), a.get_srcComponent(), a.get_seq()) == (
            b.get_srcSystem(),
            b.get_srcComponent(),
            b.get_seq(),
        )
        assert a.get_msgbuf() == b.get_msgbuf()
        for name in b.get_fieldnames():
            assert _same(getattr(a, name), getattr(b, name)), name
        # the link's per-tick handlers read the wire-order tuple instead of the names:
        # one unpack for ours, pymavlink's fields gathered one by one for theirs
        ours, theirs = mavcodec.wire_values(a), mavcodec.wire_values(b)
        assert isinstance(ours, tuple) and _same(list(ours), list(theirs))
        assert len(ours) == len(a._decoder.unpack(bytes(a._decoder.size)))


_TYPES = [mavlink2.mavlink_map[i] for i in mavcodec.DECODED]


@given(st.lists(st.tuples(st.sampled_from(_TYPES), st.binary(min_size=1, max_size=255), ids),
                min_size=1, max_size=5))  # fmt: skip
@settings(max_examples=300, deadline=None)
def test_decoded_datagrams_equal_pymavlink(specs):
    # random payload bytes: every bit pattern of every field, NaNs included; MAVLink 2
    # cuts trailing zeros, so the frames also carry short payloads
    data = b"".join(_frame_of(cls, raw[: cls.unpacker.size], hdr) for cls, raw, hdr in specs)
    ours = mavcodec.decode_datagram(data)
    theirs = _parser().parse_buffer(data)
    assert ours is not None
    _assert_same_messages(ours, theirs)


@given(
    st.lists(st.tuples(st.sampled_from(_TYPES), st.binary(min_size=1, max_size=255), ids),
             min_size=1, max_size=3),
    st.data(),
)  # fmt: skip
@settings(max_examples=400, deadline=None)
def test_damaged_datagrams_are_left_to_pymavlink_or_decoded_alike(specs, data):
    good = b"".join(_frame_of(cls, raw[: cls.unpacker.size], hdr) for cls, raw, hdr in specs)
    kind = data.draw(st.sampled_from(["flip", "truncate", "append", "prepend"]))
    if kind == "flip":
        i = data.draw(st.integers(0, len(good) - 1))
        bad = good[:i] + bytes((good[i] ^ data.draw(st.integers(1, 255)),)) + good[i + 1 :]
    elif kind == "truncate":
        bad = good[: data.draw(st.integers(0, len(good) - 1))]
    elif kind == "append":
        bad = good + data.draw(st.binary(min_size=1, max_size=20))
    else:
        bad = data.draw(st.binary(min_size=1, max_size=20)) + good
    ours = mavcodec.decode_datagram(bad)
    if ours is not None:  # then it must be what pymavlink makes of it, without defects
        parser = _parser()
        theirs = parser.parse_buffer(bad) or []
        assert all(m.get_type() != "BAD_DATA" for m in theirs)
        assert parser.buf_len() == 0
        _assert_same_messages(ours, theirs)


def test_text_and_unknown_types_and_signed_frames_go_to_pymavlink():
    mav = _mav(1, 1, 1)
    text = mavlink2.MAVLink_statustext_message(6, b"hello").pack(mav)
    assert mavcodec.decode_datagram(bytes(text)) is None
    hb = bytes(mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(mav))
    assert [m.get_type() for m in mavcodec.decode_datagram(hb)] == ["HEARTBEAT"]
    assert mavcodec.decode_datagram(hb + bytes(text)) is None  # all or nothing
    signed = bytearray(hb)
    signed[2] = 1  # incompat flag: signed
    assert mavcodec.decode_datagram(bytes(signed)) is None
    mav.signing.sign_outgoing = True
    sp = mavcodec.pack_set_attitude_target(0, 1, 1, 128, (1, 0, 0, 0), (0, 0, 0), 0.5)
    with pytest.raises(ValueError, match="unsigned"):
        sp.pack(mav)  # a signing link must not get unsigned frames
