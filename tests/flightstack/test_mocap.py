"""The flight stack's NatNet client against the SITL's server, over real UDP.

Lockstep as in HELPERS.md: each 100 Hz tick the server captures what is due,
sends the frames due at the tick, and the client polls with ``now`` = the
tick's sim time, so capture times must come out exact.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time

import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.mocap import (
    RESYNC_AFTER,
    MocapBody,
    MocapClient,
    MocapError,
    MocapFrame,
    decode_frame,
    decode_model_def,
    decode_server_info,
    parse_address,
)
from planner import frames
from sitl.mocap import MocapConfig
from sitl.natnet_server import NatNetMocap

BODIES = [("vehicle", 1), ("pole", 2)]
TICK = 0.01
#: NatNet 3.1 frame: header, frame number, marker sets, legacy markers, then this count.
RB_COUNT_AT = 4 + 4 + 4 + 4


def truth(t: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {
        "vehicle": (
            np.array([0.2 * math.sin(2 * t), -0.1 * t, 1.5 + 0.05 * math.cos(3 * t)]),
            frames.quat_from_axis_angle([0.1, 1.0, 0.3], 0.2 * math.sin(t)),
        ),
        "pole": (
            np.array([0.1 * t, 0.3, 2.0 + 0.2 * t]),
            frames.quat_from_axis_angle([1.0, -0.4, 0.2], 0.5 + 0.3 * t),
        ),
    }


class Relay:
    """A UDP hop between client and server that can corrupt, repeat and reorder.

    The client talks to ``address`` as if it were the server, so whatever the
    relay sends comes from the server's address as the client knows it.
    """

    def __init__(self, server: tuple[str, int]) -> None:
        self.server = server
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.front.setblocking(False)
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.back.setblocking(False)
        self.client: tuple[str, int] | None = None
        self.frames: list[bytes] = []
        self.transform = None

    @property
    def address(self) -> tuple[str, int]:
        return self.front.getsockname()

    def pump(self) -> None:
        for data, addr in _drain(self.front):
            self.client = addr
            self.back.sendto(data, self.server)
        for data, _ in _drain(self.back):
            out = [data]
            if struct.unpack_from("<H", data)[0] == 7:
                self.frames.append(data)
                if self.transform is not None:
                    out = self.transform(data)
            for d in out:
                self.front.sendto(d, self.client)

    def inject(self, data: bytes) -> None:
        self.front.sendto(data, self.client)

    def close(self) -> None:
        self.front.close()
        self.back.close()


def _drain(sock: socket.socket) -> list[tuple[bytes, tuple]]:
    out = []
    while True:
        try:
            out.append(sock.recvfrom(65536))
        except BlockingIOError:
            return out


class Rig:
    """Server + client (optionally through a relay) in lockstep."""

    def __init__(
        self, config: MocapConfig, relay: bool = False, up_axis: str = "z", keepalive: float = 1.0
    ) -> None:
        self.mocap = NatNetMocap(config, BODIES, seed=11)
        self.relay = Relay(self.mocap.address) if relay else None
        self.t = 0.0
        self.last_capture = -1.0
        self.truth: dict[int, tuple[float, dict]] = {}  # frame number -> (t, poses)
        self.frames: list[MocapFrame] = []
        target = self.relay.address if self.relay else self.mocap.address
        self.client = MocapClient(
            server=target, now=lambda: self.t, up_axis=up_axis, keepalive_interval=keepalive
        )
        self._connect()

    def _connect(self) -> None:
        done = threading.Event()

        def serve() -> None:
            while not done.is_set():
                self.mocap.service(self.t)
                if self.relay:
                    self.relay.pump()
                time.sleep(0.001)

        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        try:
            self.client.connect(timeout=5.0)
        finally:
            done.set()
            thread.join(5)

    def capture_until(self, t: float, poses=truth) -> None:
        """Every capture instant up to ``t``, its truth kept by frame number."""
        while (tc := self.mocap.next_capture_time(self.last_capture + 1e-9)) <= t + 1e-12:
            p = poses(tc)
            self.mocap.capture(tc, p)
            self.truth[self.mocap.stats["frames_captured"]] = (tc, p)
            self.last_capture = tc

    def step(self, ticks: int, poses=truth) -> list[MocapFrame]:
        new = []
        for _ in range(ticks):
            t = round(self.t / TICK + 1) * TICK
            self.capture_until(t, poses)
            self.mocap.service(t)
            if self.relay:
                self.relay.pump()
            self.t = t
            new += self.client.poll()
        self.frames += new
        return new

    def close(self) -> None:
        self.client.close()
        self.mocap.close()
        if self.relay:
            self.relay.close()


@pytest.fixture
def rigs():
    made: list[Rig] = []

    def make(config: MocapConfig, **kw) -> Rig:
        made.append(Rig(config, **kw))
        return made[-1]

    yield make
    for rig in made:
        rig.close()


def exact(**kw) -> MocapConfig:
    return MocapConfig(port=0, noise_pos=0.0, noise_ang=0.0, **kw)


def rotvec_error(q_true: np.ndarray, q_meas: np.ndarray) -> np.ndarray:
    dq = frames.quat_multiply(frames.quat_conjugate(q_true), q_meas)
    dq = dq if dq[0] >= 0 else -dq
    return 2.0 * dq[1:]


# --------------------------------------------------------------------------- timing


@pytest.mark.parametrize("version", ["3.1", "4.1"])
def test_capture_times_are_exact_in_lockstep_and_poses_match(rigs, version: str) -> None:
    rig = rigs(exact(natnet_version=version))
    assert rig.client.server_info.natnet_version[:2] == tuple(map(int, version.split(".")))
    assert rig.client.body_names == {1: "vehicle", 2: "pole"}
    rig.step(100)
    assert len(rig.frames) >= 190  # 200 Hz for 1 s, minus the 30 ms still in flight
    for f in rig.frames:
        t_capture, poses = rig.truth[f.frame_number]
        assert f.t_capture == pytest.approx(t_capture, abs=1.5e-6)  # 1 MHz stamps
        # Delivered on the first tick at or after capture + latency.
        assert t_capture + 0.03 - 1e-9 <= f.t_receive < t_capture + 0.03 + TICK
        for name, (p, q) in poses.items():
            body = f.bodies[name]
            assert body.tracking_valid and body.name == name
            np.testing.assert_allclose(body.p, p, atol=2e-6)
            np.testing.assert_allclose(body.q, q, atol=2e-6)
    numbers = [f.frame_number for f in rig.frames]
    assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))
    assert rig.client.stats["dropped"] == 0 and rig.client.stats["malformed"] == 0


def test_noise_statistics_match_the_config(rigs) -> None:
    cfg = MocapConfig(port=0, noise_pos=0.002, noise_ang=0.01)
    rig = rigs(cfg)
    rig.step(500)
    dp, dth = [], []
    for f in rig.frames:
        _t, poses = rig.truth[f.frame_number]
        for name, (p, q) in poses.items():
            dp.append(f.bodies[name].p - p)
            dth.append(rotvec_error(q, f.bodies[name].q))
    dp, dth = np.array(dp), np.array(dth)
    assert len(dp) > 1800
    np.testing.assert_allclose(dp.std(axis=0), cfg.noise_pos, rtol=0.1)
    np.testing.assert_allclose(dth.std(axis=0), cfg.noise_ang, rtol=0.1)
    assert np.all(np.abs(dp.mean(axis=0)) < 4 * cfg.noise_pos / math.sqrt(len(dp)))
    assert np.all(np.abs(dth.mean(axis=0)) < 4 * cfg.noise_ang / math.sqrt(len(dth)))


# --------------------------------------------------------------------------- sequence


def test_dropped_frames_are_counted_from_frame_number_gaps(rigs) -> None:
    rig = rigs(exact(drop_prob=0.2))
    rig.step(300)
    numbers = [f.frame_number for f in rig.frames]
    gaps = numbers[-1] - numbers[0] + 1 - len(numbers)
    assert rig.client.stats["dropped"] == gaps
    assert 0.1 < gaps / (numbers[-1] - numbers[0] + 1) < 0.3
    # Every frame the server dropped before the last one received shows as a gap.
    server_dropped = rig.mocap.stats["frames_dropped"]
    assert gaps <= server_dropped <= gaps + (numbers[0] - 1) + (len(rig.truth) - numbers[-1])


def test_silence_shows_as_a_gap_and_streaming_resumes(rigs) -> None:
    rig = rigs(exact())
    rig.step(20)
    t_silence = rig.t
    rig.mocap.set_silenced(True)
    in_flight = rig.step(20)  # captured before the silence, still delivered
    assert all(f.t_capture <= t_silence + 1e-9 for f in in_flight)
    rig.mocap.set_silenced(False)
    rig.step(20)
    assert rig.client.stats["dropped"] == rig.mocap.stats["frames_silenced"] > 30


def test_duplicates_and_out_of_order_frames_are_dropped_and_counted(rigs) -> None:
    rig = rigs(exact(), relay=True)
    rig.step(10)
    held: list[bytes] = []

    def swap_pairs(data: bytes) -> list[bytes]:
        held.append(data)
        if len(held) == 2:
            a, b = held
            held.clear()
            return [b, a, b]  # reordered, and the newer one repeated
        return []

    rig.relay.transform = swap_pairs
    new = rig.step(10)
    rig.relay.transform = None
    rig.step(5)
    s = rig.client.stats
    assert s["out_of_order"] == s["duplicates"] == 10  # 20 frames = 10 swapped pairs
    numbers = [f.frame_number for f in new]
    assert numbers == sorted(set(numbers))
    assert s["dropped"] == 10  # each pair's older frame arrived too late


def test_a_bogus_frame_number_costs_a_few_frames_then_the_stream_resyncs(rigs) -> None:
    rig = rigs(exact(), relay=True)
    rig.step(5)
    bogus = bytearray(rig.relay.frames[-1])
    struct.pack_into("<i", bogus, 4, struct.unpack_from("<i", bogus, 4)[0] + 500)
    rig.relay.inject(bytes(bogus))
    assert len(rig.client.poll()) == 1  # it looks like a frame after a gap
    new = rig.step(RESYNC_AFTER)
    s = rig.client.stats
    assert s["out_of_order"] == RESYNC_AFTER - 1 and s["resets"] == 1
    assert len(new) == RESYNC_AFTER + 1  # 2 frames per tick, the first RESYNC_AFTER - 1 lost
    first = new[-1].frame_number + 1
    assert [f.frame_number for f in rig.step(2)] == list(range(first, first + 4))


def test_untracked_body_is_flagged_and_counted(rigs) -> None:
    rig = rigs(exact())

    def pole_lost(t: float) -> dict:
        poses = truth(t)
        del poses["pole"]
        return poses

    new = rig.step(10, poses=pole_lost)
    assert new and all(not f.bodies["pole"].tracking_valid for f in new)
    assert all(f.bodies["vehicle"].tracking_valid for f in new)
    assert rig.client.stats["invalid"] == len(new)


# --------------------------------------------------------------------------- frames


def test_y_up_round_trip_through_planner_frames(rigs) -> None:
    ours = rigs(exact(up_axis="y"), up_axis="y")
    ours.step(20)
    raw = rigs(exact(up_axis="y"), up_axis="z")  # a client that leaves Motive's frame alone
    raw.step(20)
    for f in ours.frames:
        for name, (p, q) in ours.truth[f.frame_number][1].items():
            np.testing.assert_allclose(f.bodies[name].p, p, atol=2e-6)
            np.testing.assert_allclose(f.bodies[name].q, q, atol=2e-6)
    for f in raw.frames:
        for name, (p, q) in raw.truth[f.frame_number][1].items():
            np.testing.assert_allclose(f.bodies[name].p, frames.vec_to_motive_yup(p), atol=2e-6)
            np.testing.assert_allclose(f.bodies[name].q, frames.quat_to_motive_yup(q), atol=2e-6)
            assert f.bodies[name].p[1] == pytest.approx(p[2], abs=2e-6)


# --------------------------------------------------------------------------- bad input


def test_malformed_datagrams_are_counted_and_the_client_keeps_working(rigs) -> None:
    rig = rigs(exact(), relay=True)
    rig.step(5)
    real = rig.relay.frames[-1]
    rng = np.random.default_rng(3)
    junk = [rng.bytes(int(rng.integers(0, 300))) for _ in range(200)]  # random bytes
    junk += [real[:n] for n in range(0, len(real) - 1, 3)]  # truncated, header says more
    for n in range(4, len(real) - 6, 5):  # truncated with a consistent header
        junk.append(struct.pack("<HH", 7, n - 4) + real[4:n])
    huge = bytearray(real)
    struct.pack_into("<i", huge, RB_COUNT_AT, 10**6)
    junk.append(bytes(huge))  # absurd rigid-body count
    junk.append(struct.pack("<HH", 77, 3) + b"abc")  # unknown message id
    for i, data in enumerate(junk):
        rig.relay.inject(data)
        if i % 50 == 49:  # stay within the socket's receive buffer
            assert rig.client.poll() == []
    rig.step(5)
    s = rig.client.stats
    assert s["malformed"] == len(junk) > 250
    assert rig.step(5), "no frames after the junk"
    assert rig.frames[-1].bodies["pole"].tracking_valid

    # Bad values in a well-formed frame: NaN position -> tracking invalid.
    nan_frame = bytearray(rig.relay.frames[-1])
    struct.pack_into("<f", nan_frame, RB_COUNT_AT + 8, math.nan)  # first body's x
    struct.pack_into("<i", nan_frame, 4, struct.unpack_from("<i", nan_frame, 4)[0] + 1)
    rig.relay.inject(bytes(nan_frame))
    (f,) = rig.client.poll()
    assert not f.bodies["vehicle"].tracking_valid and rig.client.stats["bad_values"] == 1

    # A stranger's datagrams never reach the decoder.
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.sendto(real, rig.client.local_address)
    stranger.close()
    rig.step(1)
    assert rig.client.stats["foreign"] == 1


def test_connect_to_nobody_is_a_one_line_error() -> None:
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    try:
        client = MocapClient(server=silent.getsockname())
        with pytest.raises(MocapError, match=r"no NatNet server answered at 127\.0\.0\.1:\d+"):
            client.connect(timeout=0.3)
        client.close()
    finally:
        silent.close()
    with pytest.raises(MocapError, match="up_axis"):
        MocapClient(up_axis="x")


def test_keepalives_and_reconnect_from_the_same_socket(rigs) -> None:
    rig = rigs(exact(), keepalive=0.2)
    connects = rig.mocap.stats["connects"]
    time.sleep(0.25)
    rig.step(1)
    assert rig.client.stats["keepalives_sent"] == 1
    time.sleep(0.7)  # starved for > 3 intervals: the client connects again
    rig.step(2)
    assert rig.client.stats["reconnects"] == 1
    s = rig.mocap.stats
    assert s["keepalives"] == 1 and s["connects"] == connects + 1 and s["clients"] == 1
    assert rig.mocap.clients == [rig.client.local_address]
    assert rig.step(2)


# --------------------------------------------------------------------------- run log


def test_mocap_records_follow_their_schema(rigs) -> None:
    rig = rigs(exact())
    (frame, *_rest) = rig.step(5)
    records = frame.log_records()
    assert [topic for topic, _ in records] == ["/mocap/vehicle", "/mocap/pole"]
    for _topic, msg in records:
        assert isinstance(msg, MocapBody)
        data = msg.to_dict()
        jsonschema.validate(data, MocapBody.json_schema())
        assert data["frame_number"] == frame.frame_number
        assert data["t_capture"] == frame.t_capture and data["t_receive"] == frame.t_receive
        assert len(data["p"]) == 3 and len(data["q"]) == 4


# --------------------------------------------------------------------------- decoder properties


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=400), version=st.sampled_from([(3, 0), (3, 1), (4, 0), (4, 1)]))
def test_decoders_reject_garbage_only_with_value_errors(data: bytes, version) -> None:
    for decode in (
        lambda d: decode_frame(d, version),
        lambda d: decode_model_def(d, version),
        decode_server_info,
    ):
        try:
            decode(data)
        except ValueError:
            pass


@pytest.fixture(scope="module")
def relayed():
    rig = Rig(exact(), relay=True)
    rig.step(5)
    yield rig
    rig.close()


@settings(max_examples=60, deadline=None)
@given(flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 7)), min_size=1, max_size=8))
def test_bit_flipped_frames_never_break_poll(relayed, flips) -> None:
    rig = relayed
    corrupt = bytearray(rig.relay.frames[-1])
    for pos, bit in flips:
        corrupt[pos % len(corrupt)] ^= 1 << bit
    before = rig.client.stats
    rig.relay.inject(bytes(corrupt))
    frames_out = rig.client.poll()
    after = rig.client.stats
    assert after["datagrams"] == before["datagrams"] + 1
    kinds = ("frames", "malformed", "duplicates", "out_of_order", "other")
    outcome = {k: after[k] - before[k] for k in kinds}
    assert sum(outcome.values()) == 1, outcome
    assert len(frames_out) == outcome["frames"]
    for f in frames_out:
        for b in f.bodies.values():
            if b.tracking_valid:
                assert np.all(np.isfinite(b.p)) and abs(np.linalg.norm(b.q) - 1) < 1e-9
    assert rig.step(RESYNC_AFTER), "the stream goes on"


@settings(max_examples=60, deadline=None)
@given(flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 7)), min_size=1, max_size=8))
def test_bit_flipped_frames_never_break_a_lockstep_poll(relayed, flips) -> None:
    """Lockstep: the transmit stamp of a datagram is read in place to decide whether it
    is held (a frame before its tick); a corrupted one is held or decoded, never
    raises, and is decoded (and counted) once it is taken."""
    rig = relayed
    corrupt = bytearray(rig.relay.frames[-1])
    for pos, bit in flips:
        corrupt[pos % len(corrupt)] ^= 1 << bit
    rig.client._lockstep = True
    try:
        before = rig.client.stats
        rig.relay.inject(bytes(corrupt))
        rig.client.poll()  # held, or decoded now
        frames_out = rig.client.poll(ahead=1e12)  # whatever was held: due by then
        after = rig.client.stats
    finally:
        rig.client._lockstep = False
    assert after["datagrams"] == before["datagrams"] + 1
    kinds = ("frames", "malformed", "duplicates", "out_of_order", "other", "foreign")
    assert sum(after[k] - before[k] for k in kinds) == 1
    assert not rig.client._held
    assert len(frames_out) <= 1
    assert rig.step(RESYNC_AFTER), "the stream goes on"


def test_parse_address() -> None:
    assert parse_address("127.0.0.1:1510") == ("127.0.0.1", 1510)
    assert parse_address("mocap.lab") == ("mocap.lab", 1510)
    for bad in ("host:0", "host:x", ":1510", "h:70000"):
        with pytest.raises(MocapError, match="host:port"):
            parse_address(bad)


# --------------------------------------------------------------------------- Motive-like packets

# Hand-built packets with every dataset Motive may stream (byte layout of the NatNet
# SDK's PythonClient), to cover the decoder paths our own server never sends.


def _s(text: str) -> bytes:
    return text.encode() + b"\0"


def _i(*values: int) -> bytes:
    return struct.pack(f"<{len(values)}i", *values)


def _f(*values: float) -> bytes:
    return struct.pack(f"<{len(values)}f", *values)


def _rb(body_id: int, p, q_xyzw, err: float, valid: bool) -> bytes:
    return _i(body_id) + _f(*p, *q_xyzw, err) + struct.pack("<h", 1 if valid else 0)


def _dataset(sized: bool, count: int, body: bytes) -> bytes:
    return _i(count) + (_i(len(body)) if sized else b"") + body


def motive_frame(version: tuple[int, int]) -> bytes:
    sized = version >= (4, 1)
    parts = [_i(4711)]
    parts.append(_dataset(sized, 1, _s("all") + _i(2) + _f(1, 2, 3, 4, 5, 6)))  # marker sets
    parts.append(_dataset(sized, 1, _f(7, 8, 9)))  # legacy unlabeled markers
    bodies = _rb(1, (0.5, -0.25, 1.5), (0.0, 0.0, 0.6, 0.8), 0.0004, True)
    bodies += _rb(2, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), 0.0, False)
    parts.append(_dataset(sized, 2, bodies))
    skeleton = _i(9, 1) + _rb(10, (1, 1, 1), (0, 0, 0, 1), 0.0, True)
    parts.append(_dataset(sized, 1, skeleton))
    if sized:  # assets: id, rigid bodies, markers
        asset = _i(3, 1) + _rb(11, (2, 2, 2), (0, 0, 0, 1), 0.0, True) + _i(0)
        parts.append(_dataset(sized, 1, asset))
    labeled = b"".join(_i(k) + _f(k, k, k, 0.01) + struct.pack("<h", 0) + _f(0.0) for k in (1, 2))
    parts.append(_dataset(sized, 2, labeled))
    plate = _i(1, 2) + _i(1) + _f(0.5) + _i(1) + _f(0.25)  # id, 2 channels of 1 frame
    parts.append(_dataset(sized, 1, plate))
    parts.append(_dataset(sized, 0, b""))  # devices
    suffix = struct.pack("<IIdQQQ", 0, 0, 12.5, 1_000_000, 1_002_000, 1_004_000)
    if sized:  # precision timestamp: NatNet 4.1+ (SDK 4.0's PacketClient.cpp has none)
        suffix += struct.pack("<II", 12, 1 << 31)
    parts.append(suffix + struct.pack("<h", 0) + _i(0))
    payload = b"".join(parts)
    return struct.pack("<HH", 7, len(payload)) + payload


def motive_model_def(version: tuple[int, int]) -> bytes:
    sized, v4 = version >= (4, 1), version >= (4, 0)

    def rb_desc(name: str, body_id: int, markers: int) -> bytes:
        out = _s(name) + _i(body_id, -1) + _f(0, 0, 0) + _i(markers)
        out += _f(*([0.01] * 3 * markers)) + _i(*range(markers))
        if v4:
            out += b"".join(_s(f"{name}_{k}") for k in range(markers))
        return out

    datasets = [
        (0, _s("all") + _i(2) + _s("m1") + _s("m2")),
        (1, rb_desc("vehicle", 1, 3)),
        (2, _s("skel") + _i(9, 1) + rb_desc("skel_hip", 10, 2)),
        (1, rb_desc("pole", 2, 0)),
        (5, _s("cam1") + _f(1, 2, 3) + _f(0, 0, 0, 1)),
    ]
    payload = _i(len(datasets)) + b"".join(
        _i(kind) + (_i(len(body)) if sized else b"") + body for kind, body in datasets
    )
    return struct.pack("<HH", 5, len(payload)) + payload


@pytest.mark.parametrize("version", [(3, 0), (3, 1), (4, 0), (4, 1)])
def test_decoder_reads_full_motive_packets(version) -> None:
    names = decode_model_def(motive_model_def(version)[4:], version)
    assert names == {1: "vehicle", 2: "pole"}
    raw = decode_frame(motive_frame(version)[4:], version)
    assert raw.frame_number == 4711 and raw.timestamp == 12.5
    stamps = (raw.stamp_mid_exposure, raw.stamp_data_received, raw.stamp_transmit)
    assert stamps == (1_000_000, 1_002_000, 1_004_000)
    vehicle, pole = raw.bodies
    assert vehicle.body_id == 1 and vehicle.tracking_valid
    np.testing.assert_allclose(vehicle.position, (0.5, -0.25, 1.5))
    np.testing.assert_allclose(vehicle.quat_xyzw, (0.0, 0.0, 0.6, 0.8), atol=1e-7)
    assert pole.body_id == 2 and not pole.tracking_valid


def test_client_turns_a_motive_frame_into_records(rigs) -> None:
    rig = rigs(exact(), relay=True)  # NatNet 3.1 session
    rig.step(2)
    rig.relay.inject(motive_frame((3, 1)))
    (frame,) = rig.client.poll()
    assert frame.frame_number == 4711
    assert frame.t_capture == pytest.approx(rig.t - 0.004)  # (transmit - mid) / 1 MHz
    v = frame.bodies["vehicle"]
    np.testing.assert_allclose(v.p, (0.5, -0.25, 1.5))
    np.testing.assert_allclose(v.q, (0.8, 0.0, 0.0, 0.6), atol=1e-7)  # (w, x, y, z)
    assert v.mean_error == pytest.approx(0.0004)
    assert not frame.bodies["pole"].tracking_valid
    assert rig.client.stats["invalid"] == 1


def test_frames_left_in_the_socket_keep_their_capture_time(rigs) -> None:
    """A frame read late (this process not scheduled) is not taken for a younger one:
    its capture time comes from Motive's stamp and the clock offset of the
    least-delayed recent frame, not from its own receive time."""
    rig = rigs(exact())
    rng = np.random.default_rng(5)
    read_at = {"t": 0.0}
    rig.client._now = lambda: read_at["t"]  # the client's clock: when it reads
    frames = []
    for k in range(1, 301):
        t = k * TICK
        rig.capture_until(t)
        rig.mocap.service(t)
        late = rng.uniform(0.0, 0.04) if rng.random() < 0.3 else 0.0
        read_at["t"] = t + late
        frames += rig.client.poll()
    assert len(frames) > 500
    late_frames = [f for f in frames if f.t_receive - rig.truth[f.frame_number][0] > 0.031]
    assert len(late_frames) > 50  # the test did delay frames
    for f in frames:
        assert f.t_capture == pytest.approx(rig.truth[f.frame_number][0], abs=1.5e-6)


def test_a_frame_that_comes_during_a_poll_is_not_received_before_it_was_sent(rigs) -> None:
    """Real time: this process held up inside a poll (after its first look at the clock)
    while the next frame comes. That frame's receive time must be read after it is read:
    stamped with the poll's start, it looks delivered before it was sent, ClockSync's
    minimum drops by the hold-up and every capture time of the next seconds is that
    much early (a real-time throw aborted so: 3 ms early at 5 m/s, 15 mm)."""
    rig = rigs(exact())
    clock = {"t": 0.0, "hold_up": None, "held": []}

    def now() -> float:  # the client's clock; a hold-up sends a frame on its first look
        t = clock["t"]
        if clock["hold_up"] is not None:
            t_sent, clock["hold_up"] = clock["hold_up"], None
            capture_and_send(t_sent)
            clock["t"] = t_sent
            clock["held"].append(t_sent)
        return t

    def capture_and_send(t: float) -> None:
        rig.capture_until(t)
        rig.mocap.service(t)
        time.sleep(0.002)  # the datagram through loopback into the client's socket

    rig.client._now = now
    frames = []
    for k in range(1, 201):
        t = k * TICK
        capture_and_send(t - 0.003 if k % 50 == 0 else t)
        clock["t"] = t
        if k % 50 == 0:  # the next frame comes 3 ms after this poll began
            clock["t"], clock["hold_up"] = t - 0.003, t
        frames += rig.client.poll()
    assert len(frames) > 300 and len(clock["held"]) == 4
    for t_sent in clock["held"]:  # what came in the hold-up: received after it
        came = [f for f in frames if t_sent - 0.003 < rig.truth[f.frame_number][0] + 0.03]
        came = [f for f in came if rig.truth[f.frame_number][0] + 0.03 <= t_sent + 1e-9]
        assert came and all(f.t_receive == pytest.approx(t_sent) for f in came)
    assert rig.client.clock_steps[0] == 0 == rig.client.stats["clock_steps"]
    for f in frames:
        t_sent = rig.truth[f.frame_number][0] + 0.03  # the SITL's latency: sent when due
        assert f.t_receive >= t_sent - 1e-9
        assert f.t_capture == pytest.approx(rig.truth[f.frame_number][0], abs=1.5e-6)


def test_clock_offset_steps_are_counted_after_it_settles() -> None:
    """ClockSync's offset is the least-delayed sample of its window: one sample 3 ms
    below the rest moves every later capture time by -3 ms at once, and back when it
    leaves the window; both are steps. The first frames' settling is not."""
    from flightstack.mocap import ClockSync

    sync = ClockSync(window_s=2.0)
    rng = np.random.default_rng(1)
    offsets = []
    for k in range(1200):  # 200 Hz, 6 s; delivery 0.1-0.3 ms, the first frames slower
        t = k * 0.005
        delay = 0.003 / (k + 1) + rng.uniform(1e-4, 3e-4)
        if k == 400:
            delay = -0.0028  # received "before it was sent": a stale receive time
        offsets.append(sync.offset(t + 10.0 + delay, t))
    assert sync.steps == 2 and sync.last_step_s == pytest.approx(0.0029, abs=2e-4)
    offsets = np.array(offsets)
    assert offsets[500] - offsets[399] == pytest.approx(-0.003, abs=3e-4)
    assert abs(offsets[-1] - 10.0001) < 1e-4  # the window forgot it
    sync.reset()
    assert sync.steps == 2  # a server restart does not forget the count


# --------------------------------------------------------------------------- decoder oracle


def _reference_decode_frame(payload: bytes, version: tuple[int, ...]) -> tuple:
    """The frame layout read field by field with a bounds-checked cursor (the decoder's
    first version, kept as the oracle of the offset-arithmetic one)."""
    from flightstack.mocap import _Reader

    i32, rb = struct.Struct("<i"), struct.Struct("<i3f4ffh")
    v = version[:2]
    sized = v >= (4, 1)
    r = _Reader(payload)
    number = r.take(i32)[0]

    def dataset():
        n = r.count()
        if not sized:
            return n, None
        size = r.count(len(payload))
        if r.pos + size > len(payload):
            raise ValueError("overrun")
        return n, r.pos + size

    def skip_to(end, nbytes=0):
        if end is not None:
            r.pos = end
            return True
        r.skip(nbytes)
        return False

    n, end = dataset()
    if not skip_to(end):
        for _ in range(n):
            r.string()
            r.skip(12 * r.count())
    n, end = dataset()
    skip_to(end, 12 * n)
    n, end = dataset()
    bodies = [r.take(rb) for _ in range(n)]
    skip_to(end)
    n, end = dataset()
    if not skip_to(end):
        for _ in range(n):
            r.skip(4)
            r.skip(rb.size * r.count())
    if sized:
        skip_to(dataset()[1])
    n, end = dataset()
    skip_to(end, 26 * n)
    for _ in range(2):
        n, end = dataset()
        if not skip_to(end):
            for _ in range(n):
                r.skip(4)
                for _ in range(r.count()):
                    r.skip(4 * r.count())
    times = r.take(struct.Struct("<IIdQQQ"))[2:]
    if v >= (4, 1):
        r.skip(8)
    (params,) = r.take(struct.Struct("<h"))
    return number, bodies, times, bool(params & 0x02)


def _decoded(payload: bytes, version) -> tuple:
    raw = decode_frame(payload, version)
    bodies = [
        (b.body_id, *b.position, *b.quat_xyzw, b.mean_error, b.tracking_valid) for b in raw.bodies
    ]
    times = (raw.timestamp, raw.stamp_mid_exposure, raw.stamp_data_received, raw.stamp_transmit)
    return raw.frame_number, bodies, times, raw.models_changed


def _outcome(decode, payload, version):
    try:
        return decode(payload, version)
    except ValueError:
        return "malformed"


@settings(max_examples=400, deadline=None)
@given(
    version=st.sampled_from([(3, 0), (3, 1), (4, 0), (4, 1)]),
    edits=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=4),
    cut=st.integers(0, 10**6),
)
def test_decoder_agrees_with_the_reference_on_damaged_motive_frames(version, edits, cut):
    _assert_damaged_agrees(motive_frame(version)[4:], edits, cut, version)


def _assert_damaged_agrees(clean: bytes, edits, cut: int, version) -> None:
    """``clean`` with bytes set (``edits``) and maybe cut: our decoder's outcome is the
    reference decoder's (frame, bodies, ... or "malformed")."""
    payload = bytearray(clean)
    for pos, value in edits:
        payload[pos % len(payload)] = value
    if cut % 3 == 0:
        payload = payload[: cut % (len(payload) + 1)]
    data = bytes(payload)
    ours = _outcome(_decoded, data, version)
    ref = _outcome(_reference_decode_frame, data, version)
    if ref != "malformed":
        ref = (ref[0], [(b[0], *b[1:9], bool(b[9] & 1)) for b in ref[1]], *ref[2:])
    assert repr(ours) == repr(ref)  # repr: NaN equals NaN


def rigid_bodies_only_frame(version: tuple[int, int], n_bodies: int) -> bytes:
    """A frame as Motive streams rigid bodies alone (and our SITL does): the rest empty."""
    sized = version >= (4, 1)
    bodies = b"".join(
        _rb(k + 1, (0.1 * k, -0.2, 1.5), (0.0, 0.0, 0.6, 0.8), 1e-4, k % 2 == 0)
        for k in range(n_bodies)
    )
    parts = [_i(99), _dataset(sized, 0, b""), _dataset(sized, 0, b"")]
    parts.append(_dataset(sized, n_bodies, bodies))
    parts += [_dataset(sized, 0, b"")] * (5 if sized else 4)
    suffix = struct.pack("<IIdQQQ", 0, 0, 3.25, 2_000_000, 2_001_000, 2_002_000)
    if sized:
        suffix += struct.pack("<II", 3, 1 << 30)
    return b"".join(parts) + suffix + struct.pack("<h", 2)


@settings(max_examples=400, deadline=None)
@given(
    version=st.sampled_from([(3, 0), (3, 1), (4, 0), (4, 1)]),
    n_bodies=st.integers(0, 4),
    edits=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=3),
    cut=st.integers(0, 10**6),
)
def test_fixed_offset_reading_of_rigid_body_frames_agrees_with_the_reference(
    version, n_bodies, edits, cut
):
    from flightstack.mocap import _decode_rigid_bodies_only

    clean = rigid_bodies_only_frame(version, n_bodies)
    assert _decode_rigid_bodies_only(clean, version >= (4, 1), version >= (4, 1)) is not None
    if version == (4, 0):  # Motive 3.0: no precision timestamp; reading one would overrun
        assert _decode_rigid_bodies_only(clean, False, True) is None
    _assert_damaged_agrees(clean, edits, cut, version)


def test_frames_from_the_announced_data_port_are_the_servers() -> None:
    """Which of its ports Motive sends unicast frames from is not documented: the
    command port and the data port its server info announces both count as the
    server; any other port is foreign. Real sockets, real datagrams."""
    from sitl import natnet_protocol as proto
    from sitl.natnet_protocol import WireBody

    command = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for s in (command, data, other):
        s.bind(("127.0.0.1", 0))
    client = MocapClient(server=command.getsockname())
    try:
        info = proto.pack_server_info("4.1", data_port=data.getsockname()[1])
        command.sendto(info, client.local_address)
        body = WireBody(1, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0), 0.0, True)
        for k, sender in enumerate((data, other)):
            sender.sendto(
                proto.pack_frame("4.1", 10 + k, [body], 1.0, 1, 2, 3), client.local_address
            )
        deadline = time.monotonic() + 2.0
        while client.stats["datagrams"] < 3 and time.monotonic() < deadline:
            client.poll()
            time.sleep(0.01)
        assert client.stats["datagrams"] == 3
        assert client.stats["foreign"] == 1  # the frame from `other` only
        assert client.stats["malformed"] == 0
    finally:
        client.close()
        for s in (command, data, other):
            s.close()


_f32 = st.one_of(
    st.floats(-3.0, 3.0, width=32), st.sampled_from([0.0, math.nan, math.inf, -math.inf])
)
_body = st.tuples(
    st.sampled_from([1, 2, 7]),  # 7: not in the model definitions
    st.tuples(_f32, _f32, _f32),
    st.one_of(  # unit (as Motive sends it), slightly off, or anything
        st.just((0.0, 0.0, 0.6, 0.8)), st.just((0.0, 0.0, 0.6004, 0.8)), st.tuples(*[_f32] * 4)
    ),
    _f32,
    st.booleans(),
)


def _reference_pose(raw_body, names: dict[int, str], yup: bool) -> tuple:
    """The pose rules on decode_frame's body: tracked, finite and |q| within 1e-3 of 1:
    normalised, (w, x, y, z), Y-up converted; otherwise as sent, not valid."""
    x, y, z = raw_body.position
    qx, qy, qz, qw = raw_body.quat_xyzw
    norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    valid = (
        raw_body.tracking_valid
        and math.isfinite(x + y + z)
        and math.isfinite(norm)
        and abs(norm - 1.0) < 1e-3
    )
    if valid:
        p, q = np.array([x, y, z]), np.array([qw, qx, qy, qz]) / norm
        if yup:
            p, q = frames.vec_from_motive_yup(p), frames.quat_from_motive_yup(q)
    else:
        p, q = np.array([x, y, z]), np.array([qw, qx, qy, qz])
    err = raw_body.mean_error if math.isfinite(raw_body.mean_error) else math.nan
    name = names.get(raw_body.body_id, f"rigid_body_{raw_body.body_id}")
    return raw_body.body_id, name, repr(p.tolist()), repr(q.tolist()), valid, repr(err)


@settings(max_examples=200, deadline=None)
@given(
    version=st.sampled_from([(3, 0), (3, 1), (4, 0), (4, 1)]),
    bodies=st.lists(_body, max_size=4, unique_by=lambda b: b[0]),
    yup=st.booleans(),
)
def test_client_poses_follow_the_decoded_bodies(version, bodies, yup) -> None:
    """The client reads the decoder's body tuples directly (no named tuples): its poses
    are the rules applied to what decode_frame reads, for the fixed-offset frames and
    for full Motive ones."""
    from flightstack.mocap import NAT_FRAMEOFDATA, ServerInfo

    sized = version >= (4, 1)
    rb = b"".join(_rb(*b) for b in bodies)
    parts = [
        _i(5),
        _dataset(sized, 0, b""),
        _dataset(sized, 0, b""),
        _dataset(sized, len(bodies), rb),
    ]
    parts += [_dataset(sized, 0, b"")] * (5 if sized else 4)
    suffix = struct.pack("<IIdQQQ", 0, 0, 3.25, 2_000_000, 2_001_000, 2_002_000)
    suffix += struct.pack("<II", 3, 0) if sized else b""
    payloads = [b"".join(parts) + suffix + struct.pack("<h", 0)]
    payloads.append(motive_frame(version)[4:])  # every dataset: the general decoder
    names = {1: "vehicle", 2: "pole"}
    server = ("127.0.0.1", 1510)
    with MocapClient(server=server, up_axis="y" if yup else "z") as client:
        client._info = ServerInfo("Motive", (3, 1, 0, 0), (*version, 0, 0), 1_000_000)
        client._names = dict(names)
        for k, payload in enumerate(payloads):
            frame = client._handle(struct.pack("<HH", NAT_FRAMEOFDATA, len(payload)) + payload,
                                   server, 1.0 + k)  # fmt: skip
            raw = decode_frame(payload, version)
            want = {}
            for b in raw.bodies:
                ref = _reference_pose(b, names, yup)
                want[ref[1]] = ref
            got = {
                name: (b.id, b.name, repr(b.p.tolist()), repr(b.q.tolist()), b.tracking_valid,
                       repr(b.mean_error))
                for name, b in frame.bodies.items()
            }  # fmt: skip
            assert got == want
            assert frame.frame_number == raw.frame_number and frame.t_receive == 1.0 + k


def test_lockstep_frames_sent_ahead_are_held_to_their_tick_or_taken_meanwhile(rigs) -> None:
    """A lockstep SITL sends a tick's frames right after the marker before it
    (``lockstep_frames_ahead``). A lockstep client holds each until its tick (the
    transmit stamp): ``poll()`` at every tick returns exactly what it returns when the
    frames come with their marker. ``poll(ahead=t_next)`` meanwhile returns the frames
    due by ``t_next`` at once, stamped with that tick, and none of the tick after."""
    seen = {}
    for mode in ("with the marker", "held", "meanwhile"):
        rig = rigs(exact(latency=0.03))
        rig.client._lockstep = True  # as `fly --lockstep` makes it
        out = []
        for k in range(1, 101):
            t = k / 100  # the tick markers' time_boot_ms / 1000
            while (tc := rig.mocap.next_capture_time(rig.last_capture + 1e-9)) <= t + 1e-12:
                rig.mocap.capture(tc, truth(tc))
                rig.last_capture = tc
            rig.mocap.service(t)
            rig.t = t  # the marker of tick k
            taken = rig.client.poll()
            assert all(f.t_receive == t for f in taken)
            out += [(k, f.frame_number, f.t_receive, f.t_capture) for f in taken]
            if mode != "with the marker":
                rig.mocap.send_ahead((k + 1) / 100)
            if mode == "held":  # a look before the next marker finds nothing due
                assert rig.client.poll() == []
            if mode == "meanwhile":  # waiting for the marker of k + 1 (and again)
                for _ in range(2):
                    early = rig.client.poll(ahead=(k + 1) / 100)
                    assert all(f.t_receive == (k + 1) / 100 for f in early)
                    out += [(k + 1, f.frame_number, f.t_receive, f.t_capture) for f in early]
        seen[mode] = (out, rig.client.stats)
    plain, _ = seen["with the marker"]
    assert len(plain) > 180
    for mode in ("held", "meanwhile"):
        got = [f for f in seen[mode][0] if f[0] <= 100]  # not the tick after the last
        assert got == plain, mode  # same frames, same ticks, same stamps
    assert seen["held"][1]["held"] > 180 and seen["held"][1]["ahead"] == 0
    assert seen["meanwhile"][1]["ahead"] > 180
    assert seen["with the marker"][1]["held"] == 0
