"""Benchmark of the MAVLink link in real time (issue 4 "Timing"): setpoint period jitter.

A vehicle stand-in in its own process (as a real vehicle is) streams HEARTBEAT at
1 Hz and ATTITUDE_QUATERNION + LOCAL_POSITION_NED at 100 Hz over loopback UDP and
stamps every SET_ATTITUDE_TARGET it receives with ``time.monotonic`` (one clock for
both processes on Linux). The flight-stack side runs the real loop shape:
``RealTimeClock(100).next_tick()``, ``link.poll()``, ``link.send_rates_thrust()``.

Reports, over ``--seconds`` of ticks, in milliseconds:
- tick start lateness against the absolute deadline (RealTimeClock),
- setpoint period jitter |period - 10 ms| at the send side and at the vehicle,
- loop body time (poll + encode + send).
Target: setpoint period jitter p99 <= 1 ms.

``--lockstep-costs``: the link's own work per lockstep tick, in one process, no
sockets: the datagrams the SITL sends each 10 ms tick (ATTITUDE, ATTITUDE_QUATERNION,
LOCAL_POSITION_NED, ODOMETRY every other tick, SYSTEM_TIME marker; packed by
pymavlink) received, decoded and applied; one SET_ATTITUDE_TARGET and ODOMETRY (the
link rate-limits it to 50 Hz) encoded. Medians over the ticks, warm and with the
caches flushed before each tick (16 MB of memory traffic, as the SITL's and other
processes' work between two ticks does in the flight loop).

Usage: python bench/bench_link.py [--seconds 20] [--rate 100] [--backend pymavlink|mavsdk]
       [--rt] [--append bench/README.md]
       python bench/bench_link.py --lockstep-costs [--ticks 2000]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import socket
import time

import numpy as np


def vehicle(port: int, seconds: float, conn, rt: bool) -> None:
    """The vehicle stand-in: telemetry out, setpoint arrival times back through ``conn``."""
    from pymavlink.dialects.v20 import common as mavlink2

    from flightstack.clock import request_realtime_priority

    if rt:
        request_realtime_priority(40)

    class _Null:
        def write(self, _data: bytes) -> None:
            pass

    mav = mavlink2.MAVLink(_Null(), srcSystem=1, srcComponent=1)
    parser = mavlink2.MAVLink(_Null())
    parser.robust_parsing = True
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.001)
    addr = ("127.0.0.1", port)

    def send(msg) -> None:
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        sock.sendto(buf, addr)

    arrivals: list[float] = []
    t0 = time.monotonic()
    next_hb = next_tel = t0
    # Until the flight-stack side says stop (its connect may take seconds, e.g. MAVSDK).
    while time.monotonic() - t0 < seconds and not conn.poll():
        now = time.monotonic()
        ms = int((now - t0) * 1000)
        if now >= next_hb:
            send(mavlink2.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3))
            next_hb += 1.0
        if now >= next_tel:
            send(mavlink2.MAVLink_attitude_quaternion_message(ms, 1, 0, 0, 0, 0, 0, 0))
            send(mavlink2.MAVLink_local_position_ned_message(ms, 0, 0, -1, 0, 0, 0))
            next_tel += 0.01
        try:
            data, _ = sock.recvfrom(65535)
        except (TimeoutError, BlockingIOError):
            continue
        t = time.monotonic()
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == "SET_ATTITUDE_TARGET":
                arrivals.append(t)
    conn.send(arrivals)
    sock.close()


def _stats(x_ms: np.ndarray) -> dict[str, float]:
    return {
        "p50": float(np.percentile(x_ms, 50)),
        "p99": float(np.percentile(x_ms, 99)),
        "max": float(np.max(x_ms)),
    }


def run(seconds: float, rate: float, backend: str, rt: bool) -> dict[str, dict[str, float]]:
    from flightstack.clock import RealTimeClock, request_realtime_priority
    from flightstack.link import LinkConfig, MavlinkLink
    from flightstack.link_mavsdk import MavsdkLink
    from planner.config import VehicleConfig

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cls = MavsdkLink if backend == "mavsdk" else MavlinkLink
    link = cls(
        f"udpin:127.0.0.1:{port}", VehicleConfig(), link_cfg=LinkConfig(setpoint_rate_hz=rate)
    )
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=vehicle, args=(port, seconds + 60.0, child, rt))
    proc.start()
    got_rt = request_realtime_priority() if rt else False
    try:
        link.connect(timeout_s=10.0)
        clock = RealTimeClock(rate)
        sends, body = [], []
        n = int(seconds * rate)
        for _ in range(n):
            now = clock.next_tick()
            link.poll()
            link.send_rates_thrust(now, [0.0, 0.0, 0.0], 9.81)
            done = time.monotonic()
            sends.append(done)
            body.append(done - now)
        time.sleep(0.1)  # the last setpoints in flight
        parent.send("stop")
        arrivals = np.asarray(parent.recv())
        sent_ok = link.stats.sent.get("SET_ATTITUDE_TARGET", 0)
        send_errors = link.stats.send_errors
    finally:
        proc.join(timeout=10)
        link.close()
    period = 1.0 / rate
    sent = np.asarray(sends)
    arrivals = arrivals[(arrivals >= sent[0] - 0.001) & (arrivals <= sent[-1] + 0.05)]
    return {
        "tick lateness": _stats(np.asarray(clock.lateness[1:]) * 1e3),
        "send period jitter": _stats(np.abs(np.diff(sent) - period) * 1e3),
        "arrival period jitter": _stats(np.abs(np.diff(arrivals) - period) * 1e3),
        "loop body (poll+send)": _stats(np.asarray(body) * 1e3),
        "counts": {
            "rt": float(got_rt),
            "ticks": float(n),
            "sent": float(sent_ok),
            "send_errors": float(send_errors),
            "received": float(len(arrivals)),
            "overruns": float(clock.overruns),
        },
    }


def lockstep_costs(ticks: int) -> dict[str, dict[str, float]]:
    """Median µs per tick of the link's receive, setpoint and ODOMETRY work (see doc)."""
    from pymavlink.dialects.v20 import common as mavlink2

    from flightstack.link import MavlinkLink, _Transport

    class _Null:
        def write(self, _data: bytes) -> None:
            pass

    mav = mavlink2.MAVLink(_Null(), srcSystem=1, srcComponent=1)
    datagrams = []
    for k in range(1, ticks + 1):
        ms = 10 * k
        msgs = [mavlink2.MAVLink_system_time_message(ms * 1000, ms)]
        if k % 2:
            r = 0.01 * k
            msgs[:0] = [
                mavlink2.MAVLink_attitude_message(ms, 0.01, -0.02, r, 0.1, 0.2, 0.3),
                mavlink2.MAVLink_attitude_quaternion_message(ms, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3),
                mavlink2.MAVLink_local_position_ned_message(ms, r, 0.1, -2.0, 0.5, 0.0, -0.1),
                mavlink2.MAVLink_odometry_message(
                    ms * 1000, 1, 8, r, 0.1, -2.0, [1.0, 0.0, 0.0, 0.0], 0.5, 0.0, -0.1,
                    0.1, 0.2, 0.3, [float("nan")] * 21, [float("nan")] * 21, 0, 0, 100,
                ),
            ]  # fmt: skip
        datagrams.append(b"".join(bytes(m.pack(mav)) for m in msgs))

    class _Replay(_Transport):
        def __init__(self) -> None:
            self.queue: list[bytes] = []

        def fileno(self) -> int:
            return -1

        def recv(self):
            return (self.queue.pop(0), None) if self.queue else None

        def send(self, data: bytes) -> bool:
            return True

        def close(self) -> None:
            pass

    class _Link(MavlinkLink):
        def _open(self, url: str) -> _Transport:
            return _Replay()

    junk = np.zeros(2_000_000)
    omega = np.array([0.1, -0.2, 0.3])
    p, q, v = np.array([0.1, 0.2, 2.0]), np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.1, 0, 0])
    out: dict[str, dict[str, float]] = {}
    for cold in (False, True):
        link = _Link("udpin:127.0.0.1:0")
        link.enable_lockstep()
        replay = link._transport
        rx, sp, od = [], [], []
        for data in datagrams:
            replay.queue.append(data)
            if cold:
                junk += 1.0  # 16 MB through the caches
            t0 = time.perf_counter()
            now = link.wait_tick() / 1000.0
            link.poll()
            t1 = time.perf_counter()
            link.send_rates_thrust(now, omega, 9.9)
            t2 = time.perf_counter()
            link.send_odometry(now, p, q, v)
            t3 = time.perf_counter()
            rx.append(t1 - t0)
            sp.append(t2 - t1)
            od.append(t3 - t2)
        out["cold" if cold else "warm"] = {
            "receive + apply": float(np.median(rx)) * 1e6,
            "send_rates_thrust": float(np.median(sp)) * 1e6,
            "send_odometry (mean, 50 Hz)": float(np.mean(od)) * 1e6,
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--backend", choices=("pymavlink", "mavsdk"), default="pymavlink")
    ap.add_argument(
        "--rt", action="store_true", help="SCHED_FIFO for the loop and the vehicle stand-in"
    )
    ap.add_argument("--append", help="append a Markdown table to this file")
    ap.add_argument("--lockstep-costs", action="store_true", help="per-tick link work, no I/O")
    ap.add_argument("--ticks", type=int, default=2000, help="ticks of --lockstep-costs")
    args = ap.parse_args()
    if args.lockstep_costs:
        costs = lockstep_costs(args.ticks)
        print("| µs per lockstep tick | warm | cold caches |\n|---|---:|---:|")
        for name in costs["warm"]:
            print(f"| {name} | {costs['warm'][name]:.1f} | {costs['cold'][name]:.1f} |")
        return
    res = run(args.seconds, args.rate, args.backend, args.rt)
    load = os.getloadavg()[0]
    lines = [
        f"backend {args.backend}, {args.rate:g} Hz, {args.seconds:g} s, "
        f"SCHED_FIFO {'yes' if res['counts']['rt'] else 'no'}, "
        f"{platform.processor() or platform.machine()}, load {load:.1f}",
        "",
        "| ms | p50 | p99 | max |",
        "|---|---:|---:|---:|",
    ]
    for name, st in res.items():
        if name == "counts":
            continue
        lines.append(f"| {name} | {st['p50']:.3f} | {st['p99']:.3f} | {st['max']:.3f} |")
    c = res["counts"]
    lines.append("")
    lines.append(
        f"ticks {c['ticks']:.0f}, setpoints sent {c['sent']:.0f} (errors {c['send_errors']:.0f}), "
        f"received {c['received']:.0f}, "
        f"overruns {c['overruns']:.0f}; target: setpoint period jitter p99 <= 1 ms"
    )
    text = "\n".join(lines)
    print(text)
    if args.append:
        with open(args.append, "a") as fh:
            fh.write("\n" + text + "\n")


if __name__ == "__main__":
    main()
