"""Benchmark of the offboard experiment end to end (issue 4, "Done when").

1. Lockstep: the demo's flight (SITL subprocess + ``flightstack fly`` loop, the same
   code as ``flightstack demo``), real-time factor = sim seconds / wall seconds of
   the flight itself (planning, SITL start-up and analysis excluded), and the
   loop's own compute time per tick.
2. Real time at 100 Hz (SITL ``--realtime``, default configs): how many flights
   end in success, the setpoint period jitter (the intervals between consecutive
   setpoints sent, against 10 ms) and the mocap-frame-to-setpoint latency (newest
   frame taken off the socket -> that tick's setpoint sent), p50 / p99 / max, over
   all ticks and over the ticks that started on time (< 1 ms late: what the loop
   does when the machine lets it run).

Usage: ``/work/venv/bin/python bench/bench_demo.py [--runs N] [--skip-realtime]
[--realtime-runs N] [--busy-wait | --config DIR]`` (``--runs 0``: real time only;
``--config``: one config against another, e.g. a directory holding an
``experiment.toml`` of ``[timing] send_phase_s = 0.0``).
Prints a Markdown table for bench/README.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the flightstack CLI does

import numpy as np  # noqa: E402

import flightstack.experiment as experiment_mod  # noqa: E402
import runlog  # noqa: E402
from flightstack.commands.demo import SitlProcess  # noqa: E402
from flightstack.commands.fly import fly, make_link  # noqa: E402
from flightstack.config import load_experiment_config  # noqa: E402
from planner.config import load_planner_configs  # noqa: E402
from planner.plan import save_plan  # noqa: E402
from planner.throw import plan_throw  # noqa: E402

_marks: dict[str, float] = {}
_connect = experiment_mod.Experiment._connect
_finish = experiment_mod.Experiment._finish


def _timed_connect(self) -> None:
    """Set-up ends and the flight loop begins when the experiment has connected."""
    _connect(self)
    _marks["loop_wall"], _marks["loop_cpu"] = time.monotonic(), time.thread_time()


def _timed_finish(self, *args, **kwargs):
    _marks["end_wall"], _marks["end_cpu"] = time.monotonic(), time.thread_time()
    return _finish(self, *args, **kwargs)


experiment_mod.Experiment._connect = _timed_connect
experiment_mod.Experiment._finish = _timed_finish


def one_flight(out: Path, plan, realtime: bool, seed: int, config: Path | None = None) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    save_plan(plan, out / "plan.json")
    cfgs = load_experiment_config(config)
    link = make_link("pymavlink", "udpin:127.0.0.1:0", cfgs, 1)
    port = link.local_address[1]
    argv = ["--mavlink", f"udpout:127.0.0.1:{port}", "--natnet", "127.0.0.1:0",
            "--realtime" if realtime else "--lockstep", "--seed", str(seed),
            "--log", str(out / "sitl.mcap")]  # fmt: skip
    if config is not None:
        argv += ["--config", str(config)]
    sitl = SitlProcess(argv, out / "sitl.log")
    try:
        import flightstack.estimation.estimator  # noqa: F401  (as the demo, while the SITL starts)

        natnet = sitl.wait_ready(60.0)
        args = argparse.Namespace(
            config=str(config) if config else None, connect=link.url,
            natnet=f"{natnet[0]}:{natnet[1]}", plan=str(out / "plan.json"),
            log=str(out / "run.mcap"), backend="pymavlink", lockstep=not realtime, sysid=1,
            quiet=True,
        )  # fmt: skip
        _marks.clear()
        w0 = time.monotonic()
        outcome = fly(args, None, link=link, plan=plan)
        wall = time.monotonic() - w0
    finally:
        sitl.stop()
    res = {
        "success": outcome.success,
        "reason": outcome.reason,
        "sim_s": outcome.t_end,
        "wall_s": wall,
        "ticks": outcome.ticks,
        "compute_ms": np.asarray(outcome.compute_ms),
        # fly() up to the connected experiment: configs, estimator (compiled steps),
        # controllers' gains, run log, MAVLink/NatNet connect
        "setup_s": _marks["loop_wall"] - w0,
        "loop_s": _marks["end_wall"] - _marks["loop_wall"],
        # CPU of the loop's thread over the loop, per tick (the wall time per tick
        # also holds the SITL's share and what other processes take of the cores)
        "loop_cpu_ms": (_marks["end_cpu"] - _marks["loop_cpu"]) * 1000.0 / max(outcome.ticks, 1),
    }
    if realtime:
        sp_t, comp, lat = [], {}, []
        for topic, _t, m in runlog.read(out / "run.mcap", topics=["/setpoint", "/timing/loop"]):
            if topic == "/setpoint" and m["sent"]:
                sp_t.append(m["t"])
            elif topic == "/timing/loop":
                comp[round(m["t"], 6)] = m["compute_ms"]
                if m["frame_to_setpoint_ms"] is not None:
                    lat.append(m["frame_to_setpoint_ms"])
        # send time = tick start (monotonic) + compute time of that tick
        send = np.array([t + comp.get(round(t, 6), 0.0) / 1000.0 for t in sp_t])
        period = np.diff(send) * 1000.0
        res["period_ms"] = period
        res["jitter_ms"] = np.abs(period - 1000.0 / cfgs.experiment.link.setpoint_rate_hz)
        res["latency_ms"] = np.asarray(lat)
        res["clock"] = outcome.clock.jitter_stats()
        # per tick: did it start on time (< 1 ms late)? Separates the loop's own
        # timing from the machine's stalls (tens of ms on this VM).
        late = np.asarray(outcome.clock.lateness) * 1000.0
        lat_on_time, n = [], min(len(late), len(lat_by_tick := _latency_by_tick(out)))
        for k in range(n):
            if late[k] < 1.0 and lat_by_tick[k] is not None:
                lat_on_time.append(lat_by_tick[k])
        res["latency_on_time_ms"] = np.asarray(lat_on_time)
        m = min(len(late), len(period) + 1)
        ok = (late[1:m] < 1.0) & (late[: m - 1] < 1.0)
        res["jitter_on_time_ms"] = res["jitter_ms"][: m - 1][ok]
        res["late_ticks"] = int(np.sum(late >= 1.0))
        clock = runlog.decode_metadata(runlog.read_metadata(out / "run.mcap").get("clock", {}))
        res["phase_lag_ms"] = clock.get("phase_lag_ms")  # the lock's lag at the end
        res["late_frame_waits"] = clock.get("late_frame_waits")
        res["clock_lateness_ms"] = late
    return res


def _latency_by_tick(out: Path) -> list:
    return [
        m["frame_to_setpoint_ms"]
        for _topic, _t, m in runlog.read(out / "run.mcap", topics=["/timing/loop"])
    ]


def pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="lockstep runs (default 3)")
    ap.add_argument("--skip-realtime", action="store_true")
    ap.add_argument("--realtime-runs", type=int, default=3, help="real-time runs (default 3)")
    ap.add_argument(
        "--busy-wait",
        action="store_true",
        help="real time with both sides polling: [timing] busy_wait = true and the SITL's "
        "[clock] realtime_spin_s = 3 ms (never sleeps)",
    )
    ap.add_argument(
        "--config",
        type=Path,
        help="config directory for the real-time runs (files or tables left out keep their "
        "defaults), e.g. one [mocap] phase_lag_s against another",
    )
    args = ap.parse_args()
    if args.busy_wait and args.config is not None:
        ap.error("--busy-wait makes its own configs: not with --config")
    pc = load_planner_configs(None)
    plan = plan_throw(pc.vehicle, pc.pole, pc.throw)
    load = os.getloadavg()[0]
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}, load average {load:.1f}")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for i in range(args.runs):
            r = one_flight(Path(tmp) / f"lock{i}", plan, realtime=False, seed=1 + i)
            rows.append(r)
            c = r["compute_ms"]
            print(f"lockstep run {i + 1}: {r['sim_s']:.1f} sim s in {r['wall_s']:.2f} wall s = "
                  f"{r['sim_s'] / r['wall_s']:.1f}x real time (set-up {r['setup_s']:.2f} s, "
                  f"loop {r['loop_s']:.2f} s = {r['sim_s'] / r['loop_s']:.1f}x); loop compute "
                  f"p50 {pct(c, 50):.2f} ms, p99 {pct(c, 99):.2f} ms "
                  f"({c.sum() / 1000 / r['wall_s']:.0%} of the wall time), loop thread CPU "
                  f"{r['loop_cpu_ms']:.2f} ms per tick; "
                  f"{'success' if r['success'] else 'ABORT ' + r['reason']}",
                  flush=True)  # fmt: skip
        rtf = [r["sim_s"] / r["wall_s"] for r in rows]
        rtf_loop = [r["sim_s"] / r["loop_s"] for r in rows]
        if rows:  # (--runs 0: real time only)
            print("\n| lockstep demo flight | value | target |\n|---|---:|---:|")
            print(f"| real-time factor, fly() end to end (median of {len(rtf)}) | "
                  f"{np.median(rtf):.1f}x | >= 20x (aim 50x) |")  # fmt: skip
            print(f"| real-time factor, flight loop only (first tick to end) | "
                  f"{np.median(rtf_loop):.1f}x | - |")  # fmt: skip
            print(f"| the same, the process's first flight (what `flightstack demo` flies) | "
                  f"{rtf[0]:.1f}x | - |")  # fmt: skip
            print(f"| set-up before the first tick (median; the first flight's) | "
                  f"{np.median([r['setup_s'] for r in rows]):.2f} s; "
                  f"{rows[0]['setup_s']:.2f} s | - |")  # fmt: skip
            allc = np.concatenate([r["compute_ms"] for r in rows])
            print(f"| loop compute per tick (wall) p50 / p99 | {pct(allc, 50):.2f} / "
                  f"{pct(allc, 99):.2f} ms | - |")  # fmt: skip
            print(f"| loop thread CPU per tick (incl. waiting for the SITL's marker) | "
                  f"{np.median([r['loop_cpu_ms'] for r in rows]):.2f} ms | - |")  # fmt: skip
        if args.skip_realtime:
            return 0
        config = args.config
        if args.busy_wait:
            config = Path(tmp) / "busy"
            config.mkdir()
            (config / "experiment.toml").write_text("[timing]\nbusy_wait = true\n")
            (config / "sitl.toml").write_text("[clock]\nrealtime_spin_s = 0.003\n")
        rt = [
            one_flight(Path(tmp) / f"rt{i}", plan, realtime=True, seed=1 + i, config=config)
            for i in range(args.realtime_runs)
        ]
        ok = sum(r["success"] for r in rt)
        what = "both sides polling (--busy-wait)" if args.busy_wait else "default configs"
        if args.config is not None:
            what = f"configs from {args.config}"
        print(f"\nreal time, {what}: {ok} of {len(rt)} flights ended in success")
        for i, r in enumerate(rt):
            verdict = "success" if r["success"] else "ABORT " + r["reason"]
            lag = r["phase_lag_ms"]
            print(f"  run {i + 1}: {r['sim_s']:.1f} s flown, {r['late_ticks']} ticks started "
                  f">= 1 ms late, phase lag {'-' if lag is None else f'{lag:.2f} ms'}, "
                  f"{r['late_frame_waits']} waits for a late frame, {verdict}")  # fmt: skip
        j = np.concatenate([r["jitter_ms"] for r in rt])
        lat = np.concatenate([r["latency_ms"] for r in rt])
        j_ok = np.concatenate([r["jitter_on_time_ms"] for r in rt])
        lat_ok = np.concatenate([r["latency_on_time_ms"] for r in rt])
        late = np.concatenate([np.asarray(r["clock_lateness_ms"]) for r in rt])
        print("\n| real time, 100 Hz | p50 | p99 | max | target p99 |\n|---|---:|---:|---:|---:|")
        print(f"| setpoint period jitter, ms | {pct(j, 50):.3f} | {pct(j, 99):.3f} | "
              f"{j.max():.3f} | <= 1 |")  # fmt: skip
        print(f"| - between ticks that started on time | {pct(j_ok, 50):.3f} | "
              f"{pct(j_ok, 99):.3f} | {j_ok.max():.3f} | - |")  # fmt: skip
        print(f"| tick start lateness, ms | {pct(late, 50):.3f} | {pct(late, 99):.3f} | "
              f"{late.max():.3f} | - |")  # fmt: skip
        print(f"| mocap frame -> setpoint, ms | {pct(lat, 50):.3f} | {pct(lat, 99):.3f} | "
              f"{lat.max():.3f} | <= 2 |")  # fmt: skip
        print(f"| - ticks that started on time | {pct(lat_ok, 50):.3f} | "
              f"{pct(lat_ok, 99):.3f} | {lat_ok.max():.3f} | - |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
