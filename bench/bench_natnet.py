"""Benchmark of the NatNet path (issues 3 and 5): SITL server + flight-stack client.

Lockstep as the SITL runs it: 100 Hz ticks; each tick captures the due mocap
frames (model: noise, queue), ``service`` packs and sends them over loopback UDP
and the client's ``poll`` decodes them. Reports the cost per frame on each side
and the real-time factor of the mocap path alone, at 200 Hz and 1000 Hz with
three rigid bodies (two vehicles and the pole).

``--client-costs``: the client's own work per lockstep tick, in one process, no
sockets: two NatNet 3.1 frames (vehicle and pole, the demo's 200 Hz) decoded, checked
and turned into their run-log records (``MocapFrame.log_records``), median µs per
tick, warm and with the caches flushed before each tick (16 MB of memory traffic, as
the SITL's and other processes' work between two ticks does in the flight loop).

Usage: python bench/bench_natnet.py [--seconds 20] [--append bench/README.md]
       python bench/bench_natnet.py --client-costs [--ticks 2000]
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


def client_costs(ticks: int) -> dict[str, float]:
    """Median µs per tick of decoding two frames into records (see the module doc)."""
    from flightstack import mocap as fm
    from sitl.natnet_protocol import NAT_FRAMEOFDATA, WireBody, pack_frame

    server = ("127.0.0.1", 1510)
    client = fm.MocapClient(server=server, now=lambda: 0.0)
    client._info = fm.ServerInfo("Motive", (2, 3, 0, 0), (3, 1, 0, 0), 1_000_000)
    client._names = {1: "vehicle", 2: "pole"}
    packets = []
    for k in range(2 * ticks):
        t = k * 0.005
        bodies = [
            WireBody(1, (0.1 * t, 0.2, 2.0), (0.0, 0.01, 0.0, 0.99995), 1e-4, True),
            WireBody(2, (0.1 * t, 0.2, 2.6), (0.02, 0.0, 0.0, 0.9998), 2e-4, True),
        ]
        us = round(t * 1e6)
        packets.append(pack_frame("3.1", k + 1, bodies, t, us, us + 500, us + 1000))
    assert packets[0][0] == NAT_FRAMEOFDATA
    junk = np.zeros(2_000_000)
    out = {}
    for cold in (False, True):
        client._last_number = None
        per_tick = []
        for k in range(ticks):
            if cold:
                junk += 1.0  # 16 MB through the caches
            t0 = time.perf_counter()
            for data in packets[2 * k : 2 * k + 2]:
                frame = client._handle(data, server, k * 0.01)
                frame.log_records()
            per_tick.append(time.perf_counter() - t0)
        out["cold" if cold else "warm"] = float(np.median(per_tick)) * 1e6
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="sim seconds per rate")
    ap.add_argument("--append", help="append a results section to this markdown file")
    ap.add_argument("--client-costs", action="store_true", help="client work per tick, no I/O")
    ap.add_argument("--ticks", type=int, default=2000, help="ticks of --client-costs")
    args = ap.parse_args()
    if args.client_costs:
        c = client_costs(args.ticks)
        print(
            f"two frames + log records per tick: warm {c['warm']:.1f} µs, cold {c['cold']:.1f} µs"
        )
        return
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
