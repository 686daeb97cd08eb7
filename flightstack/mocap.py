"""NatNet (OptiTrack Motive) unicast client: mocap frames as typed records.

One UDP socket does everything, as NatNet unicast expects: NAT_CONNECT and the
keep-alives go out from it and Motive sends NAT_FRAMEOFDATA back to it.
:meth:`MocapClient.poll` drains it without blocking and returns the new frames.

Why a thin decoder of our own and not the ``natnet`` PyPI package (0.3), which
the tests use as the independent client of our SITL server:

- its parser raises ``struct.error`` on a truncated or corrupted packet; under
  ``run_async`` that ends its receive thread, under ``update_sync`` it escapes
  into the caller's loop, and nothing is counted;
- it offers callbacks on its own threads (or ``update_sync`` that sends a
  keep-alive before every single datagram) but no non-blocking poll that gives
  each frame its receive time on our clock, which the lockstep loop needs;
- it opens a second, unused data socket in unicast and prints warnings to stdout;
- it does not read NatNet 4.1's precision timestamp (so its frame ``param`` is
  read from the wrong bytes on Motive 3.1).

Decoded: NatNet 3.0 to 4.x (Motive 2.x and 3.x), byte layout as in OptiTrack's
NatNet SDK (PacketClient.cpp, PythonClient NatNetClient.py). Only rigid bodies
are kept; other datasets are parsed past (or skipped by their byte size in 4.1+).

Capture time (HELPERS.md, NatNet): Motive's mid-exposure stamp mapped to our
clock by :class:`ClockSync`, the offset between the two clocks taken from the
least-delayed frame of the last few seconds (``t_receive - stamp_transmit``).
Per frame, ``t_receive - (stamp_transmit - stamp_camera_mid_exposure)`` would
do the same, but a frame that waited in our socket while this process was not
scheduled would then look that much younger, and at 5 m/s 10 ms are 5 cm.
Exact in lockstep, where ``t_receive`` is the tick's sim time and the SITL
stamps sim time.

Frames are checked in sequence by frame number: a gap counts as dropped
frames, a repeated number as a duplicate and an older one as out of order
(both discarded); a large backward jump, or several older frames in a row
(after a corrupted frame number), restarts the sequence (``resets``).
Tracking-invalid bodies are kept with ``tracking_valid = False`` and counted; a
datagram that does not decode is counted as malformed and dropped. Only the
server's address is listened to (its command port, or the data port its server
info announces; others count as ``foreign``), model
definitions only as answers to our requests, and a server info that changes
the NatNet version mid-session is refused. Nothing a sender does can raise out
of :meth:`MocapClient.poll`.

Keep-alives go out from :meth:`MocapClient.poll` once per ``keepalive_interval``
of wall time; after a longer starvation (a caller that did not poll) the client
sends NAT_CONNECT again, since the server may have forgotten it.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import numpy as np

from flightstack.errors import FlightstackError
from planner import frames
from runlog import Message

log = logging.getLogger(__name__)

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

#: Oldest NatNet version decoded: 3.0 brought the high-resolution timestamps.
MIN_VERSION = (3, 0)
#: A backward jump of the frame number larger than this is a server restart.
RESET_GAP = 1000
#: A forward jump larger than this (~1.4 h at 200 Hz) is a new sequence, not drops.
MAX_GAP = 1_000_000
#: This many older frames in a row mean the last accepted number was bogus
#: (a corrupted frame number): follow the stream again.
RESYNC_AFTER = 5
#: Motive's own latency above this is not believed (unsynchronised stamps).
MAX_LATENCY = 1.0
_RESEND = 0.25  # s, wall: connect and model-definition requests are retried
_MAX_DATAGRAMS_PER_POLL = 10_000


class MocapError(FlightstackError):
    """The motion-capture server cannot be reached or speaks what we cannot decode."""


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class RigidBodyPose:
    """One rigid body of one frame, in our frame (Z up), q = (w, x, y, z)."""

    id: int
    name: str
    p: np.ndarray
    q: np.ndarray
    tracking_valid: bool
    mean_error: float


@dataclass(frozen=True)
class MocapFrame:
    """One NatNet frame: capture and receive time on our clock, bodies by name."""

    frame_number: int
    t_capture: float
    t_receive: float
    bodies: dict[str, RigidBodyPose]

    def log_records(self) -> list[tuple[str, MocapBody]]:
        """``(topic, message)`` per body for the run log (``/mocap/<body>``)."""
        of = MocapBody.of
        return [(_topic(name), of(self, b)) for name, b in self.bodies.items()]


_TOPICS: dict[str, str] = {}


def _topic(body: str) -> str:
    """``/mocap/<body>``, made once per body name (this runs for every body of every frame)."""
    topic = _TOPICS.get(body)
    if topic is None:
        topic = _TOPICS[body] = f"/mocap/{body}"
    return topic


@dataclass
class MocapBody(Message):
    """Run-log record of one received rigid body (topic ``/mocap/<body>``)."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.MocapBody"
    body: str
    id: int
    frame_number: int
    t_capture: float = field(metadata={"unit": "s", "description": "capture time, our clock"})
    t_receive: float = field(metadata={"unit": "s", "description": "receive time, our clock"})
    p: list[float] = field(metadata={"unit": "m", "description": "position, our frame"})
    q: list[float] = field(metadata={"description": "attitude quaternion (w, x, y, z)"})
    tracking_valid: bool
    mean_error: float = field(metadata={"unit": "m", "description": "Motive mean marker error"})

    @classmethod
    def of(cls, frame: MocapFrame, pose: RigidBodyPose) -> MocapBody:
        # positional, in field order: body, id, frame_number, t_capture, t_receive, p, q,
        # tracking_valid, mean_error (by keyword the call costs twice as much)
        return cls(
            pose.name,
            pose.id,
            frame.frame_number,
            frame.t_capture,
            frame.t_receive,
            pose.p.tolist(),
            pose.q.tolist(),
            pose.tracking_valid,
            pose.mean_error,
        )


@dataclass(frozen=True)
class ServerInfo:
    """NAT_SERVERINFO: application, its version and the NatNet version it streams."""

    app_name: str
    app_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    clock_frequency: int
    data_port: int = 0  # the server's data port (NatNet 3.0+), 0 when not sent


# --------------------------------------------------------------------------- decoding


class _Malformed(ValueError):
    """The datagram does not decode."""


class _Reader:
    """Little-endian cursor over a payload; every overrun is :class:`_Malformed`."""

    def __init__(self, data: bytes, offset: int = 0) -> None:
        self.data = data
        self.pos = offset

    def take(self, fmt: struct.Struct) -> tuple:
        if self.pos + fmt.size > len(self.data):
            raise _Malformed(f"truncated at byte {self.pos}")
        values = fmt.unpack_from(self.data, self.pos)
        self.pos += fmt.size
        return values

    def i32(self) -> int:
        return self.take(_I32)[0]

    def count(self, limit: int = 100_000) -> int:
        n = self.i32()
        if not 0 <= n <= limit:
            raise _Malformed(f"count {n} at byte {self.pos - 4}")
        return n

    def skip(self, n: int) -> None:
        if n < 0 or self.pos + n > len(self.data):
            raise _Malformed(f"cannot skip {n} bytes at byte {self.pos}")
        self.pos += n

    def string(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise _Malformed(f"unterminated string at byte {self.pos}")
        text = self.data[self.pos : end].decode("utf-8", errors="replace")
        self.pos = end + 1
        return text


_HEADER = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_RB = struct.Struct("<i3f4ffh")
_SUFFIX_TIMES = struct.Struct("<IIdQQQ")
_SERVER_INFO = struct.Struct("<256s4B4B")
_SERVER_CLOCK = struct.Struct("<Q")
_SERVER_DATA_PORT = struct.Struct("<H")
_PARAMS = struct.Struct("<h")


def _packet(message_id: int, payload: bytes = b"") -> bytes:
    return _HEADER.pack(message_id, len(payload)) + payload


def decode_server_info(payload: bytes) -> ServerInfo:
    """NAT_SERVERINFO payload (sSender, plus the clock frequency from NatNet 3.0)."""
    r = _Reader(payload)
    name, *versions = r.take(_SERVER_INFO)
    app = name.split(b"\0", 1)[0].decode("utf-8", errors="replace")
    natnet = tuple(versions[4:])
    clock = data_port = 0
    if natnet[:2] >= MIN_VERSION and r.pos + 8 <= len(payload):
        clock = r.take(_SERVER_CLOCK)[0]
        if r.pos + 2 <= len(payload):
            data_port = r.take(_SERVER_DATA_PORT)[0]
    return ServerInfo(app, tuple(versions[:4]), natnet, clock, data_port)  # type: ignore[arg-type]


def decode_model_def(payload: bytes, version: tuple[int, ...]) -> dict[int, str]:
    """Rigid-body names by id from NAT_MODELDEF (other descriptions are parsed past).

    Without per-dataset sizes (before 4.1) an unknown description type ends the
    parse; the names read so far are kept.
    """
    v = version[:2]
    sized = v >= (4, 1)
    r = _Reader(payload)
    names: dict[int, str] = {}
    for _ in range(r.count()):
        kind = r.i32()
        end = None
        if sized:
            size = r.count(len(payload))
            end = r.pos + size
            if end > len(payload):
                raise _Malformed("dataset overruns the packet")
        if kind == 1:
            start = r.pos
            name, body_id = r.string(), r.i32()
            names[body_id] = name
            if end is None:
                r.pos = start
                _skip_rigid_body_description(r, v)
        elif end is None:
            if not _skip_description(r, kind, v):
                break
        if end is not None:
            r.pos = end
    return names


def _skip_rigid_body_description(r: _Reader, v: tuple[int, ...]) -> None:
    r.string()
    r.skip(4 + 4 + 12)  # id, parent id, offset
    n = r.count()
    r.skip(n * (12 + 4))  # marker offsets, active labels
    if v >= (4, 0):
        for _ in range(n):
            r.string()


def _skip_description(r: _Reader, kind: int, v: tuple[int, ...]) -> bool:
    """Parse past one unsized description; False for a type we do not know."""
    if kind == 0:  # marker set
        r.string()
        for _ in range(r.count()):
            r.string()
    elif kind == 2:  # skeleton
        r.string()
        r.skip(4)
        for _ in range(r.count()):
            _skip_rigid_body_description(r, v)
    elif kind == 3:  # force plate
        r.skip(4)
        r.string()
        r.skip(4 * (2 + 3 + 144 + 12 + 2))
        for _ in range(r.count()):
            r.string()
    elif kind == 4:  # device
        r.skip(4)
        r.string()
        r.string()
        r.skip(8)
        for _ in range(r.count()):
            r.string()
    elif kind == 5:  # camera
        r.string()
        r.skip(28)
    else:
        return False
    return True


class _RawBody(NamedTuple):
    body_id: int
    position: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float]
    mean_error: float
    tracking_valid: bool


class _RawFrame(NamedTuple):
    frame_number: int
    bodies: list[_RawBody]
    timestamp: float
    stamp_mid_exposure: int
    stamp_data_received: int
    stamp_transmit: int
    models_changed: bool = False


# decode_frame runs for every frame (200 Hz and more): plain offsets into the payload
# and these helpers instead of a _Reader, whose method calls were most of its cost.


def _count(data: bytes, pos: int, limit: int = 100_000) -> int:
    if pos + 4 > len(data):
        raise _Malformed(f"truncated at byte {pos}")
    (n,) = _I32.unpack_from(data, pos)
    if not 0 <= n <= limit:
        raise _Malformed(f"count {n} at byte {pos}")
    return n


def _skip(data: bytes, pos: int, n: int) -> int:
    if n < 0 or pos + n > len(data):
        raise _Malformed(f"cannot skip {n} bytes at byte {pos}")
    return pos + n


def _dataset(data: bytes, pos: int, sized: bool) -> tuple[int, int, int | None]:
    """A dataset's count, the position after its header and, when sized (NatNet 4.1+),
    its end: ``(n, pos, end)``."""
    n = _count(data, pos)
    if not sized:
        return n, pos + 4, None
    nbytes = _count(data, pos + 4, len(data))
    pos += 8
    if pos + nbytes > len(data):
        raise _Malformed("dataset overruns the packet")
    return n, pos, pos + nbytes


def _skip_channels(data: bytes, pos: int, n: int) -> int:
    """Force plates or devices without a byte size: id, channels of frames of floats."""
    for _ in range(n):
        pos = _skip(data, pos, 4)
        channels = _count(data, pos)
        pos += 4
        for _ in range(channels):
            pos = _skip(data, pos + 4, 4 * _count(data, pos))
    return pos


# The frame's parts as the client takes them: (frame_number, bodies, timestamp,
# stamp_mid_exposure, stamp_data_received, stamp_transmit, models_changed), each body
# the tuple _RB unpacks (id, x, y, z, qx, qy, qz, qw, mean_error, params). decode_frame
# wraps them in _RawFrame and _RawBody; the client reads them as they are (named tuples
# per body and frame were a tenth of its cost per frame).
#: Runs of empty datasets (count, and byte size from 4.1): 2 or 4 and 5 of them.
_ZEROS = {n: bytes(n) for n in (2 * 4, 2 * 8, 4 * 4, 5 * 8)}


def _common_layout(
    payload: bytes, sized: bool, precision_stamp: bool, start: int = 0
) -> tuple[int, int, int] | None:
    """Where the common frame (rigid bodies, every other dataset empty: Motive streaming
    rigid bodies only, our SITL) keeps its parts, the payload starting at ``start``:
    (first body byte, end of the bodies, the timestamps); None for any other frame."""
    empty = 8 if sized else 4  # an empty dataset: count 0 (and byte size 0)
    pos = start + 4 + 2 * empty  # frame number, marker sets, legacy unlabeled markers
    size = len(payload)
    if size < pos + empty or payload[start + 4 : pos] != _ZEROS[2 * empty]:
        return None
    (n,) = _I32.unpack_from(payload, pos)
    pos += 4
    if sized:
        (nbytes,) = _I32.unpack_from(payload, pos)
        pos += 4
        if nbytes != n * _RB.size:
            return None
    stop = pos + n * _RB.size
    # skeletons, (assets,) labeled markers, force plates, devices
    tail = (5 if sized else 4) * empty
    end = stop + tail + _SUFFIX_TIMES.size + (8 if precision_stamp else 0) + _PARAMS.size
    if not 0 <= n <= 100_000 or end > size or payload[stop : stop + tail] != _ZEROS[tail]:
        return None
    return pos, stop, stop + tail


def _rigid_bodies_only(payload: bytes, sized: bool, precision_stamp: bool) -> tuple | None:
    """The common frame (see :func:`_common_layout`) read at fixed offsets; None for
    anything else."""
    layout = _common_layout(payload, sized, precision_stamp)
    if layout is None:
        return None
    pos, stop, times = layout
    bodies = list(_RB.iter_unpack(payload[pos:stop]))
    _tc, _tcs, timestamp, mid, received, transmit = _SUFFIX_TIMES.unpack_from(payload, times)
    end = times + _SUFFIX_TIMES.size + (8 if precision_stamp else 0)
    (params,) = _PARAMS.unpack_from(payload, end)
    (frame_number,) = _I32.unpack_from(payload, 0)
    return frame_number, bodies, timestamp, mid, received, transmit, bool(params & 0x02)


#: the transmit stamp's place in the timestamps (after timecode, subframe, timestamp,
#: mid-exposure and data-received stamps)
_TRANSMIT_AT = _SUFFIX_TIMES.size - 8
_U64 = struct.Struct("<Q")


def _on_the_ms_grid(stamp: int, freq: int) -> float:
    """A stamp in ticks of ``freq`` Hz as whole milliseconds in seconds: the lockstep
    tick markers' ``time_boot_ms / 1000``, the very same float for the same tick."""
    return (stamp * 1000 + freq // 2) // freq / 1000.0


def _raw_frame(parts: tuple) -> _RawFrame:
    number, bodies, *times = parts
    return _RawFrame(
        number,
        [
            _RawBody(bid, (x, y, z), (qx, qy, qz, qw), err, bool(params & 0x01))
            for bid, x, y, z, qx, qy, qz, qw, err, params in bodies
        ],
        *times,
    )


def _decode_rigid_bodies_only(
    payload: bytes, sized: bool, precision_stamp: bool
) -> _RawFrame | None:
    """:func:`_rigid_bodies_only` as a :class:`_RawFrame` (None for other frames)."""
    parts = _rigid_bodies_only(payload, sized, precision_stamp)
    return None if parts is None else _raw_frame(parts)


def decode_frame(payload: bytes, version: tuple[int, ...]) -> _RawFrame:
    """NAT_FRAMEOFDATA payload (NatNet >= 3.0), rigid bodies and timestamps."""
    return _raw_frame(_frame_parts(payload, version[:2] >= (4, 1)))


def _frame_parts(payload: bytes, sized: bool) -> tuple:
    """The parts of a NAT_FRAMEOFDATA payload; ``sized``: NatNet 4.1+ (dataset sizes)."""
    # the precision timestamp came with 4.1 (PacketClient.cpp of SDK 4.0 has none)
    common = _rigid_bodies_only(payload, sized, sized)
    if common is not None:
        return common
    if len(payload) < 4:
        raise _Malformed("truncated at byte 0")
    (frame_number,) = _I32.unpack_from(payload, 0)
    n, pos, end = _dataset(payload, 4, sized)  # marker sets: name, positions
    if end is not None:
        pos = end
    else:
        for _ in range(n):
            pos = payload.find(b"\0", pos) + 1
            if pos == 0:
                raise _Malformed("unterminated string")
            pos = _skip(payload, pos + 4, 12 * _count(payload, pos))
    n, pos, end = _dataset(payload, pos, sized)  # legacy unlabeled markers
    pos = end if end is not None else _skip(payload, pos, 12 * n)
    n, pos, end = _dataset(payload, pos, sized)  # rigid bodies
    stop = _skip(payload, pos, n * _RB.size)
    bodies = list(_RB.iter_unpack(payload[pos:stop]))
    pos = end if end is not None else stop
    n, pos, end = _dataset(payload, pos, sized)  # skeletons: id, rigid bodies
    if end is not None:
        pos = end
    else:
        for _ in range(n):
            pos = _skip(payload, pos, 4)
            pos = _skip(payload, pos + 4, _RB.size * _count(payload, pos))
    if sized:  # assets (4.1+)
        pos = _dataset(payload, pos, sized)[2]
    n, pos, end = _dataset(payload, pos, sized)  # labeled markers: id, pos, size, params, res.
    pos = end if end is not None else _skip(payload, pos, 26 * n)
    for _ in range(2):  # force plates, devices
        n, pos, end = _dataset(payload, pos, sized)
        pos = end if end is not None else _skip_channels(payload, pos, n)
    if pos + _SUFFIX_TIMES.size > len(payload):
        raise _Malformed(f"truncated at byte {pos}")
    _tc, _tcs, timestamp, mid, received, transmit = _SUFFIX_TIMES.unpack_from(payload, pos)
    pos += _SUFFIX_TIMES.size
    if sized:
        pos = _skip(payload, pos, 8)  # precision timestamp (s, fraction), 4.1+
    if pos + _PARAMS.size > len(payload):
        raise _Malformed(f"truncated at byte {pos}")
    (params,) = _PARAMS.unpack_from(payload, pos)
    return frame_number, bodies, timestamp, mid, received, transmit, bool(params & 0x02)


# --------------------------------------------------------------------------- client


def parse_address(text: str, default_port: int = 1510) -> tuple[str, int]:
    """``"host:port"`` (or ``"host"``) as in ``--natnet`` and ``[mocap] server``."""
    host, sep, port = text.strip().rpartition(":")
    if not sep:
        host, port = port, str(default_port)
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not host or not 0 < number < 65536:
        raise MocapError(f"mocap server {text!r} must be host:port with a port in 1..65535")
    return host, number


class ClockSync:
    """Our clock minus Motive's, as the running minimum of ``t_receive - t_transmit``.

    Each frame's sample is the true offset plus that frame's delivery delay
    (network, and time spent in our socket buffer), which is never negative; the
    minimum over ``window_s`` is the offset plus the smallest delay seen, and a
    window of seconds follows the slow drift of two crystal clocks.
    """

    #: s: an offset that moves this much from one frame to the next is a step (every
    #: later capture time moves with it); the first ``SETTLE_FRAMES`` settle it
    STEP_S = 0.0005
    SETTLE_FRAMES = 50

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._q: deque[tuple[float, float]] = deque()  # (t_receive, sample), samples increasing
        self._last: float | None = None
        self._n = 0
        self.steps = 0  # steps of the offset since the start (see STEP_S)
        self.last_step_s = 0.0

    def offset(self, t_receive: float, t_transmit: float) -> float:
        sample = t_receive - t_transmit
        q = self._q
        while q and q[-1][1] >= sample:
            q.pop()
        q.append((t_receive, sample))
        while q[0][0] < t_receive - self.window_s:
            q.popleft()
        out = q[0][1]
        last, self._last = self._last, out
        self._n += 1
        if last is not None and self._n > self.SETTLE_FRAMES and abs(out - last) > self.STEP_S:
            self.steps += 1
            self.last_step_s = out - last
        return out

    def reset(self) -> None:
        """Forget the offset (the server restarted its clock)."""
        self._q.clear()
        self._last, self._n = None, 0


class MocapClient:
    """Unicast NatNet client on one non-blocking UDP socket.

    ``now`` is the flight stack's clock (sim time in lockstep); keep-alives and
    connect retries run on the wall clock, which is what the server's client
    timeout measures.
    """

    def __init__(
        self,
        server: tuple[str, int] = ("127.0.0.1", 1510),
        now: Callable[[], float] = time.monotonic,
        up_axis: str = "z",
        keepalive_interval: float = 1.0,
        lockstep: bool = False,
    ) -> None:
        if up_axis not in ("z", "y"):
            raise MocapError(f"mocap up_axis = {up_axis!r} must be 'z' or 'y'")
        host, port = server
        try:
            ip = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
        except (OSError, IndexError) as exc:
            raise MocapError(f"mocap server {host}:{port}: cannot resolve: {exc}") from None
        self._server = (ip, int(port))
        self._now = now
        self._yup = up_axis == "y"
        self._keepalive_interval = keepalive_interval
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # Room for a second or more of frames when a caller is slow to poll
        # (the kernel caps it at net.core.rmem_max).
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self._sock.bind(("127.0.0.1" if ip.startswith("127.") else "0.0.0.0", 0))
        self._sock.setblocking(False)
        # poll() receives into this buffer and copies out each datagram: recvfrom(65536)
        # allocates 64 KiB per call (and per empty socket), ~40 % of its cost here
        self._view = memoryview(bytearray(65536))
        self._info: ServerInfo | None = None
        self._names: dict[int, str] | None = None
        self._last_number: int | None = None
        self._behind = 0  # consecutive frames older than the last accepted one
        self._sync = ClockSync()
        self._last_keepalive = time.monotonic()
        self._last_modeldef_request = -math.inf
        self._modeldef_wanted = False
        self._connected = False
        self._pending: list[MocapFrame] = []
        self._lockstep = lockstep
        # lockstep: what came before its tick, in arrival order: (due, datagram and
        # sender, or the frame when it was decoded to learn that)
        self._held: deque[tuple[float, tuple[bytes, tuple] | MocapFrame]] = deque()
        self._stats = dict.fromkeys(
            (
                "datagrams",
                "frames",
                "dropped",
                "duplicates",
                "out_of_order",
                "resets",
                "invalid",
                "bad_values",
                "malformed",
                "foreign",
                "unknown_bodies",
                "no_stamps",
                "before_connect",
                "other",
                "socket_errors",
                "keepalives_sent",
                "reconnects",
                "held",
                "ahead",
            ),
            0,
        )

    # ------------------------------------------------------------------ API

    @property
    def server_info(self) -> ServerInfo | None:
        return self._info

    @property
    def lockstep(self) -> bool:
        """Frames are due at the tick of their transmit stamp (see :meth:`poll`)."""
        return self._lockstep

    @property
    def body_names(self) -> dict[int, str]:
        """Rigid-body names by id, from the server's model definitions."""
        return dict(self._names or {})

    @property
    def stats(self) -> dict[str, int]:
        """Counters: frames, dropped, duplicates, out_of_order, invalid, malformed, ...,
        and ``clock_steps`` (:attr:`clock_steps`)."""
        return dict(self._stats, clock_steps=self._sync.steps)

    @property
    def clock_steps(self) -> tuple[int, float]:
        """Steps of the clock offset to the server (every later capture time moved by
        more than ``ClockSync.STEP_S`` at once), and the last one's size (s)."""
        return self._sync.steps, self._sync.last_step_s

    @property
    def local_address(self) -> tuple[str, int]:
        host, port = self._sock.getsockname()[:2]
        return host, port

    def fileno(self) -> int:
        """The socket, for a caller's ``select``."""
        return self._sock.fileno()

    def connect(self, timeout: float = 5.0) -> ServerInfo:
        """NAT_CONNECT, wait for NAT_SERVERINFO, then fetch the model definitions.

        Raises :class:`MocapError` if no server answers within ``timeout`` (wall s)
        or it streams a NatNet version older than 3.0.
        """
        deadline = time.monotonic() + timeout
        where = f"{self._server[0]}:{self._server[1]}"
        self._await(lambda: self._info is not None, NAT_CONNECT, b"Ping\0", deadline)
        if self._info is None:
            raise MocapError(f"no NatNet server answered at {where} within {timeout:g} s")
        if self._info.natnet_version[:2] < MIN_VERSION:
            version = ".".join(map(str, self._info.natnet_version))
            raise MocapError(f"NatNet server at {where} speaks NatNet {version}; need >= 3.0")
        self._await(lambda: self._names is not None, NAT_REQUEST_MODELDEF, b"", deadline)
        if self._names is None:
            raise MocapError(f"NatNet server at {where} sent no model definitions")
        self._connected = True
        self._last_keepalive = time.monotonic()
        log.info(
            "mocap: %s NatNet %s, bodies %s",
            self._info.app_name,
            ".".join(map(str, self._info.natnet_version)),
            self._names,
        )
        return self._info

    def poll(self, ahead: float | None = None) -> list[MocapFrame]:
        """Frames received since the last call, oldest first; never blocks.

        Lockstep (``lockstep=True``): a frame is due at the tick of its transmit stamp,
        its receive time; one that came before that tick's marker (a SITL sends frames
        as soon as it knows them) is held back until ``now`` reaches it, or until
        ``ahead`` does (a loop that waits for the marker of tick ``ahead`` takes that
        tick's frames into its estimator meanwhile, in the same order as at the tick;
        frames of the tick after it, sent once that marker is out, stay held)."""
        self._keepalive()
        out, self._pending = self._pending, []
        lockstep, held = self._lockstep, self._held
        now = self._now()
        if lockstep:
            limit = (now if ahead is None else max(now, ahead)) + 1e-9
            while held and held[0][0] <= limit:  # due now: decoded in arrival order
                item = held.popleft()[1]
                frame = item if type(item) is MocapFrame else self._handle(*item, now)
                if frame is not None:
                    out.append(frame)
        recv_into, view = self._sock.recvfrom_into, self._view
        # Real time: each datagram's receive time read after it is read. One time for
        # the whole poll would stamp a frame that came while this process was held
        # up inside the poll as received before it was sent, and ClockSync's minimum
        # then shifts every capture time of the next seconds by that much (at 5 m/s
        # 3 ms are 15 mm: the vehicle filter rejected frames until it reset).
        clock = None if lockstep else self._now
        for _ in range(_MAX_DATAGRAMS_PER_POLL):
            try:
                n, addr = recv_into(view)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable while the server is down
                self._stats["socket_errors"] += 1
                break
            data = bytes(view[:n])
            if lockstep:
                # A frame before its tick is kept as it came, decoded when it is taken:
                # in lockstep a SITL sends it while the loop computes its setpoint.
                due = self._due_in_place(data)
                if held or due > limit:  # and all after it: datagrams stay in order
                    held.append((due, (data, addr)))
                    self._stats["held"] += due > limit
                    continue
            frame = self._handle(data, addr, now if clock is None else clock())
            if frame is None:
                continue
            if lockstep and frame.t_receive > limit:  # a frame of another layout
                held.append((frame.t_receive, frame))
                self._stats["held"] += 1
                continue
            out.append(frame)
        if ahead is not None and out and out[-1].t_receive > now + 1e-9:
            self._stats["ahead"] += sum(f.t_receive > now + 1e-9 for f in out)
        return out

    def _due_in_place(self, data: bytes) -> float:
        """Lockstep: the tick a common NAT_FRAMEOFDATA datagram is due at, from its
        transmit stamp read in place (as :meth:`_due_time` makes it from the decoded
        frame); -inf for anything else (decoded at once, as it comes)."""
        info = self._info
        if info is None or len(data) < 8 or data[0] != NAT_FRAMEOFDATA or data[1] != 0:
            return -math.inf
        sized = info.natnet_version[:2] >= (4, 1)
        layout = _common_layout(data, sized, sized, start=_HEADER.size)
        freq = info.clock_frequency
        if layout is None or freq <= 0:
            return -math.inf
        (transmit,) = _U64.unpack_from(data, layout[2] + _TRANSMIT_AT)
        return _on_the_ms_grid(transmit, freq) if transmit else -math.inf

    def close(self) -> None:
        """Tell the server we are leaving and close the socket."""
        if self._sock.fileno() >= 0:
            self._send(NAT_DISCONNECT)
            self._sock.close()

    def __enter__(self) -> MocapClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _send(self, message_id: int, payload: bytes = b"") -> None:
        try:
            self._sock.sendto(_packet(message_id, payload), self._server)
        except OSError:
            self._stats["socket_errors"] += 1

    def _await(self, done: Callable[[], bool], request: int, payload: bytes, deadline: float):
        next_send = 0.0
        while not done():
            t = time.monotonic()
            if t >= deadline:
                return
            if t >= next_send:
                self._modeldef_wanted |= request == NAT_REQUEST_MODELDEF
                self._send(request, payload)
                next_send = t + _RESEND
            ready, _, _ = select.select(
                [self._sock], [], [], max(0.0, min(deadline, next_send) - t)
            )
            if ready:
                self._drain_into_pending()

    def _drain_into_pending(self) -> None:
        while True:
            try:
                data, addr = self._sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._stats["socket_errors"] += 1
                return
            frame = self._handle(data, addr, self._now())
            if frame is not None:
                self._pending.append(frame)

    def _keepalive(self) -> None:
        if not self._connected:
            return
        t = time.monotonic()
        since = t - self._last_keepalive
        if since < self._keepalive_interval:
            return
        self._last_keepalive = t
        if since > 3.0 * self._keepalive_interval:
            # We were not polled for a while: the server may have forgotten us.
            self._stats["reconnects"] += 1
            self._send(NAT_CONNECT, b"Ping\0")
        else:
            self._stats["keepalives_sent"] += 1
            self._send(NAT_KEEPALIVE)

    def _from_data_port(self, addr: tuple) -> bool:
        """From the server's data port (as announced in its server info)?

        Which of its two ports Motive sends unicast frames from is not
        documented; both belong to the server.
        """
        info = self._info
        return (
            info is not None
            and info.data_port != 0
            and addr[0] == self._server[0]
            and addr[1] == info.data_port
        )

    def _handle(self, data: bytes, addr: tuple, t_receive: float) -> MocapFrame | None:
        self._stats["datagrams"] += 1
        server = self._server
        if addr != server and (addr[0], addr[1]) != server and not self._from_data_port(addr):
            self._stats["foreign"] += 1
            return None
        try:
            if len(data) < _HEADER.size:
                raise _Malformed("no header")
            message_id, size = _HEADER.unpack_from(data)
            if size > len(data) - _HEADER.size:
                raise _Malformed(f"header says {size} bytes, got {len(data) - 4}")
            payload = data[_HEADER.size : _HEADER.size + size]  # as the SDK, ignore the rest
            if message_id == NAT_FRAMEOFDATA:
                return self._on_frame(payload, t_receive)
            if message_id == NAT_SERVERINFO:
                info = decode_server_info(payload)
                if self._connected and info.natnet_version != self._info.natnet_version:
                    # A corrupted or foreign answer must not switch our decoder.
                    raise _Malformed(f"server info changed the version to {info.natnet_version}")
                self._info = info
            elif message_id == NAT_MODELDEF:
                if self._info is None or not self._modeldef_wanted:
                    # Only answers to our requests: a stray packet must not rename bodies.
                    self._stats["other"] += 1
                else:
                    self._names = decode_model_def(payload, self._info.natnet_version)
                    self._modeldef_wanted = False
            elif message_id in (NAT_RESPONSE, NAT_MESSAGESTRING, NAT_UNRECOGNIZED_REQUEST):
                self._stats["other"] += 1
            else:
                raise _Malformed(f"unknown message id {message_id}")
        except (_Malformed, struct.error, UnicodeError) as exc:
            self._stats["malformed"] += 1
            log.debug("mocap: dropped malformed datagram: %s", exc)
        return None

    def _on_frame(self, payload: bytes, t_receive: float) -> MocapFrame | None:
        info = self._info
        if info is None or self._names is None:
            self._stats["before_connect"] += 1
            return None
        number, bodies, _timestamp, mid, received, transmit, models_changed = _frame_parts(
            payload, info.natnet_version[:2] >= (4, 1)
        )
        if self._last_number is not None:
            step = number - self._last_number
            if step == 0:
                self._stats["duplicates"] += 1
                return None
            if step < 0:
                self._behind += 1
                if step > -RESET_GAP and self._behind < RESYNC_AFTER:
                    self._stats["out_of_order"] += 1
                    return None
                self._stats["resets"] += 1
                self._sync.reset()
            elif step > MAX_GAP:
                self._stats["resets"] += 1
                self._sync.reset()
            elif step > 1:
                self._stats["dropped"] += step - 1
        self._last_number = number
        self._behind = 0
        self._stats["frames"] += 1
        if models_changed:  # Motive's "tracked model list changed" flag
            self._request_modeldef()
        if self._lockstep:
            t_receive = self._due_time(transmit, t_receive)
        t_capture = self._capture_time(mid, received, transmit, t_receive)
        poses: dict[str, RigidBodyPose] = {}
        for b in bodies:
            pose = self._pose(b)
            poses[pose.name] = pose
        return MocapFrame(number, t_capture, t_receive, poses)

    def _due_time(self, transmit: int, now: float) -> float:
        """Lockstep: the tick a frame is due at, its transmit stamp on the tick markers'
        millisecond grid (``time_boot_ms / 1000``, the clock's own numbers), if later
        than ``now`` (a frame sent ahead), else ``now``."""
        freq = self._info.clock_frequency if self._info else 0
        if freq <= 0 or not transmit:
            return now
        due = _on_the_ms_grid(transmit, freq)
        return due if due > now else now

    def _capture_time(self, mid: int, received: int, transmit: int, t_receive: float) -> float:
        """Motive's capture stamp (mid-exposure, else data received) on our clock (the
        receive time if unusable)."""
        freq = self._info.clock_frequency if self._info else 0
        if freq > 0 and transmit:
            for stamp in (mid, received):
                latency = (transmit - stamp) / freq
                if 0.0 <= latency <= MAX_LATENCY:
                    return stamp / freq + self._sync.offset(t_receive, transmit / freq)
        self._stats["no_stamps"] += 1
        return t_receive

    def _pose(self, b: tuple) -> RigidBodyPose:
        """One body of :func:`_frame_parts` (the tuple ``_RB`` unpacks) as a pose."""
        body_id, x, y, z, qx, qy, qz, qw, mean_error, params = b
        name = (self._names or {}).get(body_id)
        if name is None:
            self._stats["unknown_bodies"] += 1
            name = f"rigid_body_{body_id}"
            self._request_modeldef()
        valid = bool(params & 0x01)
        if valid:
            # Plain floats: this runs for every body of every frame.
            norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            finite = math.isfinite(x + y + z) and math.isfinite(norm)
            if not (finite and abs(norm - 1.0) < 1e-3):
                self._stats["bad_values"] += 1
                valid = False
        if valid:
            p = np.array([x, y, z])
            q = np.array([qw / norm, qx / norm, qy / norm, qz / norm])
            if self._yup:
                p, q = frames.vec_from_motive_yup(p), frames.quat_from_motive_yup(q)
        else:
            self._stats["invalid"] += 1
            p, q = np.array([x, y, z]), np.array([qw, qx, qy, qz])
        err = float(mean_error) if math.isfinite(mean_error) else math.nan
        return RigidBodyPose(body_id, name, p, q, valid, err)

    def _request_modeldef(self) -> None:
        t = time.monotonic()
        if t - self._last_modeldef_request >= 1.0:
            self._last_modeldef_request = t
            self._modeldef_wanted = True
            self._send(NAT_REQUEST_MODELDEF)
