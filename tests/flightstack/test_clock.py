"""Clocks: lockstep follows the tick markers exactly; real time does not drift."""

from __future__ import annotations

import time

import pytest
from link_double import ScriptedVehicle

from flightstack.clock import LockstepClock, RealTimeClock
from flightstack.link import LinkConfig, LinkError, MavlinkLink
from planner.config import VehicleConfig


def _link(**cfg) -> MavlinkLink:
    return MavlinkLink(
        "udpin:127.0.0.1:0", VehicleConfig(), target_system=1, link_cfg=LinkConfig(**cfg)
    )


@pytest.mark.parametrize("burst", [1, 3])
def test_lockstep_clock_follows_every_marker_in_order(burst):
    """burst=3: the vehicle sends three ticks without waiting (a SITL running on after
    its wall timeout); the clock must still hand out each marker once, in order, with
    the state of exactly that tick."""
    n = 60
    with (
        _link() as link,
        ScriptedVehicle(link.local_address[1], lockstep=True, ticks=n, burst=burst) as veh,
    ):
        link.connect(timeout_s=3.0)
        clock = LockstepClock(link)
        times, xs = [], []
        for _ in range(n):
            now = clock.next_tick()
            records = link.poll()
            # Sent at the end of this tick: stamped with its time, never an earlier one.
            expected = (0.0, now) if not times else (now,)  # 0.0: heard before tick 1
            assert records and all(r.t in expected for r in records)
            assert link.state.position_time == now
            times.append(now)
            xs.append(link.state.position[0])
            sp = link.send_rates_thrust(now, [0.0, 0.0, 0.0], 9.81)
            assert sp.sent and sp.time_boot_ms == round(now * 1000)
        assert times == [k * 10 / 1000 for k in range(1, n + 1)]  # time_boot_ms / 1000
        assert xs == [float(k) for k in range(1, n + 1)]  # never ahead of the tick
        deadline = time.monotonic() + 2
        while len(veh.setpoints) < n and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [m.time_boot_ms for _, m in veh.setpoints] == veh.markers_sent


def test_lockstep_sends_one_setpoint_per_marker():
    with _link() as link, ScriptedVehicle(link.local_address[1], lockstep=True, ticks=5) as veh:
        link.connect(timeout_s=3.0)
        clock = LockstepClock(link)
        now = clock.next_tick()
        assert link.send_rates_thrust(now, [0, 0, 0], 9.81).sent
        second = link.send_rates_thrust(now, [0, 0, 0], 9.81)
        assert not second.sent and link.stats.setpoints_suppressed == 1
        clock.next_tick()
        assert link.tick_time_boot_ms == 20
        time.sleep(0.05)
        assert len(veh.setpoints) == 1


def test_lockstep_command_keeps_ticking_in_sim_time():
    """A lost ACK in lockstep: the link answers every tick with the held setpoint and
    retries after command_timeout_s of sim time, so the sim never stalls."""
    with (
        _link(command_timeout_s=0.05, command_retries=3) as link,
        ScriptedVehicle(link.local_address[1], lockstep=True, ticks=200, drop_acks=1) as veh,
    ):
        link.connect(timeout_s=3.0)
        clock = LockstepClock(link)
        now = clock.next_tick()
        link.send_rates_thrust(now, [0, 0, 0], 9.81)
        res = link.arm()
        assert res.ok and res.attempts == 2
        assert link.stats.keepalive_setpoints >= 4  # ~0.05 s of sim time at 10 ms ticks
        assert link.stats.ticks_unanswered == 0
        after = clock.next_tick()
        assert after == pytest.approx(link.now())
        link.send_rates_thrust(after, [0, 0, 0], 9.81)
        time.sleep(0.05)
        stamps = [m.time_boot_ms for _, m in veh.setpoints]
        assert stamps == veh.markers_sent[: len(stamps)]  # one per marker, in order


def test_lockstep_tick_timeout_is_a_link_error():
    with (
        _link(tick_timeout_s=0.2) as link,
        ScriptedVehicle(link.local_address[1], lockstep=True, ticks=1),
    ):
        link.connect(timeout_s=3.0)
        clock = LockstepClock(link)
        clock.next_tick()
        with pytest.raises(LinkError, match="no SYSTEM_TIME tick marker"):
            clock.next_tick()


def test_realtime_clock_has_no_drift():
    clock = RealTimeClock(100.0)
    t_first = clock.next_tick()
    for _ in range(200):
        t_last = clock.next_tick()
    elapsed = t_last - t_first
    # Absolute deadlines: the last tick was scheduled a whole number of periods after
    # the first (200, plus any deadlines skipped after overruns); errors never add up.
    k = (clock.last_deadline - t_first) / 0.01
    assert k == pytest.approx(round(k), abs=1e-6)
    assert 200 <= round(k) <= 200 + clock.overruns
    assert t_last - clock.last_deadline == pytest.approx(clock.lateness[-1])
    assert 2.0 - 1e-9 <= elapsed < 4.0  # never early; a generous window for a busy machine
    assert clock.ticks == 201 and len(clock.lateness) == 201
    assert all(late >= 0 for late in clock.lateness)


def test_realtime_clock_skips_missed_deadlines_after_an_overrun():
    clock = RealTimeClock(100.0)
    t0 = clock.next_tick()
    clock.next_tick()
    time.sleep(0.055)  # a stall of 5+ periods
    clock.next_tick()
    assert clock.overruns >= 4
    skipped = clock.overruns
    clock.next_tick()
    # Still on the original grid: the next tick is a whole number of periods after t0,
    # and no burst of catch-up ticks (each missed deadline was skipped).
    k = (clock.last_deadline - t0) / clock.period
    assert k == pytest.approx(round(k), abs=1e-6) and round(k) >= 7
    assert round(k) == 3 + skipped
    assert clock.jitter_stats()["ticks"] == 4


def test_hold_until_a_phase_of_the_tick_never_returns_before_it():
    """[timing] send_phase_s: the setpoint goes out at a fixed phase of its tick, so
    hold_until returns no earlier than that past the tick's scheduled start, and at
    once (False) when the tick's work already took longer."""
    clock = RealTimeClock(100.0)
    assert not clock.hold_until(0.001)  # no tick yet
    clock.next_tick()
    for k in range(5):
        clock.next_tick()
        if k % 2:
            time.sleep(0.004)  # the command took longer than the phase
            assert not clock.hold_until(0.003)
        else:  # (True unless this process stalled 3 ms: either way not before)
            clock.hold_until(0.003)
            assert time.monotonic() >= clock.last_deadline + 0.003


def test_realtime_clock_rejects_bad_rate():
    with pytest.raises(ValueError, match="rate_hz"):
        RealTimeClock(0.0)


def test_lockstep_messages_after_the_setpoint_wait_for_the_next_marker():
    """After tick k's setpoint the SITL steps on; a command sent then could land in tick
    k+1 or k+2 depending on the wall clock. The link holds it until marker k+1, so the
    vehicle always gets it while waiting for that tick's setpoint."""
    with _link() as link, ScriptedVehicle(link.local_address[1], lockstep=True, ticks=40) as veh:
        link.connect(timeout_s=3.0)
        clock = LockstepClock(link)
        pending = []
        for k in range(30):
            now = clock.next_tick()
            link.poll()
            if k == 3:
                pending.append(link.request("arm"))  # before the setpoint: goes at once
            link.send_rates_thrust(now, [0.0, 0.0, 0.0], 9.81)
            if k in (10, 20):
                pending.append(link.request("hold"))  # after it: held to the next marker
        assert all(pc.done and pc.result.ok for pc in pending)
        time.sleep(0.05)
        # Each arrived while the vehicle waited for the setpoint of its latest marker.
        assert veh.command_arrivals == [(4, 3), (12, 11), (22, 21)]
        assert link.stats.keepalive_setpoints == 0


def test_realtime_clock_shift_moves_the_grid_not_the_count():
    clock = RealTimeClock(100.0)
    t0 = clock.next_tick()
    clock.shift(0.0003)
    clock.shift(-0.0001)
    clock.next_tick()
    # a stall of this (shared) machine skips deadlines: those skipped before the last
    # tick move its deadline; those skipped at it move the next one only
    skipped_before = clock.overruns
    clock.next_tick()
    k = (clock.last_deadline - t0 - 0.0002) / clock.period
    assert k == pytest.approx(round(k), abs=1e-6) and round(k) == 2 + skipped_before
    assert clock.shifted_s == pytest.approx(0.0002)
    assert clock.last_late == clock.lateness[-1] >= 0.0


def test_realtime_priority_is_fifo_when_granted_and_unchanged_when_not():
    """In a child process (the test runner keeps normal scheduling)."""
    import subprocess
    import sys

    code = (
        "import os\n"
        "from flightstack.clock import request_realtime_priority\n"
        "before = os.sched_getscheduler(0)\n"
        "ok = request_realtime_priority(10)\n"
        "after = os.sched_getscheduler(0)\n"
        "print(ok, after == os.SCHED_FIFO, after == before)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    ok, fifo, unchanged = out.stdout.split()
    assert (ok, fifo) in (("True", "True"), ("False", "False"))
    if ok == "False":
        assert unchanged == "True"


@pytest.mark.parametrize("busy", [False, True])
def test_real_time_wait_takes_frames_as_they_arrive(busy):
    """Between ticks the loop ingests mocap frames (estimator, monitors) when they
    arrive -- their receive time is the arrival, and the tick after starts with them
    in -- and takes telemetry off the link's socket meanwhile, sleeping in select or,
    with [timing] busy_wait, polling; real UDP sockets and the experiment's own wait."""
    import dataclasses
    import socket
    import threading
    from types import SimpleNamespace

    import spinwait
    from flightstack.config import TimingConfig
    from flightstack.experiment import Experiment

    if busy and spinwait.available_cpus() < 2:
        pytest.skip("one CPU: busy_wait sleeps anyway")

    def udp():
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        return s

    rx, link_rx = udp(), udp()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    class Socketed:  # one record per datagram, stamped on receipt
        def __init__(self, sock):
            self.sock = sock

        def fileno(self):
            return self.sock.fileno()

        def poll(self):
            out = []
            while True:
                try:
                    self.sock.recv(64)
                except BlockingIOError:
                    return out
                out.append(time.monotonic())

    clock = RealTimeClock(20.0, spin_s=0.1 if busy else 0.0005)
    timing = dataclasses.replace(TimingConfig(), busy_wait=busy)
    ingested, records = [], []
    loop = SimpleNamespace(
        clock=clock, mocap=Socketed(rx), link=Socketed(link_rx),
        cfg=SimpleNamespace(timing=timing), logger=None, _ingest=ingested.extend,
        _take_records=lambda recs, stamp: records.extend((r, stamp) for r in recs),
    )  # fmt: skip
    loop._take_frames_until = lambda *a, **k: Experiment._take_frames_until(loop, *a, **k)
    clock.next_tick()
    sent = []

    def send():
        sent.append(time.monotonic())
        tx.sendto(b"telemetry", link_rx.getsockname())
        tx.sendto(b"frame", rx.getsockname())

    timer = threading.Timer(0.02, send)
    try:
        timer.start()
        Experiment._wait_for_tick(loop)  # until just before the next tick (50 ms)
        start = clock.next_tick()
    finally:
        timer.cancel()
        for s in (rx, link_rx, tx):
            s.close()
    assert len(ingested) == 1
    # ingested when it came (well before the tick), not at the tick
    assert ingested[0] - sent[0] < start - sent[0] - 0.01
    # the telemetry too, logged at its arrival (stamp None), not the tick's
    assert [stamp for _r, stamp in records] == [None]
    assert records[0][0] - sent[0] < start - sent[0] - 0.01


def test_a_frame_in_the_clocks_final_spin_is_taken_on_arrival():
    """The phase lock puts the tick's own frame just before the deadline, in the clock's
    final spin: next_tick(meanwhile) takes it when it comes (real UDP), so its receive
    time is its arrival and the tick starts with it in, not reads it at its start."""
    import socket
    import threading

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken: list[float] = []

    def work():
        while True:
            try:
                rx.recv(64)
            except BlockingIOError:
                return
            taken.append(time.monotonic())

    clock = RealTimeClock(10.0, spin_s=0.08)  # the last 80 ms of each 100 ms spin
    clock.next_tick()
    sent: list[float] = []

    def send():
        sent.append(time.monotonic())
        tx.sendto(b"frame", rx.getsockname())

    timer = threading.Timer(0.05, send)  # 50 ms before the deadline: in the spin
    try:
        timer.start()
        start = clock.next_tick((rx.fileno(), work))
        timer.join()
        plain = clock.next_tick()  # without meanwhile: nothing is taken
    finally:
        timer.cancel()
        rx.close()
        tx.close()
    assert len(taken) == 1 and sent
    assert sent[0] <= taken[0] < start  # during the wait, before the tick began
    assert start - taken[0] > 0.01  # on arrival, not at the deadline (50 ms later)
    assert plain > start and len(taken) == 1
