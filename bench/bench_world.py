"""Micro-benchmark of the SITL world's physics (sitl/world.py).

Budget (issue 3): the whole SITL must run >= 50x real time in lockstep at 1 kHz
physics and 100 Hz ticks, so physics gets about 100 us per 10 ms tick (10 RK4
substeps). Measures, per tick: ``step(0.01)`` in each mode, the truth queries
the SITL makes every tick, and the start-up cost (C compilation of the step
functions). Run: ``/work/venv/bin/python bench/bench_world.py``.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import subprocess
import sys
import time

import numpy as np

from planner.config import PoleConfig, VehicleConfig
from sitl.world import PhysicsConfig, World

TICK = 0.01
BUDGET_US = 100.0


def _world(jit: bool, mode: str, n_vehicles: int = 1) -> World:
    veh = VehicleConfig()
    w = World(veh, PoleConfig(), PhysicsConfig(jit=jit, start_position=(0.0, 0.0, 1e4)), n_vehicles)
    # zero rates keep the pole exactly upright (attached); the free case spins the vehicle
    rates = (0.0, 0.0, 0.0) if mode == "attached" else (0.1, -0.2, 0.05)
    for i in range(n_vehicles):
        w.set_held(i, False)
        w.command(i, rates, veh.hover_thrust)
    if mode == "free":
        w.set_pole_free([0.0, 0.0, 1e4, 1.0, 0.0, 3.0, 0.0, 0.0, 1.0, 2.0, 0.0, 0.0])
    return w


def _time_ticks(
    w: World, ticks: int, truth: bool, parts: int = 1, one_call: bool = False
) -> list[float]:
    """Wall time per 10 ms tick, in ``parts`` steps (the SITL steps to each truth/mocap time),
    or with ``one_call`` in one ``step_to`` to the same points (the lockstep SITL's quiet
    tick), the truth messages made from its samples."""
    out = []
    n = round(TICK * w.rate_hz)
    for _ in range(ticks):
        t0 = time.perf_counter()
        if one_call:
            k = round(w.t * w.rate_hz)
            _, samples = w.step_to([k + n * (i + 1) // parts for i in range(parts)])
            if truth:
                for sample in samples:
                    w.truth_messages(sample)
        else:
            for _ in range(parts):
                w.step(TICK / parts)
                if truth:
                    w.truth_messages()
        out.append((time.perf_counter() - t0) * 1e6)
    return out


def _startup_seconds() -> float:
    """World construction in a fresh process (includes the C compilation)."""
    code = (
        "import time; t = time.perf_counter();"
        "from planner.config import PoleConfig, VehicleConfig;"
        "from sitl.world import PhysicsConfig, World;"
        "t1 = time.perf_counter(); World(VehicleConfig(), PoleConfig(), PhysicsConfig());"
        "print(time.perf_counter() - t1)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(res.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=3000, help="10 ms ticks per case")
    args = ap.parse_args()
    print(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}"
    )
    print(f"World() in a fresh process (C compile of 3 step functions): {_startup_seconds():.2f} s")
    print(f"{'case':52s} {'median us':>9s} {'p99 us':>8s} {'x budget':>8s} {'RT factor':>9s}")
    cases = [
        ("pole on vehicle, step only", "attached", 1, False),
        ("pole on vehicle, step + truth_messages", "attached", 1, True),
        ("pole free, step + truth_messages", "free", 1, True),
        ("pole free, 2 x step(0.005) + 2 x truth", "free5", 1, True),
        ("pole free, step_to 2 points + 2 x truth", "free5+", 1, True),
        ("pole on vehicle, 2 x step(0.005) + 2 x truth", "attached5", 1, True),
        ("pole on vehicle, step_to 2 points + 2 x truth", "attached5+", 1, True),
        ("2 vehicles, pole on one, step + truth", "attached", 2, True),
    ]
    for jit in (True, False):
        for name, mode, nv, truth in cases:
            one_call = mode.endswith("+")
            mode = mode.removesuffix("+")
            parts = 2 if mode.endswith("5") else 1
            mode = mode.removesuffix("5")
            w = _world(jit, mode, nv)
            _time_ticks(w, 50, truth, parts, one_call)  # warm-up
            us = _time_ticks(w, args.ticks, truth, parts, one_call)
            assert w.pole().attached == (mode == "attached")
            med = statistics.median(us)
            p99 = float(np.percentile(us, 99))
            label = f"{name} ({'jit' if jit else 'VM'})"
            print(
                f"{label:52s} {med:9.1f} {p99:8.1f} {med / BUDGET_US:8.2f} {TICK * 1e6 / med:8.0f}x"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
