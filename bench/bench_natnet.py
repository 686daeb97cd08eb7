"""Benchmark of the NatNet path (issues 3 and 5): SITL server + flight-stack client.

Lockstep as the SITL runs it: 100 Hz ticks; each tick captures the due mocap
frames (model: noise, queue), ``service`` packs and sends them over loopback UDP
and the client's ``poll`` decodes them. Reports the cost per frame on each side
and the real-time factor of the mocap path alone, at 200 Hz and 1000 Hz with
three rigid bodies (two vehicles and the pole).

Usage: python bench/bench_natnet.py [--seconds 20] [--append bench/README.md]
"""

from __future__ import annotations

import argparse
import os
import platform
import threading
import time

import numpy as np

from flightstack.mocap import MocapClient
from sitl.mocap import MocapConfig, default_bodies
from sitl.natnet_server import NatNetMocap

TICK = 0.01


def run(rate_hz: float, sim_seconds: float) -> dict[str, float]:
    mocap = NatNetMocap(MocapConfig(port=0, rate_hz=rate_hz), default_bodies(2), seed=1)
    sim = [0.0]
    client = MocapClient(server=mocap.address, now=lambda: sim[0])
    done = threading.Event()

    def serve() -> None:
        while not done.is_set():
            mocap.service(0.0)
            time.sleep(0.001)

    thread = threading.Thread(target=serve)
    thread.start()
    client.connect(5.0)
    done.set()
    thread.join()
    q = np.array([1.0, 0.0, 0.0, 0.0])
    poses = {n: (np.array([0.1 * i, 0.2, 1.0]), q) for i, (n, _) in enumerate(default_bodies(2))}
    server_s = client_s = 0.0
    frames = 0
    t_last = -1.0
    for k in range(1, round(sim_seconds / TICK) + 1):
        t = k * TICK
        w0 = time.perf_counter()
        while (tc := mocap.next_capture_time(t_last + 1e-9)) <= t + 1e-12:
            mocap.capture(tc, poses)
            t_last = tc
        mocap.service(t)
        w1 = time.perf_counter()
        sim[0] = t
        frames += len(client.poll())
        w2 = time.perf_counter()
        server_s += w1 - w0
        client_s += w2 - w1
    stats = client.stats
    client.close()
    mocap.close()
    return {
        "rate_hz": rate_hz,
        "frames": frames,
        "dropped": stats["dropped"],
        "server_us": 1e6 * server_s / frames,
        "client_us": 1e6 * client_s / frames,
        "rtf": sim_seconds / (server_s + client_s),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="sim seconds per rate")
    ap.add_argument("--append", help="append a results section to this markdown file")
    args = ap.parse_args()
    load = os.getloadavg()[0]
    rows = [run(rate, args.seconds) for rate in (200.0, 1000.0)]
    lines = [
        "| mocap rate | frames | dropped | server µs/frame | client µs/frame | real-time factor |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['rate_hz']:.0f} Hz | {r['frames']} | {r['dropped']} | {r['server_us']:.1f} | "
            f"{r['client_us']:.1f} | {r['rtf']:.0f}x |"
        )
    table = "\n".join(lines)
    print(table)
    if args.append:
        machine = (
            f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
            f"load average {load:.1f} at the start"
        )
        with open(args.append, "a", encoding="utf-8") as fh:
            fh.write(
                "\n## NatNet mocap path (bench/bench_natnet.py)\n\n"
                f"{time.strftime('%Y-%m-%d', time.gmtime())}, {machine}, Python "
                f"{platform.python_version()}; {args.seconds:g} sim s per rate, 3 rigid bodies, "
                "lockstep 100 Hz ticks, loopback UDP. Server = capture (noise model) + pack + "
                "send; client = receive + decode + checks. Real-time factor of the mocap path "
                "alone (no physics, no MAVLink); the machine is shared with other jobs.\n\n"
                f"{table}\n"
            )


if __name__ == "__main__":
    main()
