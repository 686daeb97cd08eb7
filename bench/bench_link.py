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

Usage: python bench/bench_link.py [--seconds 20] [--rate 100] [--backend pymavlink|mavsdk]
       [--rt] [--append bench/README.md]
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--backend", choices=("pymavlink", "mavsdk"), default="pymavlink")
    ap.add_argument(
        "--rt", action="store_true", help="SCHED_FIFO for the loop and the vehicle stand-in"
    )
    ap.add_argument("--append", help="append a Markdown table to this file")
    args = ap.parse_args()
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
