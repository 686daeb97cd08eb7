"""MAVLink 2 framing by hand, shared by the SITL and the flight stack.

pymavlink's codec costs most of a link's time per tick: its ``pack`` builds a header
object and a bytearray before the CRC, its parser feeds a datagram through
``parse_char`` and builds two objects per message. Both ends of our links frame and
decode their per-tick messages by hand instead, from pymavlink's own tables (each
message class's payload struct ``unpacker``, ``crc_extra``, wire ``orders`` and array
``lengths``), so the bytes and the values are pymavlink's (``tests/test_mavwire.py``
compares them). This package holds what both ends share; what only one end does stays
there (the SITL's signing, link faults and datagram hygiene; the flight stack's
per-tick pack helpers and its message stand-ins).

Only unsigned MAVLink 2 frames are made or decoded here. Signing, MAVLink 1 and the
message types with text fields (pymavlink trims a text's padding) are left to
pymavlink. Imports only pymavlink and the standard library, so ``sitl`` and
``flightstack`` may both import it.
"""

from __future__ import annotations

import struct
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink2

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
#: MAVLink 2 header: magic, payload length, incompat flags, compat flags, seq, sysid,
#: compid, msgid (24 bits: low 16, high 8)
HEADER = struct.Struct("<BBBBBBBHB")
CRC = struct.Struct("<H")
HEADER_LEN = HEADER.size  # 10: the payload starts here
OVERHEAD = HEADER_LEN + CRC.size  # 12: an unsigned frame is this plus its payload
SIGNATURE_LEN = 13  # appended when incompat flag 1 (signed) is set
SIGNING_EPOCH = 1420070400  # 2015-01-01: signing timestamps count 10 us from here


def is_signing_key(key: str) -> bool:
    """A MAVLink 2 signing secret as both ends' configs spell it: 64 hex digits."""
    return len(key) == 64 and all(c in "0123456789abcdefABCDEF" for c in key)


IFLAG_SIGNED = 1

_C_CRC = getattr(mavlink2, "mcrf4xx", None)  # pymavlink's C CRC (fastcrc), if installed


def _crc16_py(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX of ``data`` continuing from ``crc``, by pymavlink's Python code."""
    acc = mavlink2.x25crc()
    acc.crc = crc
    acc.accumulate(bytes(data))
    return acc.crc


#: ``crc16(data[, start])``: CRC-16/MCRF4XX (MAVLink's X.25), start 0xFFFF, as pymavlink
#: computes it. pymavlink's C function itself when it has one: this runs for every frame.
crc16: Callable[..., int] = _C_CRC if _C_CRC is not None else _crc16_py

#: the CRC extra of each message type as the byte the CRC runs over last (index: the int)
_EXTRA = tuple(bytes((i,)) for i in range(256))
_pack_head = struct.Struct("<BBBBBBHB").pack  # HEADER without the magic, which the CRC skips
_pack_crc = CRC.pack


def pack_frame(
    seq: int, sysid: int, compid: int, msgid: int, crc_extra: int, payload: bytes
) -> bytes:
    """An unsigned MAVLink 2 frame, byte for byte as ``MAVLink_message._pack`` makes it.

    ``payload`` is the message class's ``unpacker.pack(...)``; MAVLink 2 cuts its
    trailing zero bytes, keeping at least one. The CRC covers the header after the
    magic, the payload and the message type's ``crc_extra``.
    """
    body = payload.rstrip(b"\x00") or payload[:1]
    head = _pack_head(len(body), 0, 0, seq, sysid, compid, msgid & 0xFFFF, msgid >> 16) + body
    return b"\xfd" + head + _pack_crc(crc16(head + _EXTRA[crc_extra]))


class Layout:
    """One message type's payload layout, from pymavlink's tables: the decoder core.

    Wire-order values are the payload struct's items (fields by size, largest first,
    arrays flattened, extension fields last), as ``unpacker.unpack`` reads them.
    ``fields`` maps them to pymavlink's constructor / ``fieldnames`` order.
    """

    __slots__ = ("cls", "name", "msgid", "crc_extra", "extra", "size", "unpack", "unpack_from",
                 "fields", "args")  # fmt: skip

    def __init__(self, cls: type) -> None:
        self.cls = cls
        self.name: str = cls.msgname
        self.msgid: int = cls.id
        self.crc_extra: int = cls.crc_extra
        self.extra = _EXTRA[cls.crc_extra]  # what the CRC runs over last
        unpacker: struct.Struct = cls.unpacker
        self.size = unpacker.size
        self.unpack, self.unpack_from = unpacker.unpack, unpacker.unpack_from
        # pymavlink's decode: field i of ``fieldnames`` is wire field ``orders[i]``, which
        # takes ``lengths[...]`` struct items (a list when more than one: an array)
        lengths = cls.lengths
        starts = [sum(lengths[:k]) for k in range(len(lengths))]
        #: (name, first item, items) in ``fieldnames`` order
        self.fields = [
            (name, starts[cls.orders[i]], lengths[cls.orders[i]])
            for i, name in enumerate(cls.fieldnames)
        ]
        #: (first item, items) per constructor argument
        self.args = [(i, n) for _, i, n in self.fields]

    def crc_ok(self, frame: bytes) -> bool:
        """Does a whole unsigned frame of this type carry the right CRC?"""
        n = len(frame)
        return crc16(frame[1 : n - 2] + self.extra) == frame[n - 2] | frame[n - 1] << 8

    def values(self, frame: bytes) -> tuple:
        """The wire-order values of a whole unsigned frame of this type (CRC not checked).

        A payload cut short (MAVLink 2 drops trailing zeros) is zero-padded; bytes past
        the struct's size are ignored, as pymavlink's decode does.
        """
        size = self.size
        if len(frame) - 12 >= size:  # OVERHEAD, HEADER_LEN: literals, no global look-ups
            return self.unpack_from(frame, 10)
        return self.unpack(frame[10:-2].ljust(size, b"\x00"))

    def decode(self, frame: bytes) -> tuple | None:
        """:meth:`values` of a whole unsigned frame of this type, or None on a bad CRC."""
        n = len(frame)
        if crc16(frame[1 : n - 2] + self.extra) != frame[n - 2] | frame[n - 1] << 8:
            return None
        size = self.size
        if n - 12 >= size:
            return self.unpack_from(frame, 10)
        return self.unpack(frame[10 : n - 2].ljust(size, b"\x00"))

    def fields_of(self, values: tuple) -> dict:
        """Wire-order ``values`` by pymavlink's field names (arrays as lists)."""
        return {
            name: values[i] if n == 1 else list(values[i : i + n]) for name, i, n in self.fields
        }

    def message(self, values: tuple) -> mavlink2.MAVLink_message:
        """pymavlink's message object of wire-order ``values`` (its fields only, no frame)."""
        return self.cls(*[values[i] if n == 1 else list(values[i : i + n]) for i, n in self.args])


#: Every message type of the common dialect decoded by hand, by message id: all but those
#: with text (char) fields, whose padding pymavlink trims on decode.
LAYOUTS: dict[int, Layout] = {
    msgid: Layout(cls)
    for msgid, cls in mavlink2.mavlink_map.items()
    if "char" not in cls.fieldtypes
}


def decode_frame(frame: bytes, layouts: dict[int, Layout] = LAYOUTS) -> tuple[Layout, tuple] | None:
    """One whole unsigned MAVLink 2 frame of a type in ``layouts``: its layout and
    wire-order values (:meth:`Layout.decode`), or None for anything else, never an error:
    too short, not MAVLink 2, signed, a length that is not the frame's, another type,
    a bad CRC. The caller's own decoder (pymavlink's) then names the defect."""
    n = len(frame)
    if n < 12 or frame[0] != MAGIC_V2 or n != 12 + frame[1] or frame[2] & IFLAG_SIGNED:
        return None
    layout = layouts.get(frame[7] | (frame[8] << 8) | (frame[9] << 16))
    if layout is None:
        return None
    values = layout.decode(frame)
    return None if values is None else (layout, values)
