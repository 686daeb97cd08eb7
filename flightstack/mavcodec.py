"""MAVLink 2 frames of the link's per-tick messages, packed and decoded by hand.

pymavlink's own codec costs most of the link's time per tick: its parser feeds a
datagram through ``parse_char`` frame by frame and builds two objects per message
(header, message), and its ``pack`` builds a header object and a bytearray before
the CRC. Here the same bytes come from pymavlink's own payload layouts (each message
class's ``unpacker`` struct and ``crc_extra``), framed as ``MAVLink_message._pack``
frames them; tests compare the bytes and the decoded fields with pymavlink's.

Only what is simple is done here: unsigned MAVLink 2 frames of the message types in
:data:`DECODED` on receive (whole datagrams of them, CRC checked), SET_ATTITUDE_TARGET
and ODOMETRY on send. Anything else (a bad CRC, a truncated frame, garbage, MAVLink 1,
signing, other message types) is left to pymavlink, which names and counts the defect
as before. A decoded message reads its fields by name (pymavlink's) or, as the link's
per-tick handlers do, as the payload's wire-order tuple (:func:`wire_values`).
"""

from __future__ import annotations

import math
import struct
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

MAGIC_V2 = 0xFD
_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, msgid
_CRC = struct.Struct("<H")
_FAST_CRC = getattr(mavlink2, "mcrf4xx", None)  # pymavlink's C CRC (fastcrc), if installed


def crc16(data: bytes) -> int:
    """CRC-16/MCRF4XX (MAVLink's X.25) of ``data``, as pymavlink computes it."""
    if _FAST_CRC is not None:
        return _FAST_CRC(data, 0xFFFF)
    return mavlink2.x25crc(data).crc


#: :func:`crc16` without the Python call around fastcrc (whose default start is 0xFFFF).
_crc_of = _FAST_CRC if _FAST_CRC is not None else crc16


def frame_v2(
    seq: int, sysid: int, compid: int, msgid: int, crc_extra: int, payload: bytes
) -> bytes:
    """An unsigned MAVLink 2 frame, byte for byte as ``MAVLink_message._pack`` makes it.

    MAVLink 2 cuts the payload's trailing zero bytes, keeping at least one.
    """
    return _frame(seq, sysid, compid, msgid, bytes((crc_extra,)), payload)


def _frame(seq: int, sysid: int, compid: int, msgid: int, extra: bytes, payload: bytes) -> bytes:
    """:func:`frame_v2` with the CRC extra as its byte, as :class:`Packed` keeps it."""
    body = payload.rstrip(b"\x00") or payload[:1]
    frame = (
        _HEADER.pack(MAGIC_V2, len(body), 0, 0, seq, sysid, compid, msgid & 0xFFFF, msgid >> 16)
        + body
    )
    return frame + _CRC.pack(_crc_of(frame[1:] + extra))


# --------------------------------------------------------------------------- send


class Packed:
    """An outgoing message as its packed payload; framed (sequence number) when sent.

    Quacks like the pymavlink message where the link uses one: ``get_type()`` and
    ``pack(mav)`` (which frames with ``mav.seq``, ``mav.srcSystem``, ``mav.srcComponent``).
    """

    __slots__ = ("name", "msgid", "crc_extra", "payload")

    def __init__(self, cls: type, payload: bytes) -> None:
        self.name = cls.msgname
        self.msgid = cls.id
        self.crc_extra = bytes((cls.crc_extra,))  # the byte the CRC runs over last
        self.payload = payload

    def get_type(self) -> str:
        return self.name

    def pack(self, mav: Any) -> bytes:
        if mav.signing.sign_outgoing:
            raise ValueError("hand-packed frames are unsigned; the link does not sign")
        return _frame(
            mav.seq, mav.srcSystem, mav.srcComponent, self.msgid, self.crc_extra, self.payload
        )


_SET_ATTITUDE_TARGET = mavlink2.MAVLink_set_attitude_target_message
_ODOMETRY = mavlink2.MAVLink_odometry_message
# pymavlink's payload structs: the fields in wire order (largest type first)
_SETPOINT_LAYOUT = _SET_ATTITUDE_TARGET.unpacker  # time_boot_ms, q[4], rates[3], thrust, ids, mask
_ODOMETRY_LAYOUT = _ODOMETRY.unpacker  # time_usec, xyz, q[4], v, rates, cov[21] x2, frames, ...
_NAN_TAIL = (math.nan,) * (3 + 21 + 21)  # unknown angular rates, pose and velocity covariances


def pack_set_attitude_target(
    time_boot_ms: int,
    target_system: int,
    target_component: int,
    type_mask: int,
    q: tuple[float, float, float, float],
    rates_frd: tuple[float, float, float],
    thrust: float,
) -> Packed:
    """SET_ATTITUDE_TARGET as ``MAVLink_set_attitude_target_message(...).pack`` packs it."""
    payload = _SETPOINT_LAYOUT.pack(
        time_boot_ms, *q, *rates_frd, thrust, target_system, target_component, type_mask
    )
    return Packed(_SET_ATTITUDE_TARGET, payload)


def pack_odometry(
    time_usec: int,
    frame_id: int,
    child_frame_id: int,
    p: tuple[float, float, float],
    q: tuple[float, float, float, float],
    v: tuple[float, float, float],
    estimator_type: int,
    quality: int,
) -> Packed:
    """ODOMETRY with unknown angular rates and covariances (NaN), reset counter 0."""
    payload = _ODOMETRY_LAYOUT.pack(
        time_usec, *p, *q, *v, *_NAN_TAIL, frame_id, child_frame_id, 0, estimator_type, quality
    )
    return Packed(_ODOMETRY, payload)


# --------------------------------------------------------------------------- receive


class Received:
    """A received message decoded by hand: pymavlink's field names and accessors.

    The payload is unpacked when a field is first read: the link reads only the
    fields of the messages it applies, and the SITL also sends ODOMETRY,
    GLOBAL_POSITION_INT, ... ``get_msgbuf()`` is the whole frame, as pymavlink's
    (the link compares frames to recognise duplicated datagrams).
    """

    __slots__ = ("__dict__", "_type", "_sysid", "_compid", "_seq", "_msgbuf", "_decoder")

    def __getattr__(self, name: str) -> Any:
        # only called for what is not set yet: the payload's fields
        if name.startswith("_") or self.__dict__:
            raise AttributeError(name)
        self.__dict__.update(self._decoder.fields_of(self._msgbuf))
        try:
            return self.__dict__[name]
        except KeyError:
            raise AttributeError(name) from None

    def get_type(self) -> str:
        return self._type

    def get_srcSystem(self) -> int:  # noqa: N802 - pymavlink's name
        return self._sysid

    def get_srcComponent(self) -> int:  # noqa: N802 - pymavlink's name
        return self._compid

    def get_seq(self) -> int:
        return self._seq

    def get_msgbuf(self) -> bytes:
        return self._msgbuf


def wire_values(msg: Any) -> tuple:
    """The payload fields of ``msg`` in wire order, as pymavlink's ``unpacker`` reads
    them: ``ordered_fieldnames``, arrays flattened, extension fields included.

    The link's per-tick handlers unpack this tuple into locals: for a hand-decoded
    message that is one ``struct.unpack``, where reading the fields by name first
    builds the whole field dict. pymavlink's message objects (a damaged datagram's
    good frames, MAVSDK's messages) are read field by field into the same tuple.
    """
    if type(msg) is Received:
        return msg._decoder.values_of(msg._msgbuf)
    out: list = []
    for name in msg.ordered_fieldnames:
        value = getattr(msg, name)
        if isinstance(value, list):
            out.extend(value)
        else:
            out.append(value)
    return tuple(out)


class _Decoder:
    """One message type's payload layout, mapped to pymavlink's field names."""

    def __init__(self, cls: type) -> None:
        self.name = cls.msgname
        self.crc_extra = bytes((cls.crc_extra,))
        self.layout: struct.Struct = cls.unpacker
        self.size = self.layout.size
        self.unpack, self.unpack_from = self.layout.unpack, self.layout.unpack_from
        # pymavlink's decode: field i of ``fieldnames`` is wire field ``orders[i]``, which
        # takes ``lengths[...]`` struct items (arrays become lists)
        starts = [sum(cls.lengths[:k]) for k in range(len(cls.lengths))]
        self.fields = [
            (name, starts[cls.orders[i]], cls.lengths[cls.orders[i]])
            for i, name in enumerate(cls.fieldnames)
        ]

    def values_of(self, frame: bytes) -> tuple:
        """The payload's struct items (wire order) of one of this type's frames."""
        size = self.size
        if len(frame) - 12 >= size:  # a whole payload (extra bytes are ignored)
            return self.unpack_from(frame, 10)
        # MAVLink 2 cut the payload's trailing zeros
        return self.unpack(frame[10:-2].ljust(size, b"\x00"))

    def fields_of(self, frame: bytes) -> dict[str, Any]:
        t = self.values_of(frame)
        return {name: t[i] if n == 1 else list(t[i : i + n]) for name, i, n in self.fields}

    def received(self, frame: bytes) -> Received:
        msg = Received()
        msg._type, msg._decoder, msg._msgbuf = self.name, self, frame
        msg._seq, msg._sysid, msg._compid = frame[4], frame[5], frame[6]
        return msg


#: Message types decoded by hand: those without text fields (pymavlink strips a
#: text's padding; STATUSTEXT and the like go through pymavlink).
DECODED = {
    msgid: _Decoder(cls)
    for msgid, cls in mavlink2.mavlink_map.items()
    if not any(t == "char" for t in cls.fieldtypes)
}


def decode_datagram(data: bytes) -> list[Received] | None:
    """Every frame of ``data`` decoded, or None unless all are simple (see module doc).

    All or nothing, so a datagram that pymavlink has to look at is looked at whole,
    and its good frames and defects are counted exactly as before.
    """
    out = []
    decoders = DECODED
    crc = _crc_of
    i, n = 0, len(data)
    while i < n:
        if n - i < 12 or data[i] != MAGIC_V2 or data[i + 2] != 0:  # v2, unsigned, no flags
            return None
        end = i + 12 + data[i + 1]
        dec = decoders.get(data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16)
        if dec is None or end > n:
            return None
        frame = data[i:end]
        if crc(frame[1:-2] + dec.crc_extra) != frame[-2] | frame[-1] << 8:
            return None
        # dec.received(frame), inlined: this runs for every message of every tick
        msg = Received()
        msg._type, msg._decoder, msg._msgbuf = dec.name, dec, frame
        msg._seq, msg._sysid, msg._compid = frame[4], frame[5], frame[6]
        out.append(msg)
        i = end
    return out
