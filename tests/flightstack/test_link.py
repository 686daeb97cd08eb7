"""MavlinkLink against the scripted vehicle double (link_double.py): real UDP, real bytes."""

from __future__ import annotations

import math
import select
import socket
import struct
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from link_double import PX4_OFFBOARD, ScriptedVehicle
from pymavlink.dialects.v20 import common as mavlink2

from flightstack.link import LinkConfig, LinkError, MavlinkLink, open_transport
from flightstack.telemetry import (
    TelemetryHeartbeat,
    TelemetryLocalPositionNed,
    px4_custom_mode,
    px4_mode_name,
)
from planner import frames
from planner.config import VehicleConfig

FAST = LinkConfig(command_timeout_s=0.1, command_retries=3)


def _link(cfg: LinkConfig = FAST) -> MavlinkLink:
    return MavlinkLink("udpin:127.0.0.1:0", VehicleConfig(), target_system=1, link_cfg=cfg)


def _port(link: MavlinkLink) -> int:
    return link.local_address[1]


def _poll_until(link: MavlinkLink, cond, timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        link.poll()
        time.sleep(0.002)


def test_connect_sees_px4_heartbeat_and_announces_us_as_onboard_computer():
    with _link() as link, ScriptedVehicle(_port(link)) as veh:
        link.connect(timeout_s=3.0)
        assert link.state.connected and link.state.flight_mode == "MANUAL"
        assert not link.state.armed
        _poll_until(link, lambda: len(veh.client_heartbeats) >= 1)
        hb = veh.client_heartbeats[0]
        assert hb.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
        assert hb.autopilot == mavlink2.MAV_AUTOPILOT_INVALID
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (245, 191)


def test_connect_without_vehicle_fails_with_one_line_reason():
    with _link() as link:
        msg = r"no vehicle heartbeat on udpin:127.0.0.1:0 within 0.3 s"
        with pytest.raises(LinkError, match=msg):
            link.connect(timeout_s=0.3)


def test_connect_names_a_non_px4_autopilot():
    ardupilot = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
    with _link() as link, ScriptedVehicle(_port(link), autopilot=ardupilot):
        with pytest.raises(LinkError, match="not PX4"):
            link.connect(timeout_s=0.4)


def test_bad_urls_and_busy_port_are_link_errors():
    with pytest.raises(LinkError, match="bad connection URL"):
        open_transport("carrier-pigeon:1")
    with pytest.raises(LinkError, match="expected HOST:PORT"):
        open_transport("udpin:127.0.0.1")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        with pytest.raises(LinkError, match="cannot open udpin"):
            open_transport(f"udpin:127.0.0.1:{port}")


def test_telemetry_is_converted_to_our_frames_and_logged_with_seq():
    with _link() as link, ScriptedVehicle(_port(link)):
        link.connect(timeout_s=3.0)
        records = []
        _poll_until(link, lambda: records.extend(link.poll()) or link.stats.received.get(
            "LOCAL_POSITION_NED", 0) >= 3)  # fmt: skip
        st_ = link.state
        # The double sends NED (k, 2, -3): ours is (k, -2, 3).
        assert st_.position[1] == pytest.approx(-2.0) and st_.position[2] == pytest.approx(3.0)
        # FRD pitch rate +k rad/s is FLU -k.
        assert st_.omega[1] < 0
        pos = [r for r in records if isinstance(r, TelemetryLocalPositionNed)]
        assert pos and all(r.TOPIC == "/telemetry/LOCAL_POSITION_NED" for r in pos)
        seqs = [r.seq for r in pos]
        assert len(set(seqs)) == len(seqs)
        assert any(isinstance(r, TelemetryHeartbeat) for r in records)
        assert link.stats.seq_lost == 0
        assert pos[0].to_dict()["y"] == pytest.approx(2.0)  # a runlog Message


def test_setpoint_bytes_pin_frd_signs_and_thrust_mapping():
    vehicle = VehicleConfig()
    with _link() as link, ScriptedVehicle(_port(link)) as veh:
        link.connect(timeout_s=3.0)
        omega = np.array([0.5, 1.5, -2.0])  # FLU: roll right... pitch +y (nose down in FLU)
        sp = link.send_rates_thrust(link.now(), omega, 12.0)
        _poll_until(link, lambda: veh.setpoints)
        raw, _ = veh.setpoints[-1]
        # Decode the bytes ourselves: MAVLink 2 header (10 bytes), then the payload
        # in wire order: time_boot_ms u32, q f32[4], rates f32[3], thrust f32, ids, mask.
        assert raw[0] == 0xFD and raw[7] | raw[8] << 8 | raw[9] << 16 == 82
        payload = raw[10 : 10 + raw[1]] + bytes(39 - raw[1])  # MAVLink 2 trims zeros
        ms, qw, qx, qy, qz, p, q, r, thrust, tsys, tcomp, mask = struct.unpack(
            "<I4f3ffBBB", payload[:39]
        )
        assert mask == 128 and (tsys, tcomp) == (1, 1)
        assert (qw, qx, qy, qz) == (1.0, 0.0, 0.0, 0.0)
        assert (p, q, r) == pytest.approx((0.5, -1.5, 2.0))
        assert thrust == pytest.approx(vehicle.accel_to_thrust(12.0), abs=1e-6)
        assert vehicle.thrust_to_accel(thrust) == pytest.approx(12.0, rel=1e-5)
        assert sp.thrust == pytest.approx(thrust, abs=1e-6)
        assert sp.rates_frd == pytest.approx([p, q, r])
        assert sp.omega == omega.tolist() and not sp.saturated


def test_positive_seed_pitch_rate_is_negative_frd_pitch_rate():
    # DESIGN.md: a positive seed pitch rate Omega_y tilts thrust toward +x; in FRD that
    # is a negative pitch rate (nose down towards north).
    assert frames.rates_flu_to_frd([0, 1.0, 0])[1] == -1.0


def test_setpoints_are_clipped_to_the_vehicle_bounds_and_nan_becomes_hover():
    v = VehicleConfig()
    with _link() as link, ScriptedVehicle(_port(link)) as veh:
        link.connect(timeout_s=3.0)
        sp = link.send_rates_thrust(link.now(), [100.0, 0, 0], 100.0)
        assert sp.saturated and sp.omega_sent[0] == v.omega_max and sp.a_q_sent == v.a_q_max
        sp = link.send_rates_thrust(link.now(), [math.nan, 0, 0], 9.0)
        assert sp.omega_sent == [0.0, 0.0, 0.0] and sp.a_q_sent == pytest.approx(9.81)
        assert link.stats.setpoints_nonfinite == 1
        _poll_until(link, lambda: len(veh.setpoints) >= 2)
        assert all(math.isfinite(m.body_roll_rate) for _, m in veh.setpoints)


def test_arm_offboard_hold_land_disarm_against_the_double():
    with _link() as link, ScriptedVehicle(_port(link)) as veh:
        link.connect(timeout_s=3.0)
        res = link.arm()
        assert res.ok and res.result_name == "ACCEPTED" and res.attempts == 1
        _poll_until(link, lambda: link.state.armed)
        for call, mode in (
            (link.set_offboard, "OFFBOARD"),
            (link.hold, "AUTO.LOITER"),
            (link.land, "AUTO.LAND"),
        ):
            assert call().ok
            _poll_until(link, lambda m=mode: link.state.flight_mode == m)
        assert link.disarm().ok
        _poll_until(link, lambda: not link.state.armed)
        assert veh.custom_mode == px4_custom_mode("AUTO.LAND")[0] << 16 | 6 << 24


def test_command_retried_after_dropped_ack():
    with _link() as link, ScriptedVehicle(_port(link), drop_acks=2) as veh:
        link.connect(timeout_s=3.0)
        res = link.arm()
        assert res.ok and res.attempts == 3
        assert link.stats.command_retries == 2
        confirmations = [c.confirmation for c in veh.commands]
        assert confirmations == [0, 1, 2]


def test_command_timeout_and_denial_are_results_not_exceptions():
    cfg = LinkConfig(command_timeout_s=0.05, command_retries=2)
    with (
        _link(cfg) as link,
        ScriptedVehicle(_port(link), drop_acks=100, deny=(mavlink2.MAV_CMD_DO_SET_MODE,)) as veh,
    ):
        link.connect(timeout_s=3.0)
        res = link.arm()
        assert not res.ok and res.result_name == "TIMEOUT" and res.attempts == 3
        assert len(veh.commands) == 3
        veh.drop_acks = 0
        res = link.set_offboard()
        assert not res.ok and res.result_name == "DENIED" and res.attempts == 1


def test_setpoints_keep_streaming_while_a_command_waits():
    cfg = LinkConfig(command_timeout_s=0.1, command_retries=2, setpoint_rate_hz=100)
    with _link(cfg) as link, ScriptedVehicle(_port(link), drop_acks=2) as veh:
        link.connect(timeout_s=3.0)
        link.send_rates_thrust(link.now(), [0, 0, 0], 9.81)
        before = len(veh.setpoints)
        assert link.arm().ok  # ~0.2 s of waiting
        _poll_until(link, lambda: len(veh.setpoints) > before + 5)
        assert link.stats.keepalive_setpoints > 5


def test_heartbeat_watchdog_sees_silence():
    with _link() as link, ScriptedVehicle(_port(link), silent_after=0.3):
        link.connect(timeout_s=3.0)
        assert not link.heartbeat_lost(time.monotonic())
        end = time.monotonic() + 0.3 + link.cfg.heartbeat_timeout_s + 0.2
        while time.monotonic() < end:  # the loop polls all the while
            link.poll()
            time.sleep(0.01)
        now = time.monotonic()
        assert link.heartbeat_age(now) > link.cfg.heartbeat_timeout_s
        assert link.heartbeat_lost(now)


def test_odometry_is_frd_rate_limited_and_body_velocity():
    with _link(LinkConfig(odometry_rate_hz=50)) as link, ScriptedVehicle(_port(link)) as veh:
        link.connect(timeout_s=3.0)
        yaw90 = frames.quat_from_axis_angle([0, 0, 1], math.pi / 2)  # nose to our +y
        t0 = link.now()
        sent = [link.send_odometry(t0 + i * 0.005, [1.0, 2.0, 3.0], yaw90, [0.0, 1.0, 0.0])
                for i in range(20)]  # fmt: skip
        assert sum(sent) == 5  # 200 Hz in, 50 Hz out
        _poll_until(link, lambda: len(veh.odometry) >= 5)
        m = veh.odometry[0]
        assert (m.frame_id, m.child_frame_id) == (20, 12)  # LOCAL_FRD, BODY_FRD
        assert (m.x, m.y, m.z) == pytest.approx((1.0, -2.0, -3.0))
        # Flying along the nose: body-frame velocity is forward.
        assert (m.vx, m.vy, m.vz) == pytest.approx((1.0, 0.0, 0.0), abs=1e-6)
        assert m.estimator_type == mavlink2.MAV_ESTIMATOR_TYPE_MOCAP


def test_vehicle_timesync_requests_are_answered_in_the_odometry_clock():
    """PX4 sends TIMESYNC requests (tc1 = 0) and converts our ODOMETRY time_usec to its
    own clock with the answers: tc1 is our time in ns on the clock of time_usec."""
    with _link() as link, ScriptedVehicle(_port(link)) as veh:
        link.connect(timeout_s=3.0)
        veh.send(mavlink2.MAVLink_timesync_message(0, 123_456_789))
        _poll_until(link, lambda: link.stats.timesync_answered == 1)
        t = link.now()
        assert link.send_odometry(t, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        _poll_until(link, lambda: veh.timesyncs and veh.odometry)
        (answer,) = veh.timesyncs
        assert answer.ts1 == 123_456_789 and answer.tc1 > 0
        # answered just before the ODOMETRY went out, on the same clock
        lag_us = veh.odometry[0].time_usec - answer.tc1 / 1000.0
        assert 0.0 <= lag_us < 50_000.0, lag_us
        # an answer to one of ours (tc1 != 0) is a round trip, not a request
        veh.send(mavlink2.MAVLink_timesync_message(5, 1))
        link.poll()
        time.sleep(0.05)
        link.poll()
        assert link.stats.timesync_answered == 1 and len(veh.timesyncs) == 1


def test_malformed_datagrams_are_counted_and_dropped():
    rng = np.random.default_rng(4)
    with _link() as link, ScriptedVehicle(_port(link)) as veh:
        link.connect(timeout_s=3.0)
        good = mavlink2.MAVLink_local_position_ned_message(1, 7.0, 0, 0, 0, 0, 0).pack(veh.mav)
        for i in range(300):
            kind = i % 3
            if kind == 0:
                veh.send_raw(rng.bytes(int(rng.integers(1, 300))))
            elif kind == 1:
                veh.send_raw(good[: int(rng.integers(1, len(good) - 1))])  # truncated
            else:
                bad = bytearray(good)
                bad[-1] ^= 0xFF  # CRC
                veh.send_raw(bytes(bad))
        _poll_until(link, lambda: link.stats.bad_packets >= 200)
        n = link.stats.received.get("HEARTBEAT", 0)
        _poll_until(link, lambda: link.stats.received.get("HEARTBEAT", 0) > n)  # still alive


def test_nan_telemetry_is_counted_not_applied():
    with _link() as link, ScriptedVehicle(_port(link)) as veh:
        link.connect(timeout_s=3.0)
        veh.send(mavlink2.MAVLink_local_position_ned_message(1, math.nan, 0, 0, 0, 0, 0))
        veh.send(mavlink2.MAVLink_attitude_quaternion_message(1, 0, 0, 0, 0, 0, 0, 0))
        _poll_until(link, lambda: link.stats.invalid_values >= 2)
        assert np.all(np.isfinite(link.state.attitude))


@given(st.integers(min_value=0, max_value=255), st.integers(min_value=0, max_value=255))
@settings(max_examples=200, deadline=None)
def test_px4_mode_encoding_roundtrip(main, sub):
    name = px4_mode_name(main << 16 | sub << 24)
    if name.startswith("UNKNOWN") or "UNKNOWN" in name:
        return
    m, s = px4_custom_mode(name)
    assert m == main and (s == sub if main == 4 else s == 0)


def test_offboard_mode_decodes():
    assert px4_mode_name(PX4_OFFBOARD) == "OFFBOARD"
    assert px4_mode_name(4 << 16 | 3 << 24) == "AUTO.LOITER"


def test_tcp_transport_reassembles_a_byte_stream():
    """tcp: the stream is cut at arbitrary points; the parser must reassemble frames."""
    import threading

    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    got: list = []

    class _Null:
        def write(self, _data: bytes) -> None:
            pass

    def serve() -> None:
        conn, _ = server.accept()
        mav = mavlink2.MAVLink(_Null(), srcSystem=1, srcComponent=1)
        parser = mavlink2.MAVLink(_Null())
        data = b""
        for _ in range(3):
            hb = mavlink2.MAVLink_heartbeat_message(2, 12, 1, 1 << 16, 4, 3).pack(mav)
            pos = mavlink2.MAVLink_local_position_ned_message(5, 1.0, 2.0, 3.0, 0, 0, 0).pack(mav)
            data += hb + pos
        for i in range(0, len(data), 3):  # 3-byte chunks
            conn.sendall(data[i : i + 3])
            time.sleep(0.0005)
        conn.settimeout(2.0)
        try:
            while len(got) < 1:
                got.extend(parser.parse_buffer(conn.recv(4096)) or [])
        except TimeoutError:
            pass
        conn.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    with MavlinkLink(f"tcp:127.0.0.1:{port}", VehicleConfig(), link_cfg=FAST) as link:
        link.connect(timeout_s=3.0)
        _poll_until(link, lambda: link.stats.received.get("LOCAL_POSITION_NED", 0) >= 3)
        assert link.state.position[2] == pytest.approx(-3.0)
        assert link.stats.bad_packets == 0
        thread.join(timeout=3)
    server.close()
    assert got and got[0].get_type() == "HEARTBEAT"  # we announced ourselves over TCP


_RATE = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False)


@given(
    st.tuples(_RATE, _RATE, _RATE),
    st.floats(min_value=1.0, max_value=20.0, allow_nan=False),
    st.sampled_from([0.0, 0.3, 1.0]),
)
@settings(max_examples=150, deadline=None)
def test_wire_encoding_property(omega, a_q, curve):
    """Any in-bounds command: the bytes on the wire carry (p, -q, -r) and a thrust that
    the vehicle's own mapping turns back into a_q (what the SITL decodes)."""
    vehicle = VehicleConfig(thrust_curve=curve)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(2.0)
        port = rx.getsockname()[1]
        with MavlinkLink(f"udpout:127.0.0.1:{port}", vehicle, link_cfg=FAST) as link:
            sp = link.send_rates_thrust(0.0, omega, a_q)
            data, _ = rx.recvfrom(65535)
    msg = mavlink2.MAVLink(None).decode(bytearray(data))
    assert msg.get_type() == "SET_ATTITUDE_TARGET" and msg.type_mask == 128
    p, q, r = omega
    # float32 on the wire
    assert msg.body_roll_rate == pytest.approx(p, abs=1e-5)
    assert msg.body_pitch_rate == pytest.approx(-q, abs=1e-5)
    assert msg.body_yaw_rate == pytest.approx(-r, abs=1e-5)
    assert 0.0 <= msg.thrust <= 1.0
    assert vehicle.thrust_to_accel(msg.thrust) == pytest.approx(a_q, rel=1e-5, abs=1e-5)
    assert not sp.saturated


def test_serial_transport_over_a_pty():
    """A serial URL (``/dev/...:BAUD``) on a pseudo-terminal: the vehicle writes the master."""
    import os

    master, slave = os.openpty()
    path = os.ttyname(slave)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        with MavlinkLink(f"{path}:921600", VehicleConfig(), link_cfg=FAST) as link:
            hb = mavlink2.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3).pack(mav)
            os.write(master, hb[:5])
            os.write(master, hb[5:])
            link.connect(timeout_s=3.0)
            assert link.state.armed and link.state.flight_mode == "OFFBOARD"
            link.send_rates_thrust(0.0, [0.0, 0.0, 0.0], 9.81)
            parser = mavlink2.MAVLink(None)
            got: list = []
            deadline = time.monotonic() + 2.0
            while "SET_ATTITUDE_TARGET" not in got and time.monotonic() < deadline:
                if select.select([master], [], [], 0.1)[0]:  # never block the test
                    data = os.read(master, 4096)
                    got += [m.get_type() for m in parser.parse_buffer(data) or []]
            assert "HEARTBEAT" in got and "SET_ATTITUDE_TARGET" in got
    finally:
        os.close(master)
        os.close(slave)


def test_request_completes_in_poll_without_blocking_the_loop():
    with _link() as link, ScriptedVehicle(_port(link), drop_acks=1) as veh:
        link.connect(timeout_s=3.0)
        pc = link.request("arm")
        assert not pc.done  # returned at once, before any ACK
        sent = 0
        deadline = time.monotonic() + 3.0
        while not pc.done and time.monotonic() < deadline:
            link.send_rates_thrust(time.monotonic(), [0, 0, 0], 9.81)  # the loop streams on
            sent += 1
            link.poll()
            time.sleep(0.01)
        assert pc.done and pc.result.ok and pc.result.attempts == 2
        assert sent >= 5 and link.stats.keepalive_setpoints == 0
        assert veh.armed
        with pytest.raises(ValueError, match="unknown action 'jump'"):
            link.request("jump")


def test_duplicated_datagrams_are_applied_once():
    with _link() as link, ScriptedVehicle(_port(link)) as veh:
        link.connect(timeout_s=3.0)
        # Its own component (own seq stream): the double's thread cannot interleave.
        other = mavlink2.MAVLink(None, srcSystem=1, srcComponent=2)
        frame = mavlink2.MAVLink_statustext_message(6, b"hello").pack(other)
        for _ in range(3):
            veh.send_raw(frame)  # the link duplicated it
        texts = []
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and link.stats.seq_duplicates < 2:
            texts += [r.text for r in link.poll() if r.TOPIC == "/telemetry/STATUSTEXT"]
            time.sleep(0.005)
        texts += [r.text for r in link.poll() if r.TOPIC == "/telemetry/STATUSTEXT"]
        assert texts == ["hello"] and link.stats.seq_duplicates == 2


def test_lockstep_messages_held_to_the_next_tick_go_out_with_its_setpoint():
    """ODOMETRY sent after tick 1's setpoint waits for marker 2 and then travels in one
    datagram with tick 2's setpoint, in order; in a tick without a setpoint it goes
    out before the link waits for the next marker."""
    from flightstack.clock import LockstepClock

    p, q, v = [1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    with (
        _link(LinkConfig(odometry_rate_hz=100)) as link,
        ScriptedVehicle(_port(link), lockstep=True, ticks=4) as veh,
    ):
        link.connect(timeout_s=3.0)
        clock = LockstepClock(link)
        now = clock.next_tick()
        link.send_rates_thrust(now, [0.0, 0.0, 0.0], 9.81)
        assert link.send_odometry(now, p, q, v)  # held: tick 1 is answered
        now = clock.next_tick()
        link.send_rates_thrust(now, [0.0, 0.0, 0.0], 9.81)
        _poll_until(link, lambda: len(veh.setpoints) >= 2)
        raw, _ = veh.setpoints[1]
        parser = mavlink2.MAVLink(None)
        frames_in = parser.parse_buffer(raw)
        assert [m.get_type() for m in frames_in] == ["ODOMETRY", "SET_ATTITUDE_TARGET"]
        assert (frames_in[1].get_seq() - frames_in[0].get_seq()) % 256 == 1
        assert link.send_odometry(now + 0.01, p, q, v)  # held to tick 3
        clock.next_tick()  # tick 3: nothing of ours goes out in it ...
        assert len(veh.odometry) == 1
        clock.next_tick()  # ... so its due ODOMETRY went out before this wait
        _poll_until(link, lambda: len(veh.odometry) >= 2)
        assert link.stats.sent["ODOMETRY"] == 2 and link.stats.ticks_unanswered == 1


def test_non_finite_odometry_is_counted_not_sent():
    with _link(LinkConfig(odometry_rate_hz=50)) as link:
        q = [1.0, 0.0, 0.0, 0.0]
        assert not link.send_odometry(1.0, [math.nan, 0.0, 0.0], q, [0.0, 0.0, 0.0])
        assert not link.send_odometry(2.0, [0.0, 0.0, 0.0], [math.inf, 0, 0, 0], [0.0] * 3)
        assert not link.send_odometry(3.0, [0.0, 0.0, 0.0], [0.0] * 4, [0.0] * 3)  # no norm
        assert link.stats.invalid_values == 3 and "ODOMETRY" not in link.stats.sent


def test_lockstep_wait_polls_and_does_idle_work_until_the_marker():
    """While it polls for the next marker the link runs its idle work (the run log's
    encoding) to the end, and still takes every marker in order."""
    from flightstack.clock import LockstepClock

    done = []

    def work() -> int:
        if len(done) < 50:
            done.append(time.monotonic())
            return 1
        return 0

    with (
        _link(LinkConfig(lockstep_spin_s=0.05)) as link,
        ScriptedVehicle(_port(link), lockstep=True, ticks=3) as veh,
    ):
        link.connect(timeout_s=3.0)
        link.idle_work = work
        clock = LockstepClock(link)
        times = []
        for _ in range(3):
            times.append(clock.next_tick())
            link.send_rates_thrust(times[-1], [0.0, 0.0, 0.0], 9.81)
        _poll_until(link, lambda: len(veh.setpoints) >= 3)
    assert len(done) == 50
    assert times == [ms / 1000.0 for ms in veh.markers_sent[:3]]


def test_lockstep_wait_does_the_meanwhile_work_when_its_descriptor_turns_readable():
    """``wait_tick(meanwhile=(fd, work))`` calls ``work`` when ``fd`` has data while no
    marker is there yet (the mocap frames a SITL sends ahead), then still returns the
    marker; ``next_tick_time`` is the last marker plus the markers' spacing."""
    import socket

    from flightstack.clock import LockstepClock

    with (
        _link(LinkConfig(lockstep_spin_s=0.01)) as link,
        ScriptedVehicle(_port(link), lockstep=True, ticks=3) as veh,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as frames_in,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender,
    ):
        frames_in.bind(("127.0.0.1", 0))
        link.connect(timeout_s=3.0)
        clock = LockstepClock(link)
        t1 = clock.next_tick()
        assert link.next_tick_time() is None  # one marker: no spacing yet
        calls = []

        def work() -> None:
            calls.append(frames_in.recv(100))
            # the vehicle's next marker waits for this setpoint: it cannot be there yet
            link.send_rates_thrust(t1, [0.0, 0.0, 0.0], 9.81)

        sender.sendto(b"frame", frames_in.getsockname())
        t2 = clock.next_tick((frames_in.fileno(), work))
        assert calls == [b"frame"]
        assert link.next_tick_time() == pytest.approx(t2 + (t2 - t1), abs=1e-12)
        link.send_rates_thrust(t2, [0.0, 0.0, 0.0], 9.81)
        t3 = clock.next_tick((frames_in.fileno(), work))  # nothing readable: no call
        assert calls == [b"frame"]
    assert [t1, t2, t3] == [ms / 1000.0 for ms in veh.markers_sent[:3]]


def test_lockstep_poll_keeps_the_tick_timeout():
    with _link(LinkConfig(lockstep_spin_s=0.01)) as link:
        link.enable_lockstep()
        link.idle_work = lambda: 0
        t0 = time.monotonic()
        with pytest.raises(LinkError, match="no SYSTEM_TIME tick marker"):
            link.wait_tick(timeout_s=0.2)
        assert time.monotonic() - t0 >= 0.2


def test_wire_fields_of_the_per_tick_handlers_are_pymavlinks():
    from flightstack.link import WIRE_FIELDS

    for name, fields in WIRE_FIELDS.items():
        cls = mavlink2.mavlink_map[getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")]
        assert tuple(cls.ordered_fieldnames) == fields, name


_tel = st.one_of(
    st.floats(-2.0, 2.0, width=32), st.sampled_from([0.0, 1.0, math.nan, math.inf, -math.inf])
)


@st.composite
def _ticks(draw) -> list[bytes]:
    """Datagrams as the SITL sends them: telemetry (random values, NaN and inf too,
    quaternions near and far from unit), then the tick's SYSTEM_TIME marker; some
    datagrams duplicated, some sequence numbers skipped."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for k in range(1, draw(st.integers(1, 6)) + 1):
        ms = 10 * k
        msgs = []
        for kind in draw(st.lists(st.sampled_from("AQPOH"), max_size=6)):
            v = draw(st.lists(_tel, min_size=7, max_size=7))
            if kind == "A":
                msgs.append(mavlink2.MAVLink_attitude_message(ms, *v[:6]))
            elif kind == "Q":
                if draw(st.booleans()):
                    v[:4] = [1.0, v[1] * 0.01, 0.0, 0.0]
                msgs.append(mavlink2.MAVLink_attitude_quaternion_message(ms, *v, [0] * 4))
            elif kind == "P":
                msgs.append(mavlink2.MAVLink_local_position_ned_message(ms, *v[:6]))
            elif kind == "O":
                nan21 = [math.nan] * 21
                msgs.append(mavlink2.MAVLink_odometry_message(
                    ms * 1000, 1, 8, *v[:3], [1.0, 0, 0, 0], *v[3:6], 0, 0, 0,
                    nan21, nan21, 0, 0, 100))  # fmt: skip
            else:
                msgs.append(mavlink2.MAVLink_heartbeat_message(2, 12, 129, PX4_OFFBOARD, 4, 3))
        msgs.append(mavlink2.MAVLink_system_time_message(ms * 1000, ms))
        frames_ = []
        for m in msgs:
            frames_.append(bytes(m.pack(mav)))
            mav.seq = (mav.seq + draw(st.sampled_from([1, 1, 1, 2]))) % 256
        out += [b"".join(frames_)] * draw(st.sampled_from([1, 1, 1, 2]))
    return out


def _fly_ticks(datagrams: list[bytes]) -> tuple[list[bytes], str, str]:
    """Feed the datagrams to a lockstep link over UDP: its records, state and stats."""
    records = []
    with _link() as link, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        link.enable_lockstep()
        for data in datagrams:
            tx.sendto(data, ("127.0.0.1", _port(link)))
        while link.stats.ticks < len({d[-20:] for d in datagrams}):  # duplicates: one tick
            link.wait_tick(timeout_s=2.0)
            records += link.poll()
        time.sleep(0.01)
        link._pump(stop_at_marker=False)  # nothing left over
        records += link.poll()
        return [r.to_json() for r in records], repr(link.state), link.stats.to_json()


@given(_ticks())
@settings(max_examples=30, deadline=None)
def test_hand_decoded_telemetry_is_applied_as_pymavlinks(datagrams):
    # The per-tick handlers read the payload's wire tuple: one unpack of our hand
    # decode, or pymavlink's parsed fields (its path for damaged datagrams, MAVSDK's)
    from unittest import mock

    from flightstack import mavcodec

    fast = _fly_ticks(datagrams)
    with mock.patch.object(mavcodec, "decode_datagram", lambda data: None):
        reference = _fly_ticks(datagrams)
    assert fast == reference
    assert any(b"SYSTEM_TIME" in r or b"time_unix_usec" in r for r in fast[0])
