"""Benchmark of runlog's RunLogger (issue 6).

1. Sustained rate: messages/s through write() -> MCAP on disk, for realistic
   message types (setpoint, mocap body, pole estimate, telemetry dict), measured
   from the first write until close() returned (everything on disk). Target >= 20,000/s.
2. CPU share at the demo's rate: ~1000 msg/s (100 Hz setpoints, 400 Hz mocap,
   100 Hz estimates, ~400 Hz telemetry) paced in real time for a few seconds; the
   writer thread's CPU time (time.thread_time inside the thread) over the wall
   time. Target < 5 % of one core. The producer's own cost per write() is
   reported too (process CPU minus writer CPU, per message).
3. Lockstep loop stall: a loop shaped like the lockstep flight loop (300 us of
   Python per tick, the messages of one 10 ms tick written, a datagram to a
   "SITL" process that works 250 us and answers, wait for the answer) run without
   and with a logger; wall time per tick (median of 3): what the writer thread's
   competition for the GIL costs the loop.

Usage: python bench/bench_runlog.py [--seconds 5] [--append bench/README.md]
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import platform
import select
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from runlog import Message, RunLogger, foxglove, to_ns


@dataclass
class Setpoint(Message):
    SCHEMA_NAME: ClassVar[str] = "bench.Setpoint"
    t: float
    omega: list[float]
    a_q: float
    thrust: float
    phase: str


@dataclass
class MocapBody(Message):
    SCHEMA_NAME: ClassVar[str] = "bench.MocapBody"
    t_capture: float
    t_receive: float
    frame_number: int
    p: list[float]
    q: list[float]
    tracking_valid: bool


@dataclass
class PoleEstimate(Message):
    SCHEMA_NAME: ClassVar[str] = "bench.PoleEstimate"
    t: float
    mode: str
    p: list[float]
    v: list[float]
    n: list[float]
    omega: list[float]
    P_diag: list[float]
    nis: float


TELEMETRY_SCHEMA = {"type": "object"}


def _messages(k: int, t: float) -> list[tuple[str, object]]:
    """The demo's mix for one 400 Hz tick k."""
    out: list[tuple[str, object]] = [
        ("/mocap/vehicle", MocapBody(t, t + 0.003, k, [t, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0], True))
    ]
    if k % 4 == 0:
        out.append(("/setpoint", Setpoint(t, [0.0, 0.3, 0.0], 9.81, 0.52, "throw")))
        out.append(
            (
                "/estimate/pole",
                PoleEstimate(
                    t,
                    "attached",
                    [t, 0, 1.6],
                    [0.1, 0, 0],
                    [0, 0, 1],
                    [0, 0.1, 0],
                    [1e-4] * 10,
                    math.nan if k % 400 == 0 else 1.2,
                ),
            )
        )
        out.append(("/telemetry/ATTITUDE", {"seq": k, "roll": 0.0, "pitch": 0.1, "yaw": 0.0}))
        out.append(("/telemetry/LOCAL_POSITION_NED", {"seq": k, "x": t, "y": 0.0, "z": -1.0}))
        out.append(("/telemetry/ATTITUDE_QUATERNION", {"seq": k, "q1": 1.0, "q2": 0.0}))
    if k % 40 == 0:
        out.append(("/tf", foxglove.frame_transform(to_ns(t), "vehicle", [t, 0, 1], [1, 0, 0, 0])))
    return out


def _register(log: RunLogger) -> None:
    for name in ("ATTITUDE", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"):
        log.register(f"/telemetry/{name}", f"mavlink.{name}", TELEMETRY_SCHEMA)


def sustained_rate(path: Path, n_ticks: int) -> dict[str, float]:
    batches = [_messages(k, k / 400.0) for k in range(n_ticks)]
    n = sum(len(b) for b in batches)
    log = RunLogger(path, queue_size=n + 10)
    _register(log)
    start = time.perf_counter()
    for k, batch in enumerate(batches):
        t_ns = to_ns(k / 400.0)
        for topic, msg in batch:
            log.write(topic, msg, t_ns)
    produced = time.perf_counter()
    log.close()
    end = time.perf_counter()
    assert log.dropped == 0 and log.written == n
    return {
        "messages": n,
        "rate": n / (end - start),
        "write_us": (produced - start) / n * 1e6,
        "bytes": path.stat().st_size,
        "writer_us": log.writer_cpu_s / n * 1e6,
    }


def demo_rate_cpu(path: Path, seconds: float) -> dict[str, float]:
    log = RunLogger(path)
    _register(log)
    proc0 = time.process_time()
    start = time.perf_counter()
    k = 0
    n = 0
    latencies: list[float] = []
    while True:
        target = start + k / 400.0
        now = time.perf_counter()
        if now - start >= seconds:
            break
        if target > now:
            time.sleep(target - now)
        for topic, msg in _messages(k, k / 400.0):
            t0 = time.perf_counter()
            log.write(topic, msg, to_ns(k / 400.0))
            latencies.append(time.perf_counter() - t0)
            n += 1
        k += 1
    wall = time.perf_counter() - start
    log.close()
    proc = time.process_time() - proc0
    return {
        "messages": n,
        "rate": n / wall,
        "writer_cpu_share": log.writer_cpu_s / wall,
        "process_cpu_share": proc / wall,
        "dropped": log.dropped,
        "write_p50_us": float(np.percentile(latencies, 50)) * 1e6,
        "write_p99_us": float(np.percentile(latencies, 99)) * 1e6,
        "write_max_us": max(latencies) * 1e6,
    }


def _busy(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def _sitl_stand_in(port_queue, work_s: float) -> None:
    """Answer each datagram after ``work_s`` of CPU (a lockstep SITL's tick); b"" ends."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port_queue.put(sock.getsockname()[1])
        while True:
            data, addr = sock.recvfrom(64)
            if not data:
                return
            _busy(work_s)
            sock.sendto(b"m", addr)


def lockstep_loop(path: Path, ticks: int, mode: str) -> float:
    """Wall seconds per tick of the lockstep-shaped loop; mode none | thread."""
    ctx = mp.get_context("spawn")
    ports = ctx.Queue()
    sitl = ctx.Process(target=_sitl_stand_in, args=(ports, 250e-6), daemon=True)
    sitl.start()
    addr = ("127.0.0.1", ports.get(timeout=30))
    log = None if mode == "none" else RunLogger(path)
    if log is not None:
        _register(log)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        start = time.perf_counter()
        for k in range(ticks):
            _busy(300e-6)
            if log is not None:
                for j in range(4):
                    for topic, msg in _messages(4 * k + j, (4 * k + j) / 400.0):
                        log.write(topic, msg, to_ns((4 * k + j) / 400.0))
            sock.sendto(b"s", addr)
            select.select([sock], [], [], 1.0)
            sock.recvfrom(64)
        per_tick = (time.perf_counter() - start) / ticks
    finally:
        sock.sendto(b"", addr)
        sock.close()
        sitl.join(5)
        if log is not None:
            log.close()
    return per_tick


def machine() -> str:
    try:
        model = next(
            line.split(":", 1)[1].strip()
            for line in subprocess.run(
                ["lscpu"], capture_output=True, text=True
            ).stdout.splitlines()
            if line.startswith("Model name")
        )
    except (OSError, StopIteration):
        model = platform.processor() or "unknown CPU"
    return (
        f"{model}, nproc {os.cpu_count()}, Python {platform.python_version()}, "
        f"{platform.system()}; load average {os.getloadavg()[0]:.1f} at the start "
        "(the 2 cores are shared with other helpers)"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="duration of the demo-rate run")
    parser.add_argument("--ticks", type=int, default=20_000, help="400 Hz ticks in the rate run")
    parser.add_argument(
        "--loop-ticks", type=int, default=2000, help="ticks of the lockstep-shaped loop"
    )
    parser.add_argument(
        "--append", type=Path, help="append a results section to this Markdown file"
    )
    args = parser.parse_args()
    desc = machine()
    with tempfile.TemporaryDirectory() as tmp:
        rate = sustained_rate(Path(tmp) / "rate.mcap", args.ticks)
        # The VM is shared: repeat and report the median and the range.
        demos = [demo_rate_cpu(Path(tmp) / f"demo{i}.mcap", args.seconds) for i in range(3)]
        loops = {m: [] for m in ("none", "thread")}
        for i in range(3):
            for m in loops:
                loops[m].append(lockstep_loop(Path(tmp) / f"loop{i}{m}.mcap", args.loop_ticks, m))
        loop = {m: float(np.median(v)) * 1e6 for m, v in loops.items()}
    shares = sorted(d["writer_cpu_share"] for d in demos)
    demo = sorted(demos, key=lambda d: d["writer_cpu_share"])[1]
    lines = [
        f"- sustained: {rate['messages']} messages in "
        f"{rate['messages'] / rate['rate']:.2f} s = **{rate['rate']:,.0f} msg/s** "
        f"(target >= 20,000; {rate['rate'] / 20_000:.1f}x), write() {rate['write_us']:.1f} us "
        f"per call in the producer, writer thread {rate['writer_us']:.1f} us CPU per message "
        f"(= {1e6 / rate['writer_us']:,.0f} msg/s per core, independent of the machine's load), "
        f"{rate['bytes'] / rate['messages']:.0f} B/msg on disk (zstd)",
        f"- demo rate: {demo['rate']:,.0f} msg/s for {args.seconds:.0f} s: writer thread "
        f"**{100 * demo['writer_cpu_share']:.2f} % of one core** (target < 5 %; "
        f"{5 / max(100 * demo['writer_cpu_share'], 1e-9):.1f}x margin; median of 3, range "
        f"{100 * shares[0]:.2f}-{100 * shares[-1]:.2f} %), whole process "
        f"{100 * demo['process_cpu_share']:.2f} %, dropped {sum(d['dropped'] for d in demos)}; "
        f"write() on the control loop's side p50 {demo['write_p50_us']:.1f} us, "
        f"p99 {demo['write_p99_us']:.1f} us, max {demo['write_max_us']:.0f} us "
        "(the tail is likely GIL waits while the writer thread runs)",
        f"- lockstep loop stall ({args.loop_ticks} ticks, median of 3): "
        f"{loop['none']:.0f} us per tick without a logger, {loop['thread']:.0f} us with the "
        f"writer thread (+{loop['thread'] - loop['none']:.0f})",
    ]
    print("\n".join(lines))
    if args.append:
        stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        with open(args.append, "a") as f:
            f.write(f"\n## runlog (`bench/bench_runlog.py`, {stamp})\n\n")
            f.write(f"Machine: {desc}.\n\n")
            f.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
