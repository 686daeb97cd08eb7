"""Bad input: 10,000 bad datagrams are counted and dropped; the vehicle still answers. Signing."""

from __future__ import annotations

import math
import random
import socket
import struct

import pytest
from pymavlink.dialects.v20 import common as mav2
from sitl_harness import HOVER, LockstepClient, client, client_port, running_sitl, wait_for

M = mav2  # MAVLink 2 message classes (mavutil.mavlink may still be the v1 module)
pytestmark = pytest.mark.slow
KEY = bytes(range(32))


def frames(n_each: dict[str, int], rng: random.Random) -> list[bytes]:
    """Bad datagrams of every kind, shuffled."""
    packer = mav2.MAVLink(None, srcSystem=245, srcComponent=191)
    arm = M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    good = bytes(arm.pack(packer))
    out = []
    for _ in range(n_each["random"]):
        out.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))))
    for _ in range(n_each["truncated"]):
        out.append(good[: rng.randrange(1, len(good))])
    for _ in range(n_each["crc"]):
        buf = bytearray(good)
        buf[-1] ^= 0x5A
        out.append(bytes(buf))
    for _ in range(n_each["mavlink1"]):
        out.append(bytes(arm.pack(packer, force_mavlink1=True)))
    for _ in range(n_each["wrong_target"]):
        other = M.MAVLink_command_long_message(9, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        out.append(bytes(other.pack(packer)))
    for k in range(n_each["absurd"]):
        rates = [math.nan, 0.0, 0.0] if k % 2 else [0.0, 1e6, 0.0]
        sp = M.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], *rates, HOVER)
        out.append(bytes(sp.pack(packer)))
    rng.shuffle(out)
    return out


def test_garbage_is_counted_and_the_vehicle_still_answers():
    n = {"random": 3000, "truncated": 2000, "crc": 2000, "mavlink1": 1500, "wrong_target": 1000,
         "absurd": 500}  # fmt: skip
    assert sum(n.values()) == 10_000
    bad = frames(n, random.Random(3))
    conn = client()
    # the held vehicle's wrong-target commands start the clock: no setpoints, run on fast
    with running_sitl([client_port(conn)], {"clock": {"lockstep_timeout_s": 0.002}}) as srv:
        wait_for(conn, "HEARTBEAT", timeout=10)
        target = srv.mavlink_addresses[0]
        natnet = srv.natnet_address
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
            for i, d in enumerate(bad):
                s.sendto(d, target)
                if i % 10 == 0:
                    s.sendto(d[:40] or b"\x00", natnet)
                if i % 500 == 0:  # let the SITL drain its socket buffer
                    wait_for(conn, ["HEARTBEAT", "SYSTEM_TIME"], timeout=5)
        c = LockstepClient(conn)
        c.markers = 1  # heartbeat already seen

        def script(t, c):
            if not c.received:  # until acknowledged
                c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)

        # The SITL ran on meanwhile (no setpoints: 2 ms a tick): the telemetry queued in
        # our socket is older than the answer, on a slow machine by more than a second
        t_now = wait_for(conn, "SYSTEM_TIME").time_boot_ms / 1000
        c.run(t_now + 30.0, lambda t: ((0.0, 0.0, 0.0), HOVER), script, keep=("COMMAND_ACK",),
              done=lambda c: bool(c.received))  # fmt: skip
        assert c.received and c.received[0].result == M.MAV_RESULT_ACCEPTED
        ep = srv.vehicles[0].endpoints[0]
        st = ep.stats
        assert st["datagrams_in"] >= 10_000
        assert st["datagrams_bad"] >= 10_000 - n["wrong_target"] - n["absurd"]
        assert n["truncated"] <= st["truncated"] <= n["truncated"] + n["random"]
        assert n["crc"] <= st["bad_crc"] <= n["crc"] + n["random"]
        assert n["mavlink1"] <= st["mavlink1"] <= n["mavlink1"] + n["random"] // 50
        assert st["wrong_target"] == n["wrong_target"]
        assert srv.vehicles[0].stats["setpoint_refused_value"] == n["absurd"]
        assert st["garbage"] > 0
        # NatNet still connects after its share of garbage
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(2.0)
            s.sendto(struct.pack("<HH", 0, 0), natnet)  # NAT_CONNECT, empty payload
            reply, _ = s.recvfrom(65536)
            assert struct.unpack_from("<H", reply)[0] == 1  # NAT_SERVERINFO
        assert srv.mocap.stats["malformed"] > 0


def test_signing_rejects_unsigned_and_badly_signed_commands():
    conn = client()
    signing = {"mavlink": {"signing_key": KEY.hex()}}
    with running_sitl([client_port(conn)], signing) as srv:
        conn.setup_signing(KEY, sign_outgoing=True)
        hb = wait_for(conn, "HEARTBEAT", timeout=10)  # verified by pymavlink with the key
        assert hb.get_signed()
        raw_unsigned = mav2.MAVLink(None, srcSystem=245, srcComponent=191)
        raw_wrong = mav2.MAVLink(None, srcSystem=245, srcComponent=191)
        raw_wrong.signing.secret_key = bytes(32)
        raw_wrong.signing.sign_outgoing = True
        raw_wrong.signing.timestamp = 10**12
        arm = M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        target = srv.mavlink_addresses[0]
        c = LockstepClient(conn)
        c.markers = 1

        def script(t, c):
            if math.isclose(t, c_start + 0.05):
                for packer in (raw_unsigned, raw_wrong):
                    conn.port.sendto(bytes(arm.pack(packer)), target)
            if math.isclose(t, c_start + 0.20):
                c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)  # signed with the key

        c_start = 0.0
        c.run(0.5, lambda t: ((0.0, 0.0, 0.0), HOVER), script, keep=("COMMAND_ACK",))
        st = srv.vehicles[0].endpoints[0].stats
        assert st["unsigned_rejected"] >= 1
        assert st["bad_signature"] == 1
        assert [m.result for m in c.received] == [M.MAV_RESULT_ACCEPTED]  # only the signed one
        assert srv.vehicles[0].ap.armed
        assert srv.vehicles[0].ap.setpoints_received > 10  # signed setpoints pass
