"""One MAVLink 2 link of the vehicle: a UDP socket, the codec, input hygiene, link faults.

URLs as PX4 and pymavlink spell them: ``udpout:HOST:PORT`` sends to HOST:PORT from an
ephemeral local port (PX4 SITL's offboard link to 14540, the client listens with
``udpin``); ``udpin:HOST:PORT`` binds HOST:PORT and answers whoever spoke last.

Every datagram is split into frames by their own length fields, so a truncated or
corrupted frame costs only itself; each bad thing is counted in :attr:`stats` and
dropped, never raised: random bytes, truncated frames, CRC errors, MAVLink 1 frames,
unknown message ids, and (with signing on) unsigned or badly signed frames.
Messages for another system or component are dropped by :meth:`target_ok`.
Unsigned frames are made, and a client's per-tick ones decoded, by hand from
pymavlink's tables (:mod:`mavwire`, shared with the flight stack); the rest, signing
included, by pymavlink.

Incoming datagrams go through the ``up`` direction of the link's faults and
outgoing ones through ``down``, both in the caller's clock (sim time in lockstep);
:meth:`send_now` bypasses the faults (the lockstep tick marker).
"""

from __future__ import annotations

import contextlib
import logging
import socket
import time
from collections import Counter
from functools import partial

from pymavlink.dialects.v20 import common as mavlink2

from mavwire import LAYOUTS, MAGIC_V1, MAGIC_V2, SIGNING_EPOCH, decode_frame, pack_frame
from sitl.errors import SitlError
from sitl.link_faults import FaultyLink

log = logging.getLogger(__name__)

MSG_ID_SET_ATTITUDE_TARGET = mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET
MAX_DATAGRAM = 1400  # bytes of frames packed into one outgoing datagram (one Ethernet MTU)


def parse_url(url: str) -> tuple[str, str, int]:
    """``udpout:HOST:PORT`` / ``udpin:HOST:PORT`` -> (kind, host, port); SitlError if malformed."""
    parts = url.split(":")
    if len(parts) != 3 or parts[0] not in ("udpout", "udpin"):
        raise SitlError(f"MAVLink URL {url!r} must be udpout:HOST:PORT or udpin:HOST:PORT")
    try:
        port = int(parts[2])
    except ValueError:
        raise SitlError(f"MAVLink URL {url!r}: port {parts[2]!r} is not a number") from None
    if not (0 <= port <= 65535) or (parts[0] == "udpout" and port == 0):
        raise SitlError(f"MAVLink URL {url!r}: port {port} is out of range")
    return parts[0], parts[1] or "127.0.0.1", port


def offset_url(url: str, i: int) -> str:
    """The URL of vehicle ``i`` (0-based): the port plus ``i`` (PX4: 14540, 14541, ...)."""
    kind, host, port = parse_url(url)
    return f"{kind}:{host}:{port + i if port else 0}"


def peek_setpoint_ms(data: bytes) -> list[int]:
    """``time_boot_ms`` of every SET_ATTITUDE_TARGET frame in a raw datagram (no CRC check).

    The lockstep clock counts setpoints as they arrive, before the emulated link may
    drop or delay them (a dropped setpoint counts as received).
    """
    out = []
    i, n = 0, len(data)
    while i + 12 <= n and data[i] == MAGIC_V2:
        plen = data[i + 1]
        size = 12 + plen + (13 if data[i + 2] & 1 else 0)
        msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        if msgid == MSG_ID_SET_ATTITUDE_TARGET and plen >= 4:
            out.append(int.from_bytes(data[i + 10 : i + 14], "little"))
        i += size
    return out


#: Message types decoded by hand (``mavwire`` layouts): the per-tick setpoint and what a
#: client under motion capture streams at tens of Hz (external vision) and its heartbeat.
_FAST = {
    cls.id: LAYOUTS[cls.id]
    for cls in (
        mavlink2.MAVLink_set_attitude_target_message,
        mavlink2.MAVLink_odometry_message,
        mavlink2.MAVLink_vision_position_estimate_message,
        mavlink2.MAVLink_heartbeat_message,
    )
}
_Header = mavlink2.MAVLink_header


def _decode_fast(frame: bytearray) -> mavlink2.MAVLink_message | None:
    """An unsigned MAVLink 2 frame of one of the ``_FAST`` types decoded as
    ``MAVLink.decode`` does: the same message object, header, payload, CRC and buffer
    (a test compares), at a third of the cost. None for anything else, including a bad
    CRC: pymavlink's decode then says what is wrong."""
    got = decode_frame(frame, _FAST)
    if got is None:
        return None
    layout, values = got
    # layout.message(values), inlined: this runs for every setpoint
    msg = layout.cls(*[values[i] if k == 1 else list(values[i : i + k]) for i, k in layout.args])
    msg._signed = False
    msg._msgbuf = frame
    msg._payload = frame[6:-2]  # sic: pymavlink's offset
    msg._crc = frame[-2] | (frame[-1] << 8)
    msg._header = _Header(msg.id, frame[2], frame[3], frame[1], frame[4], frame[5], frame[6])
    return msg


class _NullFile:
    def write(self, _data: bytes) -> None:
        pass


class MavlinkEndpoint:
    """A vehicle's UDP MAVLink 2 link (see the module docstring)."""

    def __init__(
        self,
        url: str,
        sysid: int,
        *,
        compid: int = 1,
        link: FaultyLink,
        signing_key: bytes | None = None,
        name: str = "offboard",
    ) -> None:
        self.url = url
        self.name = name
        self.sysid = sysid
        self.compid = compid
        self.link = link
        kind, host, port = parse_url(url)
        self._fixed_peer = kind == "udpout"
        self.peer: tuple[str, int] | None = (host, port) if self._fixed_peer else None
        self._last_source: tuple[str, int] | None = None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if self._fixed_peer:  # loopback stays on loopback; elsewhere any interface
                self.sock.bind(("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0))
            else:
                self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise SitlError(f"MAVLink {url}: cannot bind: {exc.strerror or exc}") from None
        self.sock.setblocking(False)
        with contextlib.suppress(OSError):  # room for a burst while the sim is busy
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.mav = mavlink2.MAVLink(_NullFile(), srcSystem=sysid, srcComponent=compid)
        self.signing = signing_key is not None
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 0
            self.mav.signing.timestamp = int((time.time() - SIGNING_EPOCH) * 1e5)
            # unsigned HEARTBEATs are harmless and let a client be discovered
            self.mav.signing.allow_unsigned_callback = lambda _mav, msgid: (
                msgid == mavlink2.MAVLINK_MSG_ID_HEARTBEAT
            )
        self.stats: Counter[str] = Counter()
        # a valid message has arrived (checked on arrival, before the link's faults, by a
        # parser of its own so the real one's signing state is untouched)
        self.heard_valid = False
        self._probe = mavlink2.MAVLink(_NullFile(), srcSystem=sysid, srcComponent=compid)
        if signing_key is not None:
            self._probe.signing.secret_key = signing_key
            self._probe.signing.allow_unsigned_callback = self.mav.signing.allow_unsigned_callback
        self.setpoint_stamps: list[int] = []  # time_boot_ms of raw setpoints since last take
        self.count_setpoints = True  # lockstep only; real time never takes them

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    def fileno(self) -> int:
        return self.sock.fileno()

    # ------------------------------------------------------------------ receive

    def poll(self, t: float) -> None:
        """Drain the socket into the up-link queue (stamped ``t``); counts raw setpoints."""
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. ICMP port unreachable surfacing on Linux
                self.stats["socket_errors"] += 1
                log.debug("%s recv error: %s", self.name, exc)
                continue
            self.stats["datagrams_in"] += 1
            if not self.heard_valid and self.decode_datagram(data, self._probe):
                self.heard_valid = True
            if self.count_setpoints:
                self.setpoint_stamps.extend(peek_setpoint_ms(data))
            if not self._fixed_peer:
                self._last_source = addr
            self.link.up.push(data, t)

    def take_setpoint_stamps(self) -> list[int]:
        out, self.setpoint_stamps = self.setpoint_stamps, []
        return out

    def receive(self, t: float) -> list[mavlink2.MAVLink_message]:
        """Messages whose (emulated) arrival is due at ``t``, decoded and checked."""
        out: list[mavlink2.MAVLink_message] = []
        for data in self.link.up.pop_due(t):
            out.extend(self.decode_datagram(data))
        if out and not self._fixed_peer and self._last_source is not None:
            self.peer = self._last_source
        return out

    def decode_datagram(self, data: bytes, parser=None) -> list[mavlink2.MAVLink_message]:
        """Split one datagram into frames; keep the good ones, count the rest.

        A client's datagram holds whole frames, so the first garbage byte, truncated
        frame or CRC error ends it: the rest is dropped with it (counted once).
        """
        msgs = []
        i, n = 0, len(data)
        bad = None
        while i < n and bad is None:
            magic = data[i]
            if magic == MAGIC_V2:
                size = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0) if n - i >= 3 else 12
                if i + size > n:
                    bad = "truncated"
                    break
                msg = self._decode_frame(bytearray(data[i : i + size]), parser)
                i += size
                if isinstance(msg, str):
                    bad = msg
                else:
                    msgs.append(msg)
            elif magic == MAGIC_V1 and i + 1 < n and i + 8 + data[i + 1] <= n:
                self.stats["mavlink1"] += parser is None
                i += 8 + data[i + 1]
            else:
                bad = "garbage"
        if parser is None:
            if bad is not None:
                self.stats[bad] += 1
            if bad is not None or len(msgs) == 0:
                self.stats["datagrams_bad"] += 1
        return msgs

    def _decode_frame(self, frame: bytearray, parser=None) -> mavlink2.MAVLink_message | str:
        """The message, or the name of the counter its defect goes to."""
        signed = bool(frame[2] & 1)
        if parser is None and not signed and not self.signing:
            msg = _decode_fast(frame)  # the messages of every tick or two, decoded by hand
            if msg is not None:
                self.stats["messages_in"] += 1
                return msg
        try:
            msg = (parser or self.mav).decode(frame)
        except mavlink2.MAVError as exc:
            text = str(exc)
            if "CRC" in text:
                return "bad_crc"
            if "signature" in text:
                return "bad_signature" if signed else "unsigned_rejected"
            return "malformed"
        except Exception:  # a payload pymavlink cannot unpack: count, never crash the loop
            return "malformed"
        if isinstance(msg, mavlink2.MAVLink_unknown):
            return "unknown_msgid"
        if parser is None:
            self.stats["messages_in"] += 1
        return msg

    def target_ok(self, msg: mavlink2.MAVLink_message) -> bool:
        """Addressed to us (or broadcast)? Counts and refuses the others."""
        ts = getattr(msg, "target_system", None)
        tc = getattr(msg, "target_component", None)
        if (ts is not None and ts not in (0, self.sysid)) or (
            tc is not None and tc not in (0, self.compid)
        ):
            self.stats["wrong_target"] += 1
            return False
        return True

    # ------------------------------------------------------------------ send

    def pack(self, msg: mavlink2.MAVLink_message) -> bytes:
        if self.signing:
            msg.__dict__.pop("_pack", None)  # pymavlink's own, signature and all
            buf = bytes(msg.pack(self.mav))
        else:
            # pymavlink's own per-message payload packing, our framing: its _pack
            # (header object, bytearray, CRC object) is most of a telemetry message's cost
            msg._pack = partial(self._frame, msg.get_msgId())
            buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    @staticmethod
    def _frame(
        msgid: int, mav, crc_extra: int, payload: bytes, force_mavlink1: bool = False
    ) -> bytes:
        """``MAVLink_message._pack`` for an unsigned link: :func:`mavwire.pack_frame`."""
        if force_mavlink1:
            raise ValueError("MAVLink 1 frames are not sent")
        return pack_frame(mav.seq, mav.srcSystem, mav.srcComponent, msgid, crc_extra, payload)

    def send(self, msg: mavlink2.MAVLink_message, t: float) -> None:
        """Queue on the down link (faults apply); :meth:`flush` sends what is due."""
        if self.peer is None:
            return
        self.link.down.push(self.pack(msg), t)

    def send_payload(self, msgid: int, crc_extra: int, payload: bytes, t: float) -> None:
        """:meth:`send` of a message given as its packed payload (unsigned links only)."""
        if self.peer is None:
            return
        if self.signing:
            raise ValueError("send_payload on a signed link: send the message object")
        self.link.down.push(self._frame_payload(msgid, crc_extra, payload), t)

    def _frame_payload(self, msgid: int, crc_extra: int, payload: bytes) -> bytes:
        mav = self.mav
        seq = mav.seq
        frame = pack_frame(seq, mav.srcSystem, mav.srcComponent, msgid, crc_extra, payload)
        mav.seq = (seq + 1) % 256
        return frame

    def send_now(self, msg: mavlink2.MAVLink_message) -> None:
        """Send at once, past the link faults (the lockstep tick marker)."""
        if self.peer is not None:
            self._sendto(self.pack(msg))

    def flush(
        self, t: float, marker: mavlink2.MAVLink_message | tuple[int, int, bytes] | None = None
    ) -> None:
        """Put out what is due, several frames to a datagram as PX4 does (fewer syscalls).

        ``marker`` (the lockstep tick marker; a message, or on an unsigned link
        ``(msgid, crc_extra, payload)`` as :meth:`send_payload` takes them) goes out
        last, past the faults: in the
        same datagram as the tick's telemetry, so a lockstep client wakes once per tick,
        not twice; in a datagram of its own if the link corrupts bytes (a client's
        parser that loses sync on a corrupted frame must not lose the marker with it).
        """
        batch = b""
        for data in self.link.down.pop_due(t):
            if len(batch) + len(data) > MAX_DATAGRAM:
                self._sendto(batch)
                batch = b""
            batch += data
        if marker is not None and self.peer is not None:
            frame = self._frame_payload(*marker) if type(marker) is tuple else self.pack(marker)
            if self.link.down.config.corrupt or len(batch) + len(frame) > MAX_DATAGRAM:
                if batch:
                    self._sendto(batch)
                batch = b""
            batch += frame
        if batch:
            self._sendto(batch)

    def _sendto(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.peer)
            self.stats["datagrams_out"] += 1
        except OSError:  # nobody listening yet (ICMP refused) or buffer full
            self.stats["send_errors"] += 1

    def close(self) -> None:
        self.sock.close()
