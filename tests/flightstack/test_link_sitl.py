"""Both link backends against the real SITL (``python -m sitl`` in its own process).

The SITL is started as a real vehicle would be, over UDP on a free port; the link
listens (``udpin``) and the SITL sends to it (``udpout``). Lockstep runs use
``--duration`` equal to the ticks the test answers, so the SITL ends by itself and
its exit line tells whether it ever had to run on its wall-clock timeout.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from flightstack.clock import LockstepClock, RealTimeClock
from flightstack.link import LinkConfig, LinkError, MavlinkLink
from flightstack.link_mavsdk import MavsdkLink
from planner.config import VehicleConfig

pytestmark = pytest.mark.slow

VEHICLE = VehicleConfig()
HOVER = 9.81


@contextlib.contextmanager
def sitl(port: int, *args: str) -> Iterator[dict]:
    """Run the SITL against ``port``; the yielded dict gets its exit summary."""
    cmd = [sys.executable, "-m", "sitl", "--mavlink", f"udpout:127.0.0.1:{port}"]
    cmd += ["--natnet", "127.0.0.1:0", *args]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    out: dict = {}
    try:
        yield out
    finally:
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.terminate()
            proc.wait(timeout=10)
        err = proc.stderr.read() if proc.stderr else ""
        for line in err.splitlines():
            if line.startswith("sitl: stopped "):
                out.update(json.loads(line[len("sitl: stopped ") :]))
        out["stderr"] = err
        out["returncode"] = proc.returncode


def _fly(link, clock, duration_s: float, script: dict) -> list[int]:
    """Answer markers with hover setpoints up to the SITL's ``--duration``.

    ``script[k]`` runs at the loop's k-th tick; ``script[("omega", k)]`` replaces the
    rates. A blocking command answers the ticks it waits through itself, so the loop
    may see fewer ticks than the SITL sent.
    """
    stamps = []
    k = 0
    while True:
        now = clock.next_tick()
        link.poll()
        stamps.append(round(now * 1000))
        action = script.get(k)
        if action is not None:
            action(now)
        link.send_rates_thrust(now, script.get(("omega", k), [0.0, 0.0, 0.0]), HOVER)
        st = link.state
        if script.get("odometry") and np.all(np.isfinite(st.position)):
            link.send_odometry(now, st.position, st.attitude, st.velocity)  # mocap stand-in
        k += 1
        if link.now() >= duration_s - 1e-9:
            return stamps


def test_pymavlink_lockstep_modes_signs_and_exact_ticks():
    cfg = LinkConfig()
    with MavlinkLink("udpin:127.0.0.1:0", VEHICLE, link_cfg=cfg) as link:
        with sitl(link.local_address[1], "--lockstep", "--duration", "4") as summary:
            link.connect(timeout_s=20)
            clock = LockstepClock(link)
            seen: dict = {}
            script = {
                5: lambda t: seen.update(arm=link.arm()),
                # >= 1 s of setpoint stream before OFFBOARD, as PX4 wants
                120: lambda t: seen.update(offboard=link.set_offboard()),
                # positive seed pitch rate for 0.2 s: thrust tilts towards +x
                **{("omega", k): [0.0, 0.6, 0.0] for k in range(150, 170)},
                200: lambda t: seen.update(
                    mode=link.state.flight_mode, vx=link.state.velocity[0], q=link.state.attitude
                ),
                300: lambda t: seen.update(hold=link.hold()),
                340: lambda t: seen.update(hold_mode=link.state.flight_mode),
                350: lambda t: seen.update(land=link.land()),
                390: lambda t: seen.update(land_mode=link.state.flight_mode),
                "odometry": True,
            }
            stamps = _fly(link, clock, 4.0, script)
        assert summary.get("returncode") == 0, summary.get("stderr")
        assert summary["lockstep_timeouts"] == 0  # every marker answered in time
        assert summary["ticks"] == 400
        assert stamps == [10 * k for k in range(1, 401)]
        assert link.stats.ticks_unanswered == 0
        assert all(seen[c].ok for c in ("arm", "offboard", "hold", "land")), seen
        assert seen["mode"] == "OFFBOARD" and link.state.armed
        assert seen["vx"] > 0.05  # moved towards +x
        assert seen["q"][2] > 0.01  # pitched about +y (FLU) = nose down
        assert seen["hold_mode"] == "AUTO.LOITER" and seen["land_mode"] == "AUTO.LAND"
        assert link.stats.bad_packets == 0 and link.stats.seq_lost == 0
        # ODOMETRY at 50 Hz reached the vehicle's estimator (SYS_STATUS vision bit).
        assert 190 <= link.stats.sent["ODOMETRY"] <= 201 and link.state.vision_ok


def test_heartbeat_watchdog_sees_injected_link_loss():
    with MavlinkLink("udpin:127.0.0.1:0", VEHICLE) as link:
        # Total MAVLink loss 1.0 s after OFFBOARD, for 2 s (beyond COM_OF_LOSS_T).
        with sitl(
            link.local_address[1], "--lockstep", "--duration", "6", "--inject", "link_loss@1.0:2.0"
        ) as summary:
            link.connect(timeout_s=20)
            clock = LockstepClock(link)
            lost_at: list[float] = []
            modes: list[tuple[float, str]] = []

            def watch(now: float) -> None:
                if link.heartbeat_lost(now):
                    lost_at.append(now)
                modes.append((now, link.state.flight_mode))

            script = {5: lambda t: link.arm(), 120: lambda t: link.set_offboard()}
            script.update({k: watch for k in range(121, 600)})
            _fly(link, clock, 6.0, script)
        assert summary.get("returncode") == 0, summary.get("stderr")
        assert lost_at, "the watchdog never fired"
        t_offboard = next(t for t, m in modes if m == "OFFBOARD")
        loss_start, loss_end = t_offboard + 1.0, t_offboard + 3.0
        # With 1 Hz heartbeats the silence crosses 1 s between 1 and 2 s after the
        # last heartbeat before the loss, so 0..1 s after the loss starts.
        assert loss_start <= lost_at[0] <= loss_start + 1.0 + 0.05
        # Heartbeats are back within a heartbeat period after the loss ends.
        assert loss_end <= lost_at[-1] <= loss_end + 1.0 + 0.05 and lost_at[-1] < 5.99
        assert modes[-1][1] != "OFFBOARD"  # the vehicle's failsafe took over


def test_commands_retry_over_a_lossy_link():
    cfg = LinkConfig(command_timeout_s=0.05, command_retries=12)
    with MavlinkLink("udpin:127.0.0.1:0", VEHICLE, link_cfg=cfg) as link:
        with sitl(
            link.local_address[1], "--lockstep", "--duration", "3", "--link-loss", "0.3",
            "--seed", "7",
        ) as summary:  # fmt: skip
            link.connect(timeout_s=20)
            clock = LockstepClock(link)
            results = []
            script = {5: lambda t: results.append(link.arm())}
            for k in (120, 160, 200, 240):
                script[k] = lambda t: results.append(link.set_offboard())
            _fly(link, clock, 3.0, script)
        assert summary.get("returncode") == 0, summary.get("stderr")
        assert all(r.ok for r in results), results
        assert link.stats.command_retries > 0
        assert sum(r.attempts for r in results) > len(results)
        assert link.stats.seq_lost > 0  # the loss shows in the telemetry seq numbers


def test_mavsdk_backend_lockstep_arms_streams_offboard():
    with contextlib.ExitStack() as stack:
        import socket

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        summary = stack.enter_context(sitl(port, "--lockstep", "--duration", "3"))
        link = stack.enter_context(MavsdkLink(f"udpin:127.0.0.1:{port}", VEHICLE))
        link.connect(timeout_s=20)
        assert link.vehicle_hover_thrust == pytest.approx(VEHICLE.hover_thrust, abs=0.01)
        clock = LockstepClock(link)
        seen: dict = {}
        script = {
            5: lambda t: seen.update(arm=link.arm()),
            120: lambda t: seen.update(offboard=link.set_offboard()),
            **{("omega", k): [0.0, 0.6, 0.0] for k in range(150, 170)},
            250: lambda t: seen.update(mode=link.state.flight_mode, vx=link.state.velocity[0]),
        }
        stamps = _fly(link, clock, 3.0, script)
        link.close()
    assert summary.get("returncode") == 0, summary.get("stderr")
    # MAVSDK's own heartbeat starts the SITL before the MavlinkDirect subscription is
    # up, so the first markers may be missed; from then on none is.
    assert stamps[0] < 1000 and stamps[-1] == 3000
    assert np.all(np.diff(stamps) == 10)
    assert seen["arm"].ok and seen["offboard"].ok, seen
    assert seen["mode"] == "OFFBOARD" and seen["vx"] > 0.05


def test_mavsdk_backend_realtime_plugins_fly():
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with sitl(port, "--realtime", "--duration", "4") as summary:
        with MavsdkLink(f"udpin:127.0.0.1:{port}", VEHICLE) as link:
            link.connect(timeout_s=20)
            clock = RealTimeClock(100.0)
            t0 = clock.next_tick()
            seen: dict = {}
            while (now := clock.next_tick()) - t0 < 2.5:
                link.poll()
                dt = now - t0
                if "arm" not in seen:
                    seen["arm"] = link.arm()
                if dt > 1.2 and "offboard" not in seen:
                    seen["offboard"] = link.set_offboard()
                omega = [0.0, 0.6, 0.0] if 1.5 < dt < 1.7 else [0.0, 0.0, 0.0]
                link.send_rates_thrust(now, omega, HOVER)
            seen["mode"] = link.state.flight_mode
            seen["vx"] = link.state.velocity[0]
            seen["age"] = link.heartbeat_age(clock.now())
    assert seen["arm"].ok and seen["offboard"].ok, seen
    assert seen["mode"] == "OFFBOARD"
    assert seen["vx"] > 0.05
    assert seen["age"] < 1.5
    assert np.isfinite(summary.get("t", np.nan))


def _truth(path) -> list:
    import runlog

    return [(topic, t, d) for topic, t, d in runlog.read(str(path)) if topic == "/truth/vehicle"]


def test_lockstep_runs_are_deterministic_through_the_link(tmp_path):
    """Same seed, same script, a lossy link (retries in sim time): identical truth logs.

    The link sends nothing on the wall clock once ticking (heartbeats and command
    retries run in sim time), so the SITL sees the same traffic in both runs.
    """
    logs = []
    for run in range(2):
        log = tmp_path / f"sitl{run}.mcap"
        cfg = LinkConfig(command_timeout_s=0.05, command_retries=12)
        with MavlinkLink("udpin:127.0.0.1:0", VEHICLE, link_cfg=cfg) as link:
            with sitl(
                link.local_address[1], "--lockstep", "--duration", "3", "--seed", "11",
                "--link-loss", "0.2", "--link-delay", "0.01", "--link-jitter", "0.005",
                "--log", str(log),
            ) as summary:  # fmt: skip
                link.connect(timeout_s=20)
                clock = LockstepClock(link)
                script = {5: lambda t: link.arm(), 120: lambda t: link.set_offboard()}
                script.update({("omega", k): [0.0, 0.4, 0.1] for k in range(150, 180)})
                script[200] = lambda t: link.request("hold")
                script["odometry"] = True
                _fly(link, clock, 3.0, script)
        assert summary.get("returncode") == 0, summary.get("stderr")
        assert summary["lockstep_timeouts"] == 0
        logs.append(_truth(log))
    assert len(logs[0]) > 100
    xs = [d["p"][0] for _, _, d in logs[0]]
    assert max(xs) - min(xs) > 0.01  # the vehicle flew: equality is not vacuous
    assert logs[0] == logs[1]


def test_parameters_and_round_trips_over_a_lossy_link():
    """``read_param`` re-sends PARAM_REQUEST_READ until the value comes (30 % loss each
    way), decodes integer parameters byte-wise (PX4's PARAM_ENCODE_BYTEWISE) and gives
    None for a parameter the vehicle lacks; ``round_trip`` times TIMESYNC requests,
    leaving the lost ones out (``flightstack check`` uses both)."""
    import time

    cfg = LinkConfig(command_timeout_s=0.05)
    with MavlinkLink("udpin:127.0.0.1:0", VEHICLE, link_cfg=cfg) as link:
        with sitl(
            link.local_address[1], "--realtime", "--duration", "6", "--link-loss", "0.3",
            "--seed", "3",
        ) as summary:  # fmt: skip
            link.connect(timeout_s=20)
            hover = [link.read_param("MPC_THR_HOVER") for _ in range(5)]
            sysid = link.read_param("MAV_SYS_ID")
            autostart = link.read_param("SYS_AUTOSTART")
            t0 = time.monotonic()
            missing = link.read_param("NO_SUCH_PARAM", timeout_s=0.3)
            waited = time.monotonic() - t0
            rtts = link.round_trip(n=20, timeout_s=2.0)
    assert summary.get("returncode") == 0, summary.get("stderr")
    assert hover == [pytest.approx(VEHICLE.hover_thrust, abs=1e-6)] * 5
    assert sysid == 1 and autostart == 10016 and isinstance(autostart, int)
    assert missing is None and waited >= 0.3
    assert 3 <= len(rtts) < 20, rtts  # about half come back through 30 % loss each way
    assert all(0.0 < r < 0.5 for r in rtts)


KEY = "5a" * 32  # a MAVLink 2 signing secret (32 bytes)


def test_a_signed_link_flies_a_signing_sitl_and_a_wrong_key_is_named():
    """With the vehicle's key the link signs every frame (the SITL drops unsigned
    commands) and accepts the vehicle's signed frames; with another key it hears
    nothing it may believe, and says why. MAVSDK cannot sign: refused up front."""
    cfg = LinkConfig(signing_key=KEY)
    with MavlinkLink("udpin:127.0.0.1:0", VEHICLE, link_cfg=cfg) as link:
        with sitl(
            link.local_address[1], "--lockstep", "--duration", "2", "--signing-key", KEY
        ) as summary:
            link.connect(timeout_s=20)
            clock = LockstepClock(link)
            seen: dict = {}
            script = {
                5: lambda t: seen.update(arm=link.arm()),
                120: lambda t: seen.update(offboard=link.set_offboard()),
                190: lambda t: seen.update(mode=link.state.flight_mode),
                "odometry": True,
            }
            _fly(link, clock, 2.0, script)
        assert summary.get("returncode") == 0, summary.get("stderr")
        assert seen["arm"].ok and seen["offboard"].ok and seen["mode"] == "OFFBOARD", seen
        assert link.stats.bad_packets == 0 and link.state.vision_ok  # signed ODOMETRY too
        assert link.stats.sent["SET_ATTITUDE_TARGET"] >= 190
    other = LinkConfig(signing_key="c3" * 32)
    with MavlinkLink("udpin:127.0.0.1:0", VEHICLE, link_cfg=other) as link:
        with sitl(link.local_address[1], "--realtime", "--duration", "2", "--signing-key", KEY):
            with pytest.raises(LinkError, match="dropped as unsigned or badly signed"):
                link.connect(timeout_s=1.5)
        assert link.stats.bad_packets > 0 and not link.state.connected
    with pytest.raises(LinkError, match="mavsdk cannot sign"):
        MavsdkLink("udpin:127.0.0.1:0", VEHICLE, link_cfg=cfg)
