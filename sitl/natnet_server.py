"""OptiTrack Motive emulation: a unicast NatNet server on one UDP socket.

Behaviour matched to Motive in unicast mode and to the clients that talk to it
(the NatNet SDK's PacketClient / PythonClient and the ``natnet`` PyPI package):

- A client sends NAT_CONNECT from its command socket to our command port; we
  answer NAT_SERVERINFO (app "Motive", the NatNet version spoken, clock
  frequency 1 MHz) and from then on send every NAT_FRAMEOFDATA to that address.
  A 4.x client that asks for a version we speak in its NAT_CONNECT (as the SDK's
  clients do) gets that version; others get the configured one.
- NAT_KEEPALIVE (and any other request) refreshes a client; a client silent for
  ``client_timeout`` wall seconds is forgotten. Wall time, not sim time, because
  a lockstep sim runs many times faster than the client's keep-alive clock.
- NAT_REQUEST_MODELDEF -> NAT_MODELDEF (rigid body names and ids);
  NAT_REQUEST_FRAMEOFDATA -> the last frame again; NAT_REQUEST (a command
  string) -> NAT_RESPONSE -1 (no remote control); NAT_ECHOREQUEST ->
  NAT_ECHORESPONSE (the client's stamp and ours, for clock synchronisation);
  NAT_DISCONNECT forgets the client; an unknown id with a sound header ->
  NAT_UNRECOGNIZED_REQUEST.
- Anything else (random bytes, truncated, bad size, oversize) is counted by
  kind in :attr:`NatNetMocap.stats` and dropped; nothing a client sends can
  raise out of :meth:`NatNetMocap.service`.

Timestamps (HELPERS.md, NatNet): ``timestamp`` = capture time (s),
``stamp_camera_mid_exposure`` = ``stamp_data_received`` = capture time and
``stamp_transmit`` = send time, in microseconds of the caller's clock (sim
time in lockstep).
"""

from __future__ import annotations

import logging
import socket
import time
from collections import deque

from planner import frames
from sitl import natnet_protocol as proto
from sitl.errors import SitlError
from sitl.mocap import MocapConfig, MocapModel, MocapSample, Pose

log = logging.getLogger(__name__)

#: Unicast clients served at once; more NAT_CONNECTs are refused (counted).
MAX_CLIENTS = 16
#: Datagrams handled per service() call, so a flood cannot stall the sim loop.
MAX_REQUESTS_PER_SERVICE = 4096


class NatNetMocap:
    """The SITL's motion-capture system: measurement model + NatNet server.

    Integration (the SITL loop, lockstep or real time, same calls)::

        mocap = NatNetMocap(config, [("vehicle", 1), ("pole", 2)], seed)
        while running:
            while mocap.next_capture_time(t_last) <= t:      # each capture instant
                tc = mocap.next_capture_time(t_last); mocap.capture(tc, poses_at(tc))
            mocap.service(t)      # answer requests, send frames due at t
        mocap.close()

    Call :meth:`service` also while the sim waits (for the first client, for a
    setpoint): a client's NAT_CONNECT is only answered from there.
    """

    def __init__(self, config: MocapConfig, bodies: list[tuple[str, int]], seed: int) -> None:
        self.config = config
        self.model = MocapModel(config, bodies, seed)
        self._version = config.natnet_version
        self._yup = config.up_axis == "y"
        self._next_expiry_check = 0.0
        self.request_period_s = 0.0  # see service()
        self._next_requests = 0.0
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        try:
            self._sock.bind((config.address, config.port))
        except OSError as exc:
            self._sock.close()
            raise SitlError(
                f"NatNet server cannot bind {config.address}:{config.port}: {exc.strerror or exc}"
            ) from None
        self._sock.setblocking(False)
        self._clients: dict[tuple[str, int], float] = {}  # address -> last heard (monotonic)
        self._last_sample: MocapSample | None = None  # the last frame due (a frame request)
        self._sent_ahead: deque[tuple[float, MocapSample]] = deque()  # (due, frame), see send_ahead
        self._prepacked: dict[int, tuple[float, bytes]] = {}  # frame number -> (t sent, packet)
        self._last_transmit = 0.0
        self._now = 0.0  # the caller's clock at the latest service() (echo stamps)
        data_port = min(self.address[1] + 1, 65535)  # reported only: unicast uses one socket
        # per NatNet version (a 4.x client may ask for one in NAT_CONNECT)
        self._server_info = {
            v: proto.pack_server_info(v, data_port=data_port) for v in proto.SUPPORTED_VERSIONS
        }
        self._model_def = {
            v: proto.pack_model_def(v, self.model.bodies) for v in proto.SUPPORTED_VERSIONS
        }
        self._client_version: dict[tuple[str, int], str] = {}  # only those not the default
        self._stats: dict[str, int] = {
            "requests": 0,
            "connects": 0,
            "keepalives": 0,
            "modeldef_requests": 0,
            "frame_requests": 0,
            "commands": 0,
            "echoes": 0,
            "disconnects": 0,
            "clients_refused": 0,
            "clients_other_version": 0,
            "clients_expired": 0,
            "malformed": 0,
            "malformed_truncated": 0,
            "malformed_size": 0,
            "malformed_oversize": 0,
            "malformed_unknown_id": 0,
            "frames_sent": 0,
            "frames_unheard": 0,
            "datagrams_sent": 0,
            "send_errors": 0,
        }

    # ------------------------------------------------------------------ API

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port) of the command socket."""
        host, port = self._sock.getsockname()[:2]
        return host, port

    @property
    def socket(self) -> socket.socket:
        """The command socket (for a caller's select while it waits)."""
        return self._sock

    @property
    def stats(self) -> dict[str, int]:
        """Counters of the server and the measurement model (a copy)."""
        return {**self._stats, **self.model.stats, "clients": len(self._clients)}

    @property
    def clients(self) -> list[tuple[str, int]]:
        """Addresses of the connected unicast clients."""
        return list(self._clients)

    def next_capture_time(self, t: float) -> float:
        """The first capture instant >= ``t`` not yet captured (sim time)."""
        return self.model.next_capture_time(t)

    def capture(self, t: float, poses: dict[str, Pose]) -> None:
        """Capture the true poses (our frame, q = (w, x, y, z)) at sim time ``t``."""
        self.model.capture(t, poses)

    def set_silenced(self, silenced: bool) -> None:
        """Fault injection ``mocap_silence``: frames captured while silenced are not sent."""
        self.model.set_silenced(silenced)

    def set_offset(self, body_name: str, dp) -> None:
        """Fault injection ``mocap_offset``: shift a body's reported position (m)."""
        self.model.set_offset(body_name, dp)

    def service(self, t_now: float) -> None:
        """Answer pending requests and send the frames due at ``t_now``; never blocks.

        Requests are read at most every :attr:`request_period_s` wall seconds (0: on
        every call): a lockstep sim calls this every tick, thousands of times a wall
        second, and nearly every look at the socket would find it empty.
        """
        self._now = t_now
        if self.request_period_s <= 0.0:
            self._handle_requests()
        else:
            now = time.monotonic()
            if now >= self._next_requests:
                self._next_requests = now + self.request_period_s
                self._handle_requests()
        self._expire_clients()
        ahead = self._sent_ahead
        while ahead and ahead[0][0] <= t_now + 1e-9:  # sent ahead, due now: the last frame
            self._last_transmit, self._last_sample = ahead.popleft()
        self._deliver(self.model.due(t_now), t_now)

    def send_ahead(self, t_next: float) -> None:
        """Send now the frames that fall due by ``t_next``, stamped as sent then (lockstep,
        right after a tick's marker: what a frame holds is fixed at its capture, so one
        captured at least a tick before it is due is known a tick early). The client
        learns their due time from the stamp and holds them until that tick's marker;
        it can decode them meanwhile, while the sim steps. Frames captured later, inside
        the next tick, are sent by :meth:`service` at ``t_next``, after these."""
        samples = self.model.due(t_next)
        self._deliver(samples, t_next, ahead=True)
        self._sent_ahead.extend((t_next, s) for s in samples)

    def _deliver(self, samples: list[MocapSample], t_now: float, ahead: bool = False) -> None:
        for sample in samples:
            if not ahead:
                self._last_sample = sample
                self._last_transmit = t_now
            if not self._clients:
                self._stats["frames_unheard"] += 1
                continue
            self._stats["frames_sent"] += 1
            pre = self._prepacked.pop(sample.frame_number, None)
            packet = pre[1] if pre is not None and pre[0] == t_now else self._pack(sample, t_now)
            other: dict[str, bytes] = {}
            for addr in list(self._clients):
                version = self._client_version.get(addr)
                if version is None:
                    self._send(packet, addr)
                else:
                    if version not in other:
                        other[version] = self._pack(sample, t_now, version)
                    self._send(other[version], addr)

    def prepare(self, t_next: float) -> None:
        """Pack now the frames that fall due by ``t_next``, stamped as sent then, so that
        :meth:`service` at ``t_next`` only sends them (lockstep: packed after a tick's
        marker, while the client computes, not on the way to the next marker). A frame
        served at another time is packed then, as without this."""
        if not self._clients:
            return
        for sample in self.model.queued():
            if sample.t_due > t_next + 1e-9:  # MocapModel.due's test; the queue is in due order
                break
            if sample.frame_number not in self._prepacked:
                self._prepacked[sample.frame_number] = (t_next, self._pack(sample, t_next))

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()

    def __enter__(self) -> NatNetMocap:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _handle_requests(self) -> None:
        for _ in range(MAX_REQUESTS_PER_SERVICE):
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP errors surfacing on some platforms
                self._stats["send_errors"] += 1
                continue
            try:
                request = proto.parse_request(data)
            except proto.RequestError as exc:
                self._stats["malformed"] += 1
                self._stats[f"malformed_{exc.kind}"] += 1
                if exc.kind == "unknown_id":
                    self._send(proto.pack_unrecognized(), addr)
                continue
            self._stats["requests"] += 1
            self._dispatch(request, addr)

    def _dispatch(self, request: proto.Request, addr: tuple[str, int]) -> None:
        mid = request.message_id
        if mid == proto.NAT_CONNECT:
            self._stats["connects"] += 1
            if addr not in self._clients and len(self._clients) >= MAX_CLIENTS:
                self._stats["clients_refused"] += 1
                return
            if addr not in self._clients:
                log.info("NatNet client connected from %s:%d", *addr)
            self._clients[addr] = time.monotonic()
            version = proto.requested_version(request.payload) or self._version
            if version != self._version:
                self._stats["clients_other_version"] += 1
                self._client_version[addr] = version
            else:
                self._client_version.pop(addr, None)
            self._send(self._server_info[version], addr)
            return
        if addr in self._clients:
            self._clients[addr] = time.monotonic()
        if mid == proto.NAT_KEEPALIVE:
            self._stats["keepalives"] += 1
        elif mid == proto.NAT_REQUEST_MODELDEF:
            self._stats["modeldef_requests"] += 1
            self._send(self._model_def[self._client_version.get(addr, self._version)], addr)
        elif mid == proto.NAT_REQUEST_FRAMEOFDATA:
            self._stats["frame_requests"] += 1
            if self._last_sample is not None:
                version = self._client_version.get(addr, self._version)
                self._send(self._pack(self._last_sample, self._last_transmit, version), addr)
        elif mid == proto.NAT_REQUEST:
            self._stats["commands"] += 1
            self._send(proto.pack_response(-1), addr)
        elif mid == proto.NAT_DISCONNECT:
            self._stats["disconnects"] += 1
            self._clients.pop(addr, None)
            self._client_version.pop(addr, None)
        elif mid == proto.NAT_ECHOREQUEST:
            self._stats["echoes"] += 1
            stamp = max(0, round(self._now * proto.CLOCK_FREQUENCY))
            self._send(proto.pack_echo_response(request.payload, stamp), addr)

    def _expire_clients(self) -> None:
        now = time.monotonic()
        if not self._clients or now < self._next_expiry_check:
            return
        self._next_expiry_check = now + 0.1
        limit = now - self.config.client_timeout
        for addr, heard in list(self._clients.items()):
            if heard < limit:
                del self._clients[addr]
                self._client_version.pop(addr, None)
                self._stats["clients_expired"] += 1
                log.info("NatNet client %s:%d timed out", *addr)

    def _send(self, packet: bytes, addr: tuple[str, int]) -> None:
        try:
            self._sock.sendto(packet, addr)
            self._stats["datagrams_sent"] += 1
        except OSError:
            self._stats["send_errors"] += 1

    def _pack(self, sample: MocapSample, t_transmit: float, version: str | None = None) -> bytes:
        wire = []  # proto.WireBody's fields, as plain tuples (packed at the mocap rate)
        for _, body_id, p, q, mean_error, valid in sample.bodies:
            w, x, y, z = q
            if self._yup and valid:
                p = tuple(frames.vec_to_motive_yup(p).tolist())
                w, x, y, z = frames.quat_to_motive_yup(q).tolist()
            wire.append((body_id, p, (x, y, z, w), mean_error, valid))
        stamp_capture = _ticks(sample.t_capture)
        return proto.pack_frame(
            version or self._version,
            sample.frame_number,
            wire,
            timestamp=sample.t_capture,
            stamp_mid_exposure=stamp_capture,
            stamp_data_received=stamp_capture,
            stamp_transmit=max(_ticks(t_transmit), stamp_capture),
        )


def _ticks(t: float) -> int:
    """Seconds -> ticks of the 1 MHz high-resolution clock (never negative)."""
    return max(0, round(float(t) * proto.CLOCK_FREQUENCY))
