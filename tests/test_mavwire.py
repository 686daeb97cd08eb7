"""mavwire: MAVLink 2 frames packed and decoded by hand, against pymavlink's own codec.

The strategies and helpers here (``messages_of``, ``frame_of``, ``same``) are shared by
the two sides' codec tests (tests/flightstack/test_mavcodec.py,
tests/sitl/test_mavlink_framing.py).
"""

from __future__ import annotations

import math

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

import mavwire
from mavwire import LAYOUTS, crc16, decode_frame, pack_frame

_INTS = {
    "uint8_t": (0, 2**8 - 1),
    "int8_t": (-(2**7), 2**7 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


def _scalar(ftype: str) -> st.SearchStrategy:
    if ftype in _INTS:
        lo, hi = _INTS[ftype]
        return st.one_of(st.just(0), st.integers(lo, hi))  # zeros: trailing-zero cuts
    if ftype == "float":
        return st.one_of(st.just(0.0), st.floats(width=32))
    return st.one_of(st.just(0.0), st.floats())


@st.composite
def messages_of(draw, cls: type) -> tuple[type, dict]:
    """Random field values of message class ``cls`` (zeros often: payloads cut short)."""
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    fields = {}
    for name in cls.fieldnames:
        ftype, n = types[name], lengths[name]
        if ftype == "char":
            fields[name] = draw(st.binary(max_size=n).map(lambda b: b.replace(b"\x00", b"a")))
        elif n:
            fields[name] = draw(st.lists(_scalar(ftype), min_size=n, max_size=n))
        else:
            fields[name] = draw(_scalar(ftype))
    return cls, fields


class _Null:
    def write(self, _data: bytes) -> None:
        pass


def sender(seq: int, sysid: int, compid: int) -> mavlink2.MAVLink:
    """A pymavlink link that frames with these header fields."""
    mav = mavlink2.MAVLink(_Null(), srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    return mav


def frame_of(cls: type, payload: bytes, hdr: tuple[int, int, int]) -> bytes:
    """A frame of ``payload`` made by pymavlink's own framing (``MAVLink_message._pack``)."""
    msg = mavlink2.MAVLink_message(cls.id, cls.msgname)
    return bytes(msg._pack(sender(*hdr), cls.crc_extra, payload))


def same(a, b) -> bool:
    """Equal values of equal types, lists element by element, NaN equal to NaN."""
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(map(same, a, b))
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return type(a) is type(b) and a == b


def _payload_of(msg: mavlink2.MAVLink_message) -> bytes:
    """The payload pymavlink's ``pack`` hands its framing (caught on the way)."""
    caught = []
    msg._pack = lambda _mav, _extra, payload, force_mavlink1=False: caught.append(payload)
    msg.pack(sender(0, 1, 1))
    del msg._pack
    return caught[0]


def _wire_tuple(msg: mavlink2.MAVLink_message) -> tuple:
    """pymavlink's fields in wire order, arrays flattened (what ``unpacker`` reads)."""
    out: list = []
    for name in msg.ordered_fieldnames:
        value = getattr(msg, name)
        out.extend(value) if isinstance(value, list) else out.append(value)
    return tuple(out)


ALL_TYPES = sorted(mavlink2.mavlink_map.values(), key=lambda cls: cls.id)
DECODED_TYPES = [cls for cls in ALL_TYPES if cls.id in LAYOUTS]
ids = st.tuples(st.integers(0, 255), st.integers(1, 255), st.integers(0, 255))  # seq, sys, comp


# ------------------------------------------------------------------ CRC


@given(st.binary(max_size=300), st.integers(0, 0xFFFF))
@settings(max_examples=200, deadline=None)
def test_crc16_is_pymavlinks_x25(data, start):
    ref = mavlink2.x25crc(data).crc
    assert crc16(data) == ref
    assert mavwire._crc16_py(data) == ref  # the fallback without fastcrc
    slow = getattr(mavlink2, "_x25crc_slow", None)  # pymavlink's pure-Python CRC
    if slow is not None:
        assert slow(data).crc == ref
    acc = mavlink2.x25crc()
    acc.crc = start
    acc.accumulate(data)
    assert crc16(data, start) == mavwire._crc16_py(data, start) == acc.crc
    assert crc16(bytearray(data)) == ref  # frames arrive as bytearrays too


# ------------------------------------------------------------------ pack


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(ALL_TYPES).flatmap(messages_of), ids)
def test_pack_frame_equals_pymavlinks_pack(message, hdr):
    """Every message type (text fields too), random values with many zeros: pymavlink's
    payload framed by hand is pymavlink's whole frame, trailing-zero cut included."""
    cls, fields = message
    payload = _payload_of(cls(**fields))
    assert len(payload) == cls.unpacker.size
    ours = pack_frame(*hdr, cls.id, cls.crc_extra, payload)
    assert ours == bytes(cls(**fields).pack(sender(*hdr)))
    assert ours == frame_of(cls, payload, hdr)


@pytest.mark.parametrize("cls", ALL_TYPES, ids=lambda cls: cls.msgname)
def test_an_all_zero_payload_keeps_one_byte(cls):
    payload = bytes(cls.unpacker.size)
    ours = pack_frame(7, 1, 1, cls.id, cls.crc_extra, payload)
    assert ours == frame_of(cls, payload, (7, 1, 1))
    assert ours[1] == 1 and len(ours) == mavwire.OVERHEAD + 1
    got = decode_frame(ours)
    if cls.id in LAYOUTS:  # and it decodes to zeros (the cut bytes padded back)
        assert got is not None and got[1] == LAYOUTS[cls.id].unpack(payload)
    else:
        assert got is None  # text types are pymavlink's


# ------------------------------------------------------------------ decode

_payloads = st.tuples(st.sampled_from(DECODED_TYPES), st.binary(min_size=1, max_size=300), ids)


@settings(max_examples=300, deadline=None)
@given(_payloads)
@example((mavlink2.MAVLink_attitude_message, b"\x01" + bytes(27), (0, 1, 1)))  # cut to 1 byte
def test_decode_equals_pymavlinks(spec):
    """Random payload bytes (every bit pattern, NaNs; cut short by the framing, or long:
    the struct's size is what counts) of every hand-decoded type decode to pymavlink's
    message: the values in wire order, by name, and as a message object."""
    cls, raw, hdr = spec
    frame = frame_of(cls, raw[: cls.unpacker.size], hdr)
    ref = mavlink2.MAVLink(None).decode(bytearray(frame))
    got = decode_frame(frame)
    assert got is not None
    layout, values = got
    assert layout is LAYOUTS[cls.id] and layout.name == ref.get_type()
    assert same(list(values), list(_wire_tuple(ref)))
    assert layout.crc_ok(frame) and layout.values(frame) == layout.decode(frame)
    assert same(list(layout.values(frame)), list(values))
    by_name = layout.fields_of(values)
    assert list(by_name) == ref.get_fieldnames()
    msg = layout.message(values)
    assert type(msg) is type(ref)
    for name in ref.get_fieldnames():  # lists stay lists, ints stay ints
        assert same(getattr(msg, name), getattr(ref, name)), name
        assert same(by_name[name], getattr(ref, name)), name


def _with_crc(body: bytes, cls: type) -> bytes:
    """``body`` (a frame without its CRC) with the CRC it needs: a lie that checks out."""
    return body + mavwire.CRC.pack(crc16(body[1:] + bytes((cls.crc_extra,))))


@settings(max_examples=250, deadline=None)
@given(_payloads, st.data())
def test_damaged_frames_are_refused(spec, data):
    """A byte changed anywhere (CRC-16 catches every error burst up to 16 bits), the
    frame cut short or run on, the signed flag without a signature (CRC fixed up for
    these, so only the frame's length tells): refused with None, never an error, where
    pymavlink raises; and the per-type core refuses a bad CRC itself."""
    cls, raw, hdr = spec
    good = frame_of(cls, raw[: cls.unpacker.size], hdr)
    layout = LAYOUTS[cls.id]
    kind = data.draw(st.sampled_from(["flip", "truncate", "append", "long", "short", "signed"]))
    if kind == "flip":
        i = data.draw(st.integers(0, len(good) - 1))
        bad = bytearray(good)
        bad[i] ^= data.draw(st.integers(1, 255))
        if i >= 2 and i not in (7, 8, 9):  # same length, same type: the CRC must see it
            assert not layout.crc_ok(bad) and layout.decode(bad) is None
    elif kind == "truncate":
        bad = good[: data.draw(st.integers(0, len(good) - 1))]
    elif kind == "append":
        bad = good + data.draw(st.binary(min_size=1, max_size=20))
    elif kind == "long":  # more payload than the length byte says
        bad = _with_crc(good[:-2] + data.draw(st.binary(min_size=1, max_size=20)), cls)
    elif kind == "short":  # less
        bad = _with_crc(good[:-3], cls)
    else:
        head = bytearray(good[:-2])
        head[2] |= mavwire.IFLAG_SIGNED
        bad = _with_crc(bytes(head), cls)
    assert decode_frame(bytes(bad)) is None
    assert decode_frame(bytearray(bad)) is None
    if kind in ("long", "short", "signed") or (kind == "truncate" and len(bad) >= 10):
        with pytest.raises(mavlink2.MAVError):  # pymavlink refuses these too
            mavlink2.MAVLink(None).decode(bytearray(bad))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64))
@example(b"")
@example(b"\xfd")
@example(b"\xfd\x00")
def test_random_bytes_are_refused_or_pymavlinks(data):
    got = decode_frame(data)
    if got is not None:  # then a valid frame, as pymavlink reads it
        ref = mavlink2.MAVLink(None).decode(bytearray(data))
        assert same(list(got[1]), list(_wire_tuple(ref)))


# ------------------------------------------------------------------ one place


def test_both_sides_decode_with_the_same_tables():
    from flightstack import mavcodec
    from sitl import mavlink_endpoint

    assert mavcodec.DECODED is LAYOUTS
    assert all(LAYOUTS[i] is layout for i, layout in mavlink_endpoint._FAST.items())
    # every type without text fields, and only those (pymavlink trims a text's padding)
    assert set(LAYOUTS) == {c.id for c in ALL_TYPES if "char" not in c.fieldtypes}
