"""MAVLink 2 frames of the link's per-tick messages, packed and decoded by hand.

pymavlink's own codec costs most of the link's time per tick (see :mod:`mavwire`, which
frames and decodes from pymavlink's own tables and is shared with the SITL). This
module is the link's side of it: the per-tick SET_ATTITUDE_TARGET and ODOMETRY packed
(:class:`Packed`, framed with the link's sequence number when sent), and received
datagrams decoded into stand-ins for pymavlink's messages (:class:`Received`).

Only what is simple is decoded here: whole datagrams of unsigned MAVLink 2 frames of
the message types in :data:`DECODED`, CRC checked. Anything else (a bad CRC, a
truncated frame, garbage, MAVLink 1, signing, other message types) is left to
pymavlink, which names and counts the defect as before. A decoded message reads its
fields by name (pymavlink's) or, as the link's per-tick handlers do, as the payload's
wire-order tuple (:func:`wire_values`).
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from mavwire import LAYOUTS, MAGIC_V2, Layout, crc16, pack_frame

# --------------------------------------------------------------------------- send


class Packed:
    """An outgoing message as its packed payload; framed (sequence number) when sent.

    Quacks like the pymavlink message where the link uses one: ``get_type()`` and
    ``pack(mav)`` (which frames with ``mav.seq``, ``mav.srcSystem``, ``mav.srcComponent``).
    """

    __slots__ = ("layout", "payload")

    def __init__(self, layout: Layout, payload: bytes) -> None:
        self.layout = layout  # the message type (name, id, CRC extra)
        self.payload = payload

    def get_type(self) -> str:
        return self.layout.name

    def pack(self, mav: Any) -> bytes:
        if mav.signing.sign_outgoing:
            raise ValueError("hand-packed frames are unsigned; the link does not sign")
        layout = self.layout
        return pack_frame(
            mav.seq, mav.srcSystem, mav.srcComponent, layout.msgid, layout.crc_extra, self.payload
        )


_SET_ATTITUDE_TARGET = LAYOUTS[mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET]
_ODOMETRY = LAYOUTS[mavlink2.MAVLINK_MSG_ID_ODOMETRY]
# pymavlink's payload structs: the fields in wire order (largest type first)
_SETPOINT_LAYOUT = mavlink2.MAVLink_set_attitude_target_message.unpacker
# time_boot_ms, q[4], rates[3], thrust, ids, mask
_ODOMETRY_LAYOUT = mavlink2.MAVLink_odometry_message.unpacker
# time_usec, xyz, q[4], v, rates, cov[21] x2, frames, ...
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
        dec = self._decoder
        self.__dict__.update(dec.fields_of(dec.values(self._msgbuf)))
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
        return msg._decoder.values(msg._msgbuf)
    out: list = []
    for name in msg.ordered_fieldnames:
        value = getattr(msg, name)
        if isinstance(value, list):
            out.extend(value)
        else:
            out.append(value)
    return tuple(out)


#: Message types decoded by hand (``mavwire.LAYOUTS``): those without text fields
#: (pymavlink strips a text's padding; STATUSTEXT and the like go through pymavlink).
DECODED: dict[int, Layout] = LAYOUTS


def decode_datagram(data: bytes) -> list[Received] | None:
    """Every frame of ``data`` decoded, or None unless all are simple (see module doc).

    All or nothing, so a datagram that pymavlink has to look at is looked at whole,
    and its good frames and defects are counted exactly as before.
    """
    out = []
    decoders = DECODED
    crc = crc16
    i, n = 0, len(data)
    while i < n:
        if n - i < 12 or data[i] != MAGIC_V2 or data[i + 2] != 0:  # v2, unsigned, no flags
            return None
        end = i + 12 + data[i + 1]
        dec = decoders.get(data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16)
        if dec is None or end > n:
            return None
        frame = data[i:end]
        # dec.crc_ok(frame), inlined (as the rest): this runs for every message of every tick
        if crc(frame[1:-2] + dec.extra) != frame[-2] | frame[-1] << 8:
            return None
        msg = Received()
        msg._type, msg._decoder, msg._msgbuf = dec.name, dec, frame
        msg._seq, msg._sysid, msg._compid = frame[4], frame[5], frame[6]
        out.append(msg)
        i = end
    return out
