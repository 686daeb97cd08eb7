"""NatNet wire format, server side: pack what Motive sends, parse what clients send.

Byte layout as OptiTrack's NatNet SDK (PacketClient.cpp, PythonClient
NatNetClient.py) and the ``natnet`` PyPI package decode it: little endian, every
packet a 4-byte header ``uint16 message id, uint16 payload bytes`` and a payload.

We speak NatNet 3.1 (Motive 2.1-2.3) by default, the newest version that the
``natnet`` package (0.3) decodes byte for byte; 4.1 (Motive 3.x: per-dataset byte
sizes, assets, marker names, precision timestamp) is available for clients
that expect it. The flight stack's client decodes both on its own.

Packets (``*`` = NatNet 4.1 only)::

    SERVERINFO  char[256] app name, uint8[4] app version, uint8[4] NatNet version,
                uint64 high-resolution clock frequency, uint16 data port,
                uint8 is multicast, uint8[4] multicast group      (sSender_Server)
    MODELDEF    int32 n datasets; per dataset: int32 type (1 = rigid body),
                *int32 bytes; name\\0, int32 id, int32 parent id, float[3] offset,
                int32 n markers (0), *marker names
    FRAMEOFDATA int32 frame number; int32 n marker sets (0) *bytes; int32 n legacy
                markers (0) *bytes; int32 n rigid bodies *bytes, per body: int32 id,
                float[3] position, float[4] quaternion (x, y, z, w), float mean marker
                error, int16 params (bit 0 = tracking valid); int32 n skeletons (0)
                *bytes; *int32 n assets (0), bytes; int32 n labeled markers (0)
                *bytes; int32 n force plates (0) *bytes; int32 n devices (0) *bytes;
                suffix: uint32 timecode, uint32 timecode sub, double timestamp (s),
                uint64 stamp camera mid exposure, uint64 stamp data received,
                uint64 stamp transmit (ticks of the clock frequency),
                *uint32 precision seconds, *uint32 precision fraction, int16 params,
                int32 end-of-data tag (0)
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import NamedTuple

# Message ids (NatNetTypes.h).
NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_DISCONNECTBYTIMEOUT = 11
NAT_ECHOREQUEST = 12  # NatNetTypes.h (SDK 4.1); clients use it to measure the clock offset
NAT_ECHORESPONSE = 13
NAT_DISCOVERY = 14
NAT_UNRECOGNIZED_REQUEST = 100

REQUEST_IDS = frozenset(
    {
        NAT_CONNECT,
        NAT_REQUEST,
        NAT_REQUEST_MODELDEF,
        NAT_REQUEST_FRAMEOFDATA,
        NAT_DISCONNECT,
        NAT_KEEPALIVE,
        NAT_ECHOREQUEST,
    }
)

#: Versions this server can speak.
SUPPORTED_VERSIONS: dict[str, tuple[int, int, int, int]] = {
    "3.1": (3, 1, 0, 0),
    "4.1": (4, 1, 0, 0),
}
#: Motive release that streams each NatNet version (reported as the app version).
MOTIVE_VERSION: dict[str, tuple[int, int, int, int]] = {
    "3.1": (2, 3, 0, 0),
    "4.1": (3, 1, 0, 0),
}

MAX_NAMELENGTH = 256
#: The largest request a client legitimately sends (command strings are short).
MAX_REQUEST_BYTES = 2048
#: High-resolution clock: stamps are in microseconds (HELPERS.md, NatNet).
CLOCK_FREQUENCY = 1_000_000
DATASET_RIGID_BODY = 1

_HEADER = struct.Struct("<HH")
_RIGID_BODY = struct.Struct("<i3f4ffh")
_INT = struct.Struct("<i")
_SUFFIX_3 = struct.Struct("<IIdQQQh")
_SUFFIX_4 = struct.Struct("<IIdQQQIIh")


class RequestError(ValueError):
    """A client datagram that is not a well-formed NatNet request (``kind`` says why)."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"malformed NatNet request ({kind}): {detail}")
        self.kind = kind


@dataclass(frozen=True)
class Request:
    """A parsed client request."""

    message_id: int
    payload: bytes

    @property
    def text(self) -> str:
        """The payload as a NUL-terminated string (commands, connect 'Ping')."""
        return self.payload.split(b"\0", 1)[0].decode("utf-8", errors="replace")


def parse_request(data: bytes) -> Request:
    """Parse one client datagram; raise :class:`RequestError` naming the defect."""
    if len(data) > MAX_REQUEST_BYTES:
        raise RequestError("oversize", f"{len(data)} bytes > {MAX_REQUEST_BYTES}")
    if len(data) < _HEADER.size:
        raise RequestError("truncated", f"{len(data)} bytes, no 4-byte header")
    message_id, size = _HEADER.unpack_from(data)
    if size > len(data) - _HEADER.size:
        raise RequestError("size", f"header says {size} payload bytes, got {len(data) - 4}")
    if message_id not in REQUEST_IDS:
        raise RequestError("unknown_id", f"message id {message_id}")
    # Bytes beyond the header's size are ignored: the SDK's PythonClient sends a
    # NUL after its zero-size keep-alive and model-definition requests.
    return Request(message_id, bytes(data[_HEADER.size : _HEADER.size + size]))


def requested_version(connect_payload: bytes) -> str | None:
    """The NatNet version a 4.x client asks for in NAT_CONNECT, if we speak it.

    The 4.x connect payload is the client's sender block (264 bytes), a
    subscribed-data-only flag, then the requested bitstream version (4 bytes:
    major, minor, build, revision); the SDK's C++ client then decodes in that
    version whatever the server info says. Older clients send "Ping" alone.
    """
    if len(connect_payload) < 269:
        return None
    major, minor = connect_payload[265], connect_payload[266]
    key = f"{major}.{minor}"
    return key if key in SUPPORTED_VERSIONS else None


def pack_packet(message_id: int, payload: bytes) -> bytes:
    """Header + payload."""
    return _HEADER.pack(message_id, len(payload)) + payload


def pack_server_info(version: str, app_name: str = "Motive", data_port: int = 1511) -> bytes:
    """NAT_SERVERINFO (sSender_Server), unicast."""
    name = app_name.encode()[: MAX_NAMELENGTH - 1].ljust(MAX_NAMELENGTH, b"\0")
    payload = (
        name
        + bytes(MOTIVE_VERSION[version])
        + bytes(SUPPORTED_VERSIONS[version])
        + struct.pack("<QHB4B", CLOCK_FREQUENCY, data_port, 0, 239, 255, 42, 99)
    )
    return pack_packet(NAT_SERVERINFO, payload)


def pack_model_def(version: str, bodies: list[tuple[str, int]]) -> bytes:
    """NAT_MODELDEF with one rigid-body description per (name, id)."""
    v4 = SUPPORTED_VERSIONS[version] >= (4, 1, 0, 0)
    parts = [_INT.pack(len(bodies))]
    for name, body_id in bodies:
        body = name.encode() + b"\0" + struct.pack("<ii3fi", body_id, -1, 0.0, 0.0, 0.0, 0)
        parts.append(_INT.pack(DATASET_RIGID_BODY))
        if v4:
            parts.append(_INT.pack(len(body)))
        parts.append(body)
    return pack_packet(NAT_MODELDEF, b"".join(parts))


class WireBody(NamedTuple):
    """One rigid body as it goes on the wire (Motive's frame, quaternion x, y, z, w)."""

    body_id: int
    position: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float]
    mean_error: float
    tracking_valid: bool


def _frame_struct(v4: bool, n: int) -> struct.Struct:
    """The whole NAT_FRAMEOFDATA of ``n`` rigid bodies as one struct (cached): header,
    frame number, the empty datasets, the bodies, the suffix, the end tag."""
    key = (v4, n)
    st = _FRAME_STRUCTS.get(key)
    if st is None:
        empty = "ii" if v4 else "i"  # a dataset's count (and, from 4.1, its byte size)
        fmt = ["<HHi", empty, empty, "ii" if v4 else "i", "i3f4ffh" * n, empty]
        if v4:
            fmt.append(empty)  # assets
        fmt += [empty, empty, empty, "IIdQQQIIh" if v4 else "IIdQQQh", "i"]
        st = _FRAME_STRUCTS[key] = struct.Struct("".join(fmt))
    return st


_FRAME_STRUCTS: dict[tuple[bool, int], struct.Struct] = {}


def pack_frame(
    version: str,
    frame_number: int,
    bodies: list[WireBody],  # or plain tuples of its fields, in its order
    timestamp: float,
    stamp_mid_exposure: int,
    stamp_data_received: int,
    stamp_transmit: int,
) -> bytes:
    """NAT_FRAMEOFDATA carrying rigid bodies only (other datasets empty).

    Layout: frame number; marker sets, legacy unlabeled markers, rigid bodies,
    skeletons, (4.1: assets), labeled markers, force plates, devices, each a count
    (4.1: and a byte size); the suffix (timecode, sub-frame, timestamp, the three
    high-resolution stamps, 4.1: PTP seconds and fraction (0: no PTP), params);
    end-of-data tag.
    """
    v4 = SUPPORTED_VERSIONS[version] >= (4, 1, 0, 0)
    n = len(bodies)
    st = _frame_struct(v4, n)
    z = (0, 0) if v4 else (0,)
    values: list = [NAT_FRAMEOFDATA, st.size - _HEADER.size, frame_number & 0x7FFFFFFF, *z, *z]
    values += (n, _RIGID_BODY.size * n) if v4 else (n,)
    for body_id, position, quat_xyzw, mean_error, valid in bodies:  # WireBody's order
        values += (body_id, *position, *quat_xyzw, mean_error, 1 if valid else 0)
    values += z
    if v4:
        values += z  # assets
    values += (*z, *z, *z, 0, 0, timestamp, stamp_mid_exposure, stamp_data_received)
    if v4:
        # The precision (PTP) timestamp is 0 without PTP hardware, as Motive sends it;
        # a nonzero one also misled SDK 4.3's Python sample, which reads 4.1 frames
        # with the 3.x suffix and took its params from these bytes.
        values += (stamp_transmit, 0, 0, 0, 0)
    else:
        values += (stamp_transmit, 0, 0)
    return st.pack(*values)


def pack_echo_response(request_payload: bytes, stamp_received: int) -> bytes:
    """NAT_ECHORESPONSE: the client's uint64 stamp back, then ours when it came in.

    The layout is not in OptiTrack's samples; this is what open NatNet clients that
    synchronise clocks by echo (Cristian's algorithm) read: two uint64.
    """
    client_stamp = request_payload[:8].ljust(8, b"\0")
    return pack_packet(NAT_ECHORESPONSE, client_stamp + struct.pack("<Q", stamp_received))


def pack_response(code: int) -> bytes:
    """NAT_RESPONSE with an int32 result (0 ok, nonzero failure)."""
    return pack_packet(NAT_RESPONSE, _INT.pack(code))


def pack_unrecognized() -> bytes:
    """NAT_UNRECOGNIZED_REQUEST, Motive's answer to an unknown message id."""
    return pack_packet(NAT_UNRECOGNIZED_REQUEST, b"")
