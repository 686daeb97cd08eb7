"""Where the wall time of one lockstep demo tick goes, both processes together.

The lockstep demo's real-time factor is set by a chain that runs once per tick: the
SITL steps and sends its tick marker, the flight loop takes the marker and the mocap
frames, estimates, controls and sends its setpoint, the SITL sees it and steps again.
This flies the demo's flight (``bench_demo.one_flight``) with monotonic timestamps
(CLOCK_MONOTONIC, one clock for both processes) taken at each link of that chain, in
the flight loop (this process) and in the SITL (its own process, timed by a
``sitecustomize`` put on its PYTHONPATH), and prints the median and p90 of each link
over the flight's steady middle. Work that runs beside the chain (the SITL's after its
marker, the loop's after its setpoint) shows apart from it.

Run: ``/work/venv/bin/python bench/bench_lockstep_timeline.py``. Results: bench/README.md.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

import bench_demo  # noqa: E402  (sets OPENBLAS_NUM_THREADS as the CLI does)

import flightstack.experiment as experiment_mod  # noqa: E402
import flightstack.link as link_mod  # noqa: E402
from planner.config import load_planner_configs  # noqa: E402
from planner.throw import plan_throw  # noqa: E402

# imported by the SITL's interpreter at start-up when its directory is on PYTHONPATH
SITL_HOOK = textwrap.dedent(
    """
    import atexit, json, os, time
    if os.environ.get("LOCKSTEP_TIMELINE"):
        import sitl.server as server
        marks = {"tick": [], "marker": [], "finished": [], "wait": [], "woken": []}
        clock = time.monotonic_ns

        def timed(name, before, after):
            f = getattr(server.SitlServer, name)

            def g(*args, **kwargs):
                if before:
                    marks[before].append(clock())
                out = f(*args, **kwargs)
                if after:
                    marks[after].append(clock())
                return out

            setattr(server.SitlServer, name, g)

        timed("_tick", "tick", None)
        timed("_finish_tick", "marker", "finished")  # called right after the marker's send
        timed("_wait_setpoints", "wait", "woken")
        atexit.register(lambda: json.dump(marks, open(os.environ["LOCKSTEP_TIMELINE"], "w")))
    """
)


def _timed(cls, name: str, marks: dict, before: str | None, after: str | None) -> None:
    f = getattr(cls, name)

    def g(*args, **kwargs):
        if before:
            marks[before].append(time.monotonic_ns())
        out = f(*args, **kwargs)
        if after:
            marks[after].append(time.monotonic_ns())
        return out

    setattr(cls, name, g)


def _since(earlier: np.ndarray, later: np.ndarray) -> np.ndarray:
    """For each time in ``later``, the time since the latest of ``earlier`` before it (us)."""
    i = np.searchsorted(earlier, later, side="right") - 1
    ok = i >= 0
    return (later[ok] - earlier[i[ok]]) / 1000.0


def main() -> int:
    pc = load_planner_configs(None)
    plan = plan_throw(pc.vehicle, pc.pole, pc.throw)
    tmp = Path(tempfile.mkdtemp(prefix="timeline-"))
    bench_demo.one_flight(tmp / "warm-up", plan, False, 1)  # compiled steps loaded, caches warm

    hook = tmp / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(SITL_HOOK)
    os.environ["LOCKSTEP_TIMELINE"] = str(tmp / "sitl-marks.json")
    paths = [str(hook), os.environ.get("PYTHONPATH")]
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in paths if p)
    marks: dict[str, list[int]] = {"receive": [], "setpoint": [], "tick_end": []}
    _timed(experiment_mod.Experiment, "_receive", marks, "receive", None)
    _timed(experiment_mod.Experiment, "_tick", marks, None, "tick_end")
    _timed(link_mod.MavlinkLink, "send_rates_thrust", marks, None, "setpoint")
    res = bench_demo.one_flight(tmp / "timed", plan, False, 1)

    loop = {k: np.array(v) for k, v in marks.items()}
    sitl = {k: np.array(v) for k, v in json.loads((tmp / "sitl-marks.json").read_text()).items()}
    lo, hi = loop["receive"][200], loop["receive"][-200]  # the flight's middle: no start, no end

    def mid(a: np.ndarray) -> np.ndarray:
        return a[(a > lo) & (a < hi)]

    rows = [
        ("SITL: its setpoint seen -> the tick's marker out (physics, NatNet, telemetry)",
         _since(mid(sitl["woken"]), mid(sitl["marker"]))),
        ("marker out -> the flight loop starts its tick (UDP, the loop's wait)",
         _since(mid(sitl["marker"]), mid(loop["receive"]))),
        ("flight loop: tick start -> setpoint out (mocap, estimator, control)",
         _since(mid(loop["receive"]), mid(loop["setpoint"]))),
        ("setpoint out -> the SITL has it (UDP, the SITL's wait)",
         _since(mid(loop["setpoint"]), mid(sitl["woken"]))),
        ("beside the chain: SITL after its marker (captures, NatNet packing)",
         _since(mid(sitl["marker"]), mid(sitl["finished"]))),
        ("beside the chain: flight loop after its setpoint (ODOMETRY, monitors, log)",
         _since(mid(loop["setpoint"]), mid(loop["tick_end"]))),
    ]  # fmt: skip
    period = np.diff(mid(loop["receive"])) / 1000.0
    print(f"lockstep demo flight: {res['sim_s'] / res['loop_s']:.1f}x real time (loop), "
          f"{len(period)} ticks timed, {np.median(period):.0f} us per tick (median)")  # fmt: skip
    slow = period > 2 * np.median(period)  # the tail that the median leaves out
    print(f"tick period: mean {period.mean():.0f} us, p90 {np.percentile(period, 90):.0f}, "
          f"p99 {np.percentile(period, 99):.0f}; {slow.sum()} ticks over twice the median "
          f"take {period[slow].sum() / period.sum():.0%} of the time")  # fmt: skip
    print()
    print("| link of the tick | p50 us | p90 us |")
    print("|---|---:|---:|")
    for name, x in rows:
        print(f"| {name} | {np.median(x):.0f} | {np.percentile(x, 90):.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
