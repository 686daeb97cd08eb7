"""The emulated OptiTrack system: measurement model and the unicast NatNet server.

The independent-client test uses the ``natnet`` PyPI package (issue 3, "Readable
by an independent NatNet client"); the bad-input test floods the server with
10,000 malformed requests and then connects.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from natnet import NatNetClient

from planner import frames
from planner.config import load_spec
from planner.errors import ConfigError
from sitl import natnet_protocol as proto
from sitl.mocap import MocapConfig, MocapModel, default_bodies
from sitl.natnet_server import MAX_CLIENTS, NatNetMocap

BODIES = [("vehicle", 1), ("pole", 2), ("vehicle2", 3)]


def truth(t: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Distinct, moving, tilted poses for every body."""
    out = {}
    for i, (name, _id) in enumerate(BODIES):
        p = np.array([0.5 * i + 0.3 * math.sin(t), -0.2 * i, 1.0 + 0.1 * t])
        q = frames.quat_from_axis_angle([1.0, 0.5 * i, 0.2], 0.3 + 0.2 * i + 0.1 * t)
        out[name] = (p, q)
    return out


def exact(**kw) -> MocapConfig:
    return MocapConfig(port=0, noise_pos=0.0, noise_ang=0.0, **kw)


class RealTimePump:
    """Drives a server in real time on a thread (sim time = wall time since start)."""

    def __init__(self, mocap: NatNetMocap) -> None:
        self.mocap = mocap
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t0, last = time.monotonic(), -1.0
        while not self._stop.is_set():
            t = time.monotonic() - t0
            while (tc := self.mocap.next_capture_time(last + 1e-9)) <= t:
                self.mocap.capture(tc, truth(tc))
                last = tc
            self.mocap.service(t)
            time.sleep(0.001)

    def __enter__(self) -> RealTimePump:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5)


def raw_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s


def request(message_id: int, payload: bytes = b"") -> bytes:
    return struct.pack("<HH", message_id, len(payload)) + payload


def recv_id(sock: socket.socket) -> tuple[int, bytes]:
    data, _ = sock.recvfrom(65536)
    return struct.unpack_from("<H", data)[0], data


# --------------------------------------------------------------------------- natnet package


@pytest.mark.parametrize("version", ["3.1", "4.1"])
def test_natnet_package_reads_names_positions_and_quaternions(version: str) -> None:
    mocap = NatNetMocap(exact(latency=0.0, natnet_version=version), BODIES, seed=1)
    client = NatNetClient(
        server_ip_address="127.0.0.1",
        local_ip_address="127.0.0.1",
        command_port=mocap.address[1],
        use_multicast=False,
    )
    received, descriptions = [], []
    client.on_data_frame_received_event.handlers.append(received.append)
    client.on_data_description_received_event.handlers.append(descriptions.append)
    try:
        with RealTimePump(mocap):
            client.connect(timeout=5.0)
            client.request_modeldef()
            client.run_async()
            deadline = time.monotonic() + 5.0
            while (len(received) < 20 or not descriptions) and time.monotonic() < deadline:
                time.sleep(0.02)
            client.stop_async()
            info = client.server_info
    finally:
        client.shutdown()
        mocap.close()

    assert info.application_name == "Motive"
    assert str(info.nat_net_protocol_version) == f"{version}.0.0"
    assert descriptions, "no NAT_MODELDEF received"
    names = {d.id_num: d.name for d in descriptions[0].rigid_bodies}
    assert names == {i: n for n, i in BODIES}
    assert len(received) >= 20
    for frame in received:
        want = truth(frame.suffix.timestamp)
        assert len(frame.rigid_bodies) == len(BODIES)
        assert frame.suffix.stamp_camera_mid_exposure == round(frame.suffix.timestamp * 1e6)
        assert frame.suffix.stamp_transmit >= frame.suffix.stamp_camera_mid_exposure
        for rb in frame.rigid_bodies:
            p, q = want[names[rb.id_num]]
            assert rb.tracking_valid
            np.testing.assert_allclose(rb.pos, p, atol=1e-6)
            np.testing.assert_allclose(rb.rot, [q[1], q[2], q[3], q[0]], atol=1e-6)
    numbers = [f.prefix.frame_number for f in received]
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)


def test_natnet_package_sees_motive_y_up_when_configured() -> None:
    mocap = NatNetMocap(exact(latency=0.0, up_axis="y"), BODIES, seed=1)
    client = NatNetClient(
        "127.0.0.1", "127.0.0.1", command_port=mocap.address[1], use_multicast=False
    )
    received = []
    client.on_data_frame_received_event.handlers.append(received.append)
    try:
        with RealTimePump(mocap):
            client.connect(timeout=5.0)
            client.run_async()
            deadline = time.monotonic() + 5.0
            while len(received) < 5 and time.monotonic() < deadline:
                time.sleep(0.02)
            client.stop_async()
    finally:
        client.shutdown()
        mocap.close()
    assert received
    frame = received[-1]
    p, q = truth(frame.suffix.timestamp)["pole"]
    rb = next(b for b in frame.rigid_bodies if b.id_num == 2)
    np.testing.assert_allclose(rb.pos, frames.vec_to_motive_yup(p), atol=1e-6)
    qy = frames.quat_to_motive_yup(q)
    np.testing.assert_allclose(rb.rot, [qy[1], qy[2], qy[3], qy[0]], atol=1e-6)
    assert rb.pos[1] == pytest.approx(p[2], abs=1e-6)  # height is Motive's y


# --------------------------------------------------------------------------- bad input


def test_ten_thousand_malformed_requests_are_counted_and_connect_still_works() -> None:
    rng = np.random.default_rng(7)
    mocap = NatNetMocap(exact(), BODIES, seed=1)
    attacker, client = raw_socket(), None
    sent = {"truncated": 0, "size": 0, "oversize": 0, "unknown_id": 0}
    try:
        for batch in range(500):
            for i in range(20):
                kind = (batch * 20 + i) % 5
                if kind == 0:  # random bytes, never a consistent header
                    n = int(rng.integers(5, 600))
                    data = bytearray(rng.bytes(n))
                    struct.pack_into(
                        "<H", data, 2, (n - 4 + 1 + int(rng.integers(0, 60000))) % 65536
                    )
                    sent["size"] += 1
                elif kind == 1:  # no header at all
                    data = rng.bytes(int(rng.integers(0, 4)))
                    sent["truncated"] += 1
                elif kind == 2:  # a real request cut short: header promises more
                    data = request(proto.NAT_CONNECT, b"Ping\0")[: int(rng.integers(4, 9))]
                    sent["size"] += 1
                elif kind == 3:  # sound header, unknown message id
                    mid = int(rng.choice([1, 3, 5, 7, 8, 11, 99, 100, 65535]))
                    data = request(mid, rng.bytes(int(rng.integers(0, 32))))
                    sent["unknown_id"] += 1
                else:  # oversize
                    data = request(proto.NAT_CONNECT, rng.bytes(int(rng.integers(2045, 9000))))
                    sent["oversize"] += 1
                attacker.sendto(bytes(data), mocap.address)
            mocap.service(0.0)
        stats = mocap.stats
        assert stats["malformed"] == 10_000
        for kind, n in sent.items():
            assert stats[f"malformed_{kind}"] == n, kind
        assert stats["requests"] == 0 and stats["clients"] == 0

        # Still a NatNet server: connect, model definitions, frames.
        client = raw_socket()
        client.sendto(request(proto.NAT_CONNECT, b"Ping\0"), mocap.address)
        mocap.service(0.0)
        mid, data = recv_id(client)
        assert mid == proto.NAT_SERVERINFO
        assert data[4:10] == b"Motive"
        client.sendto(request(proto.NAT_REQUEST_MODELDEF), mocap.address)
        mocap.service(0.0)
        assert recv_id(client)[0] == proto.NAT_MODELDEF
        mocap.capture(0.0, truth(0.0))
        mocap.service(mocap.config.latency)
        assert recv_id(client)[0] == proto.NAT_FRAMEOFDATA
    finally:
        attacker.close()
        if client is not None:
            client.close()
        mocap.close()


def test_requests_are_answered_like_motive() -> None:
    mocap = NatNetMocap(exact(latency=0.0), BODIES, seed=1)
    s = raw_socket()
    try:
        s.sendto(request(proto.NAT_CONNECT, b"Ping\0"), mocap.address)
        mocap.service(0.0)
        mid, info = recv_id(s)
        assert mid == proto.NAT_SERVERINFO and len(info) == 4 + 256 + 8 + 8 + 2 + 1 + 4
        assert tuple(info[264:268]) == (3, 1, 0, 0)
        assert struct.unpack_from("<Q", info, 268)[0] == 1_000_000

        s.sendto(request(proto.NAT_REQUEST_FRAMEOFDATA), mocap.address)
        mocap.service(0.0)  # nothing captured yet: no frame to repeat
        mocap.capture(0.0, truth(0.0))
        mocap.service(0.0)
        mid, frame = recv_id(s)
        assert mid == proto.NAT_FRAMEOFDATA
        s.sendto(request(proto.NAT_REQUEST_FRAMEOFDATA), mocap.address)
        mocap.service(0.0)
        assert recv_id(s)[1] == frame  # the last frame again, same stamps

        s.sendto(request(proto.NAT_REQUEST, b"TimelinePlay\0"), mocap.address)
        mocap.service(0.0)
        mid, resp = recv_id(s)
        assert mid == proto.NAT_RESPONSE and struct.unpack_from("<i", resp, 4)[0] == -1
        s.sendto(request(42, b"x"), mocap.address)
        mocap.service(0.0)
        assert recv_id(s)[0] == proto.NAT_UNRECOGNIZED_REQUEST

        # Echo (clock synchronisation): the client's stamp back, and ours on arrival.
        s.sendto(request(proto.NAT_ECHOREQUEST, struct.pack("<Q", 123456789)), mocap.address)
        mocap.service(2.5)
        mid, echo = recv_id(s)
        assert mid == proto.NAT_ECHORESPONSE
        assert struct.unpack_from("<QQ", echo, 4) == (123456789, 2_500_000)

        s.sendto(request(proto.NAT_DISCONNECT), mocap.address)
        mocap.service(0.0)
        assert mocap.stats["clients"] == 0
        mocap.capture(1 / 200, truth(1 / 200))
        mocap.service(1.0)
        assert mocap.stats["frames_unheard"] == 1
        s.settimeout(0.05)
        with pytest.raises(TimeoutError):
            s.recvfrom(65536)
    finally:
        s.close()
        mocap.close()


def test_requests_as_the_natnet_sdk_python_client_sends_them() -> None:
    """SDK 4.1 PythonClient: a 271-byte NAT_CONNECT ("Ping", requested version at
    265..268) and zero-size requests followed by a NUL the header does not count."""
    mocap = NatNetMocap(exact(), BODIES, seed=1)
    s = raw_socket()
    try:
        connect = bytearray(270)
        connect[0:4] = b"Ping"
        connect[265:269] = bytes([4, 1, 0, 0])
        s.sendto(request(proto.NAT_CONNECT, bytes(connect) + b"\0"), mocap.address)
        mocap.service(0.0)
        assert recv_id(s)[0] == proto.NAT_SERVERINFO
        s.sendto(struct.pack("<HH", proto.NAT_REQUEST_MODELDEF, 0) + b"\0", mocap.address)
        s.sendto(struct.pack("<HH", proto.NAT_KEEPALIVE, 0) + b"\0", mocap.address)
        mocap.service(0.0)
        assert recv_id(s)[0] == proto.NAT_MODELDEF
        stats = mocap.stats
        assert stats["keepalives"] == 1 and stats["malformed"] == 0 and stats["clients"] == 1
    finally:
        s.close()
        mocap.close()


def test_a_4x_client_gets_the_version_it_asks_for_and_a_plain_one_the_default() -> None:
    """SDK 4.x clients put the bitstream version they will decode in NAT_CONNECT (the C++
    sample then ignores the server info's); a "Ping"-only client takes the server's."""
    from flightstack.mocap import decode_frame

    mocap = NatNetMocap(exact(latency=0.0), BODIES, seed=1)  # default NatNet 3.1
    sdk, plain = raw_socket(), raw_socket()
    try:
        connect = bytearray(269)  # sender block, subscribed-data-only, version 4.1.0.0
        connect[0:4] = b"Ping"
        connect[265:269] = bytes([4, 1, 0, 0])
        sdk.sendto(request(proto.NAT_CONNECT, bytes(connect)), mocap.address)
        plain.sendto(request(proto.NAT_CONNECT, b"Ping\0"), mocap.address)
        mocap.service(0.0)
        for sock, version in ((sdk, (4, 1)), (plain, (3, 1))):
            mid, info = recv_id(sock)
            assert mid == proto.NAT_SERVERINFO and tuple(info[264:266]) == version
        mocap.capture(0.0, truth(0.0))
        mocap.service(0.0)
        size = {}
        for sock, version in ((sdk, (4, 1)), (plain, (3, 1))):
            mid, frame = recv_id(sock)
            assert mid == proto.NAT_FRAMEOFDATA
            raw = decode_frame(frame[4:], version)
            assert sorted(b.body_id for b in raw.bodies) == sorted(i for _, i in BODIES)
            size[version] = len(frame)
        assert size[(4, 1)] > size[(3, 1)]  # 4.1: byte counts, assets, precision stamp
        assert mocap.stats["clients_other_version"] == 1
    finally:
        sdk.close()
        plain.close()
        mocap.close()


def test_silent_clients_are_forgotten_and_the_client_table_is_bounded() -> None:
    mocap = NatNetMocap(exact(client_timeout=1.0), BODIES, seed=1)
    socks = [raw_socket() for _ in range(MAX_CLIENTS + 2)]
    try:
        for s in socks:
            s.sendto(request(proto.NAT_CONNECT, b"Ping\0"), mocap.address)
        mocap.service(0.0)
        assert mocap.stats["clients"] == MAX_CLIENTS
        assert mocap.stats["clients_refused"] == 2
        time.sleep(0.6)
        socks[0].sendto(request(proto.NAT_KEEPALIVE, b"\0"), mocap.address)
        mocap.service(0.0)
        time.sleep(0.6)
        mocap.service(0.0)
        assert mocap.clients == [socks[0].getsockname()]
        assert mocap.stats["clients_expired"] == MAX_CLIENTS - 1
    finally:
        for s in socks:
            s.close()
        mocap.close()


# --------------------------------------------------------------------------- model


@settings(max_examples=200, deadline=None)
@given(rate=st.floats(50.0, 1000.0), t=st.floats(0.0, 1e4))
def test_next_capture_time_is_the_next_grid_instant(rate: float, t: float) -> None:
    model = MocapModel(MocapConfig(rate_hz=rate), BODIES, seed=0)
    tc = model.next_capture_time(t)
    k = round(tc * rate)
    assert tc >= t - 1e-9 and tc < t + 1.0 / rate + 1e-9
    assert tc == pytest.approx(k / rate, abs=1e-9)
    model.capture(tc, truth(tc))
    assert model.next_capture_time(tc) == pytest.approx((k + 1) / rate, rel=1e-12, abs=1e-9)


def test_model_is_seeded_and_queues_frames_for_capture_plus_latency() -> None:
    cfg = MocapConfig(drop_prob=0.3, outlier_prob=0.1, latency=0.05)

    def run(seed: int) -> list:
        model = MocapModel(cfg, BODIES, seed=seed)
        for k in range(200):
            model.capture(k / 200, truth(k / 200))
        return model.due(10.0)

    a, b, c = run(3), run(3), run(4)
    assert [s.frame_number for s in a] == [s.frame_number for s in b]
    assert all(np.array_equal(x.bodies[1].p, y.bodies[1].p) for x, y in zip(a, b, strict=True))
    assert [s.frame_number for s in a] != [s.frame_number for s in c]
    assert all(s.t_due == pytest.approx(s.t_capture + 0.05) for s in a)
    assert 0.15 < 1 - len(a) / 200 < 0.45  # drop_prob 0.3

    model = MocapModel(MocapConfig(latency=0.05), BODIES, seed=3)
    model.capture(0.0, truth(0.0))
    assert model.due(0.049) == []
    assert [s.frame_number for s in model.due(0.05)] == [1]


def test_outliers_jump_by_outlier_size() -> None:
    cfg = MocapConfig(noise_pos=0.0, noise_ang=0.0, outlier_prob=0.2, outlier_size=0.3)
    model = MocapModel(cfg, BODIES, seed=5)
    for k in range(300):
        model.capture(k / 200, truth(k / 200))
    jumps = [
        float(np.linalg.norm(b.p - truth(s.t_capture)[b.name][0]))
        for s in model.due(10.0)
        for b in s.bodies
    ]
    big = [j for j in jumps if j > 1e-9]
    assert model.stats["outliers"] == len(big) > 0
    np.testing.assert_allclose(big, 0.3, atol=1e-9)
    assert 0.1 < len(big) / len(jumps) < 0.3


def test_injections_silence_offset_and_untracked_bodies() -> None:
    model = MocapModel(exact(latency=0.0), BODIES, seed=1)
    model.set_silenced(True)
    model.capture(0.0, truth(0.0))
    model.set_silenced(False)
    model.set_offset("pole", [0.1, 0.0, 0.0])
    poses = truth(0.005)
    del poses["vehicle2"]
    model.capture(0.005, poses)
    (sample,) = model.due(1.0)
    assert sample.frame_number == 2  # the silenced frame still used a number
    by_name = {b.name: b for b in sample.bodies}
    np.testing.assert_allclose(by_name["pole"].p, poses["pole"][0] + [0.1, 0, 0])
    np.testing.assert_allclose(by_name["vehicle"].p, poses["vehicle"][0])
    assert not by_name["vehicle2"].tracking_valid
    model.set_offset("pole", None)
    model.capture(0.010, truth(0.010))
    np.testing.assert_allclose(model.due(1.0)[0].bodies[1].p, truth(0.010)["pole"][0])
    assert model.stats["frames_silenced"] == 1 and model.stats["bodies_untracked"] == 1


def test_config_is_validated_with_one_line_errors() -> None:
    with pytest.raises(ConfigError, match="rate_hz"):
        load_spec(MocapConfig, None, {"rate_hz": 20.0})
    with pytest.raises(ConfigError, match="up_axis"):
        load_spec(MocapConfig, None, {"up_axis": "x"})
    assert load_spec(MocapConfig, None, {"latency": 0.01}).latency == 0.01


def test_port_in_use_is_a_one_line_error() -> None:
    from sitl.errors import SitlError

    first = NatNetMocap(exact(), BODIES, seed=1)
    try:
        with pytest.raises(SitlError, match="cannot bind 127.0.0.1:"):
            NatNetMocap(MocapConfig(port=first.address[1]), BODIES, seed=1)
    finally:
        first.close()


def test_default_bodies_name_more_vehicles_after_the_pole() -> None:
    assert default_bodies(1) == [("vehicle", 1), ("pole", 2)]
    assert default_bodies(3)[2:] == [("vehicle2", 3), ("vehicle3", 4)]


# --------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_flightstack_client_follows_the_real_sitl_in_lockstep() -> None:
    """The SITL process's NatNet stream, read by the flight stack's client on the
    lockstep clock: frames due at each tick arrive before its SYSTEM_TIME marker (a
    tick early: ``[clock] lockstep_frames_ahead``), and the lockstep client takes each
    at its tick's marker."""
    from sitl_harness import HOVER, LockstepClient, client, client_port, running_sitl

    from flightstack.mocap import MocapClient

    conn = client()
    try:
        with running_sitl([client_port(conn)]) as srv:
            lc = LockstepClient(conn)
            mocap = MocapClient(server=srv.natnet_address, now=lambda: lc.t, lockstep=True)
            mocap.connect(timeout=10.0)  # the SITL answers while it waits for MAVLink
            frames_in = []

            def on_marker(t: float, c: LockstepClient) -> None:
                frames_in.extend(mocap.poll())

            lc.run(1.0, lambda t: ((0.0, 0.0, 0.0), HOVER), script=on_marker)
            stats = mocap.stats
            mocap.close()
            start = np.array(srv.config.physics.start_position)
            latency, rate = srv.config.mocap.latency, srv.config.mocap.rate_hz
    finally:
        conn.close()
    assert len(frames_in) >= 0.9 * rate * (1.0 - latency)
    assert stats["dropped"] == stats["malformed"] == 0
    assert stats["held"] > 0.5 * len(frames_in)  # most came before their tick's marker
    for f in frames_in:
        assert f.t_capture * rate == pytest.approx(round(f.t_capture * rate), abs=1e-3)
        assert latency - 1e-6 <= f.t_receive - f.t_capture < latency + 0.0101
        vehicle, pole = f.bodies["vehicle"], f.bodies["pole"]
        assert vehicle.tracking_valid and pole.tracking_valid
        np.testing.assert_allclose(vehicle.p, start, atol=0.05)  # held still at the start
        assert pole.p[2] > vehicle.p[2] + 0.3  # balanced on top


@pytest.mark.parametrize("up_axis", ["z", "y"])
def test_frames_packed_ahead_are_the_frames_packed_when_sent(up_axis: str) -> None:
    """prepare(t) packs the frames due by t stamped as sent at t: served at t they are
    byte for byte what service(t) packs itself; served at another time, packed anew."""
    packets = {}
    for ahead in (False, True):
        client = raw_socket()
        with NatNetMocap(MocapConfig(port=0, up_axis=up_axis), BODIES, seed=3) as server:
            client.sendto(request(proto.NAT_CONNECT), server.address)
            time.sleep(0.05)
            server.service(0.0)  # answers the connect
            assert recv_id(client)[0] == proto.NAT_SERVERINFO
            for k in range(1, 7):  # 200 Hz: 5 ms apart, due 30 ms later
                t = k * 0.005
                server.capture(t, truth(t))
            if ahead:
                server.prepare(0.04)  # frames 1 and 2 due by then
                server.prepare(0.045)  # and frame 3; 1 and 2 stay packed for 0.04
            server.service(0.04)
            server.service(0.05)  # frame 3 sent later than prepared for: packed anew
            got = []
            client.settimeout(0.5)
            for _ in range(4):
                got.append(recv_id(client))
        client.close()
        assert [mid for mid, _ in got] == [proto.NAT_FRAMEOFDATA] * 4
        packets[ahead] = [data for _, data in got]
    assert packets[True] == packets[False]
    stamp_transmit = struct.unpack_from("<Q", packets[True][2], len(packets[True][2]) - 14)[0]
    assert stamp_transmit == 50_000  # 0.05 s in ticks of 1 MHz, not the prepared 0.045


def test_frames_sent_ahead_are_the_frames_of_their_tick_and_not_the_last_one_yet() -> None:
    """Lockstep ``send_ahead`` (right after a tick's marker): the frames due at the
    next tick go out now, with the bytes ``service`` would send at that tick (the
    transmit stamp says when they are due); ``service`` at that tick then sends nothing
    more. A client's frame request meanwhile still gets the last frame that was due."""
    latency, tick = 0.02, 0.01  # at 200 Hz: two frames a tick, captured two ticks before
    got = []
    for ahead in (False, True):
        mocap = NatNetMocap(exact(latency=latency), BODIES, seed=3)
        s = raw_socket()
        s.sendto(request(proto.NAT_CONNECT, b"Ping\0"), mocap.address)
        mocap.service(0.0)
        recv_id(s)
        datagrams: list[tuple[int, bytes]] = []  # (tick at whose end it came, frame)
        last_answer = None
        last = -1.0
        for k in range(1, 31):
            t = k * tick
            while (tc := mocap.next_capture_time(last + 1e-9)) <= t + 1e-12:
                mocap.capture(tc, truth(tc))
                last = tc
            if k == 20:  # a frame request during the tick
                s.sendto(request(proto.NAT_REQUEST_FRAMEOFDATA), mocap.address)
            mocap.service(t)
            received = _waiting(s)  # loopback UDP: in the socket once sent
            if k == 20:
                last_answer = received.pop(0)
            datagrams += [(k, frame) for frame in received]
            if ahead and k < 30:
                mocap.send_ahead(t + tick)  # the marker of tick k is out
                datagrams += [(k + 1, frame) for frame in _waiting(s)]  # due then: its stamp
        s.close()
        mocap.close()
        got.append((datagrams, last_answer))
    (plain, answer_plain), (early, answer_early) = got
    assert len(plain) >= 50
    assert all(struct.unpack_from("<H", d)[0] == proto.NAT_FRAMEOFDATA for _, d in plain)
    assert early == plain  # the same bytes, due at the same ticks
    assert answer_early == answer_plain  # the frame due by tick 20, not tick 21's


def _waiting(s: socket.socket) -> list[bytes]:
    """The datagrams in the socket now."""
    out = []
    s.setblocking(False)
    try:
        while True:
            out.append(s.recv(65536))
    except BlockingIOError:
        return out
    finally:
        s.settimeout(2.0)
