"""SITL benchmarks: lockstep real-time factor and real-time step jitter.

1. Lockstep real-time factor: the SITL (this process) at 1 kHz physics, 200 Hz motion
   capture with one NatNet client receiving every frame, 100 Hz ticks, against a minimal
   lockstep client in its own process that answers each SYSTEM_TIME marker with one
   SET_ATTITUDE_TARGET (real UDP, real MAVLink bytes). RTF = sim time / wall time
   between the client's first and last marker. Target >= 50x.
2. Real-time step jitter: ``--realtime`` at 500 Hz physics; lateness of each physics
   step's release against its absolute wall-clock deadline. Target p99 <= 1 ms.
3. The lockstep tick's own CPU, without a second process: the same SITL answered by a
   socket of this process (each marker's setpoint is sent before the wait, so the wait
   finds it at once); thread CPU of tick + wait, median over the ticks. Less noisy than
   (1) on a shared machine: no wake-ups, no scheduling of another process. Once with
   the bench's load, once with the lockstep demo's (truth log, ODOMETRY, OFFBOARD), split
   into the part before the tick marker (what the client waits for) and after it.

Run: ``/work/venv/bin/python bench/bench_sitl.py [--sim-s 20] [--rt-s 5] [--repeat N]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import socket
import subprocess
import sys
import time

import numpy as np

from planner.config import PoleConfig, VehicleConfig
from sitl.config import load_sitl_config
from sitl.server import SitlServer

CLIENT = r"""
import socket, struct, sys, time
from pymavlink.dialects.v20 import common as mav
port, until_ms = int(sys.argv[1]), int(sys.argv[2])
natnet = (sys.argv[3], int(sys.argv[4]))
polls = sys.argv[5] == "poll"  # spin on the socket, as flightstack's lockstep loop waits
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", port))
s.setblocking(not polls)
n = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); n.bind(("127.0.0.1", 0))
n.setblocking(False)
n.sendto(struct.pack("<HH", 0, 0), natnet)  # NAT_CONNECT; frames are drained every marker
frames = 0
print("ready", flush=True)
packer = mav.MAVLink(None, srcSystem=245, srcComponent=191)
hb = bytes(mav.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3).pack(packer))
first = peer = None
markers = 0
while True:
    try:
        data, addr = s.recvfrom(65536)
    except BlockingIOError:
        continue
    if peer is None:
        peer = addr
        s.sendto(hb, peer)
    i = 0
    while i + 12 <= len(data) and data[i] == 0xFD:
        plen = data[i + 1]
        msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        if msgid == 2:  # SYSTEM_TIME: the tick marker
            ms = struct.unpack_from("<I", data[i + 10 : i + 10 + plen] + bytes(12), 8)[0]
            now = time.perf_counter()
            if first is None:
                first = (now, ms, time.process_time())
            markers += 1
            sp = mav.MAVLink_set_attitude_target_message(ms, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.52)
            s.sendto(bytes(sp.pack(packer)), peer)
            try:
                while True:
                    n.recv(65536)
                    frames += 1
            except BlockingIOError:
                pass
            if ms % 1000 == 0:
                n.sendto(struct.pack("<HH", 10, 0), natnet)  # keep-alive
            if ms >= until_ms:
                sim, cpu = (ms - first[1]) / 1000, time.process_time() - first[2]
                print(f"{sim} {now - first[0]} {markers} {frames} {cpu}", flush=True)
                sys.exit(0)
        i += 12 + plen + (13 if data[i + 2] & 1 else 0)
"""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_lockstep(sim_s: float, client_polls: bool = False) -> dict:
    """``client_polls``: the client spins on its socket between markers (as the flight
    stack's lockstep loop does) instead of blocking in ``recvfrom``: no wake-up of a
    sleeping process per marker (on this VM a send that wakes its receiver costs
    17-32 us against 5 us to one that polls, and the woken process runs cold)."""
    port = free_port()
    cfg = load_sitl_config(
        None,
        {"mocap": {"port": 0, "rate_hz": 200.0}, "physics": {"rate_hz": 1000.0},
         "clock": {"tick_hz": 100.0}},
    )  # fmt: skip
    srv = SitlServer(
        cfg, VehicleConfig(), PoleConfig(),
        mavlink_urls=[f"udpout:127.0.0.1:{port}"], duration=sim_s,
    )  # fmt: skip
    host, nport = srv.natnet_address
    how = "poll" if client_polls else "block"
    client = subprocess.Popen(
        [sys.executable, "-c", CLIENT, str(port), str(round(sim_s * 1000)), host, str(nport), how],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert client.stdout.readline().strip() == "ready"
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    srv.run()  # in the main thread, as `python -m sitl` runs it; ends at duration
    cpu = time.process_time() - cpu0
    line = client.stdout.readline().split()
    client.wait(timeout=60)
    sim, wall, markers, frames = float(line[0]), float(line[1]), int(line[2]), int(line[3])
    client_cpu = float(line[4])
    return {
        "sim_s": sim,
        "wall_s": wall,
        "rtf": sim / wall,
        "markers": markers,
        "natnet_frames": frames,
        "lockstep_timeouts": srv.waiter.timeouts,
        "total_wall_s": time.perf_counter() - t0,
        "server_cpu_us_per_tick": cpu / srv.ticks * 1e6,
        "client_cpu_us_per_tick": client_cpu / markers * 1e6,
    }


def bench_tick_cpu(ticks: int, demo: bool = False) -> dict:
    """Tick + wait thread CPU of the lockstep SITL answered by a socket of this process.

    ``demo``: the lockstep demo's load on the SITL instead of the bare bench's: truth
    log on (``--log``), the vehicle armed (tick 10) and in OFFBOARD (tick 130) with a
    setpoint that changes every tick, ODOMETRY every other tick (the flight stack's
    50 Hz external vision) and a HEARTBEAT every second. Also reports the part of the
    tick after its marker (work the client does not wait for) and the process CPU per
    tick of runlog's writer thread.
    """
    import math
    import tempfile

    from pymavlink.dialects.v20 import common as mav

    c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    c.bind(("127.0.0.1", 0))
    c.setblocking(False)
    cfg = load_sitl_config(
        None,
        {"mocap": {"port": 0, "rate_hz": 200.0}, "physics": {"rate_hz": 1000.0},
         "clock": {"tick_hz": 100.0}},
    )  # fmt: skip
    tmp = tempfile.TemporaryDirectory()
    srv = SitlServer(
        cfg, VehicleConfig(), PoleConfig(), mavlink_urls=[f"udpout:127.0.0.1:{c.getsockname()[1]}"],
        log_path=f"{tmp.name}/sitl.mcap" if demo else None,
    )  # fmt: skip
    natnet = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    natnet.bind(("127.0.0.1", 0))
    natnet.setblocking(False)
    natnet.sendto(b"\x00\x00\x00\x00", srv.natnet_address)  # NAT_CONNECT
    packer = mav.MAVLink(None, srcSystem=245, srcComponent=191)
    peer = srv.mavlink_addresses[0]
    heartbeat = bytes(mav.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3).pack(packer))
    c.sendto(heartbeat, peer)
    time.sleep(0.05)
    srv._wait_first_client()
    hover = VehicleConfig().hover_thrust
    after_ns = [0]
    finish = getattr(srv, "_finish_tick", None)  # None: a tree from before it existed

    def timed_finish() -> None:  # the part of the tick after its marker
        t = time.thread_time_ns()
        finish()
        after_ns[0] += time.thread_time_ns() - t

    if finish is not None:
        srv._finish_tick = timed_finish

    def drain(sock: socket.socket) -> None:
        try:
            while True:
                sock.recv(65536)
        except BlockingIOError:
            pass

    # runlog's writer thread (truth records are encoded there, off the tick)
    writer = srv.logger._thread if srv.logger is not None else None
    writer_clock = time.pthread_getcpuclockid(writer.ident) if writer is not None else None
    cpu, after = [], []
    w0 = 0.0
    try:
        for k in range(ticks):
            if k == 100 and writer_clock is not None:
                w0 = time.clock_gettime(writer_clock)
            after_ns[0] = 0
            t0 = time.thread_time_ns()
            srv._tick()
            t1 = time.thread_time_ns()
            drain(c)
            drain(natnet)
            ms = srv._stamp_before_wait
            thrust = hover + 0.03 * math.sin(3e-3 * ms) if demo else 0.52
            sp = mav.MAVLink_set_attitude_target_message(
                ms, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, thrust
            )
            c.sendto(bytes(sp.pack(packer)), peer)
            if demo:
                if k == 10:  # arm, then OFFBOARD after more than 1 s of setpoints
                    cmd = mav.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
                    c.sendto(bytes(cmd.pack(packer)), peer)
                if k == 130:
                    cmd = mav.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)
                    c.sendto(bytes(cmd.pack(packer)), peer)
                if k % 2 == 0:
                    nan21 = [math.nan] * 21
                    odom = mav.MAVLink_odometry_message(
                        ms * 1000, 20, 12, 0.0, 0.0, -2.0, [1, 0, 0, 0], 0, 0, 0,
                        math.nan, math.nan, math.nan, nan21, nan21, 0, 3, 100,
                    )  # fmt: skip
                    c.sendto(bytes(odom.pack(packer)), peer)
                if k % 100 == 0:
                    c.sendto(heartbeat, peer)
            t2 = time.thread_time_ns()
            srv._wait_setpoints()
            cpu.append((t1 - t0 + time.thread_time_ns() - t2) / 1e3)
            after.append(after_ns[0] / 1e3)
        writer_us = 0.0
        if writer_clock is not None:
            writer_us = (time.clock_gettime(writer_clock) - w0) / (ticks - 100) * 1e6
        mode = srv.vehicles[0].ap.mode_name
    finally:
        srv.close()
        c.close()
        natnet.close()
        tmp.cleanup()
    if demo and mode != "OFFBOARD":
        raise RuntimeError(f"demo tick bench: vehicle in {mode}, not OFFBOARD")
    cpu_a, after_a = np.array(cpu[100:]), np.array(after[100:])  # skip the start
    return {
        "p50_us": float(np.median(cpu_a)),
        "mean_us": float(cpu_a.mean()),
        "before_marker_p50_us": float(np.median(cpu_a - after_a)),
        "after_marker_p50_us": float(np.median(after_a)),
        "writer_us": writer_us,
    }


def bench_realtime(wall_s: float, priority: int = 0, spin_s: float | None = None) -> dict:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    cfg = load_sitl_config(
        None,
        {
            "mocap": {"port": 0},
            "physics": {"rate_hz": 500.0},
            "clock": {"mode": "realtime", "realtime_priority": priority}
            | ({} if spin_s is None else {"realtime_spin_s": spin_s}),
        },  # fmt: skip
    )
    srv = SitlServer(
        cfg, VehicleConfig(), PoleConfig(),
        mavlink_urls=[f"udpout:127.0.0.1:{sink.getsockname()[1]}"], duration=wall_s,
    )  # fmt: skip
    srv.run()  # telemetry piles up in the sink's socket buffer; the kernel drops the rest
    sink.close()
    late = srv.pacer.lateness()[50:] * 1e3  # skip the start-up transient
    return {
        "steps": len(late),
        "p50_ms": float(np.percentile(late, 50)),
        "p99_ms": float(np.percentile(late, 99)),
        "max_ms": float(late.max()),
    }


def bench_idle_pacer(wall_s: float) -> dict:
    """The machine's floor: the same pacer at 500 Hz with no work at all."""
    from sitl.clock import RealtimePacer

    pacer = RealtimePacer()
    pacer.start(0.0)
    for k in range(round(wall_s * 500)):
        pacer.wait_until(k * 0.002)
    late = pacer.lateness()[50:] * 1e3
    return {"p50_ms": float(np.percentile(late, 50)), "p99_ms": float(np.percentile(late, 99))}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sim-s", type=float, default=20.0, help="lockstep sim seconds")
    p.add_argument("--rt-s", type=float, default=5.0, help="real-time wall seconds")
    p.add_argument("--repeat", type=int, default=1, help="lockstep runs (median of them)")
    p.add_argument("--realtime-only", action="store_true", help="only the real-time runs")
    args = p.parse_args()
    load = os.getloadavg()[0]
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load {load:.2f}, Python {platform.python_version()}")  # fmt: skip
    runs: dict[bool, list] = {False: [], True: []}
    for k in range(0 if args.realtime_only else 2 * args.repeat):
        polls = k % 2 == 1  # alternate: the host's speed drifts from minute to minute
        ls = bench_lockstep(args.sim_s, polls)
        runs[polls].append(ls)
        client = "client polls" if polls else "client blocks"
        print(
            f"lockstep 1 kHz physics / 200 Hz mocap / 100 Hz setpoints, {client}: "
            f"{ls['sim_s']:.1f} sim s "
            f"in {ls['wall_s']:.2f} wall s = {ls['rtf']:.1f}x real time (target >= 50x); "
            f"{ls['markers']} markers, {ls['natnet_frames']} NatNet frames received, "
            f"{ls['lockstep_timeouts']} timeouts"
        )
        srv_us, cl_us = ls["server_cpu_us_per_tick"], ls["client_cpu_us_per_tick"]
        print(
            f"CPU per tick: SITL {srv_us:.0f} us, client {cl_us:.0f} us; RTF bound with a free "
            f"core each {1e4 / max(srv_us, cl_us):.0f}x, on one shared core "
            f"{1e4 / (srv_us + cl_us):.0f}x"
        )
    for polls, rs in runs.items():
        if len(rs) > 1:
            rtfs = [r["rtf"] for r in rs]
            print(
                f"lockstep RTF, client {'polls' if polls else 'blocks'}, over {len(rs)} runs: "
                f"median {np.median(rtfs):.1f}x (min {min(rtfs):.1f}x, max {max(rtfs):.1f}x)"
            )
    for demo in () if args.realtime_only else (False, True):
        tick = bench_tick_cpu(3000, demo)
        what = "demo load (truth log, ODOMETRY, OFFBOARD)" if demo else "bench load"
        print(
            f"lockstep tick + wait CPU, no second process, {what}: p50 {tick['p50_us']:.0f} us "
            f"(before the marker {tick['before_marker_p50_us']:.0f} us, after it "
            f"{tick['after_marker_p50_us']:.0f} us), mean {tick['mean_us']:.0f} us per tick"
            + (f"; runlog writer thread {tick['writer_us']:.0f} us per tick" if demo else "")
        )
    idle = bench_idle_pacer(args.rt_s)
    print(
        f"machine floor, pacer alone at 500 Hz: p50 {idle['p50_ms']:.3f} ms, "
        f"p99 {idle['p99_ms']:.3f} ms"
    )
    # the default poll (the last 0.5 ms before a step), then polling the whole period
    for prio, spin in ((0, None), (50, None), (0, 0.003), (50, 0.003)):
        rt = bench_realtime(args.rt_s, prio, spin)
        how = "normal scheduling" if prio == 0 else f"SCHED_FIFO {prio}"
        how += ", never sleeps (realtime_spin_s = 3 ms)" if spin else ""
        print(
            f"real time 500 Hz ({how}): {rt['steps']} steps, lateness p50 {rt['p50_ms']:.3f} "
            f"ms, p99 {rt['p99_ms']:.3f} ms (target <= 1 ms), max {rt['max_ms']:.3f} ms"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
