"""Cost of one pole-EKF predict + update (issue 5 target: median <= 100 us), and
the estimator's cost per tick of the lockstep demo (issue 4's real-time factor).

Runs the estimator on synthetic mocap frames (tests/flightstack/test_estimation_sim.py:
balance, swing, release, free flight; 200 Hz, 1 mm / 0.5 deg, 30 ms latency) and
times, per frame, ``update_mocap`` (vehicle KF predict + correct, pole EKF
predict + gate + update, release test) and, per 100 Hz tick, ``estimate(now)``
(both carried 30 ms forward). Also the pole EKF alone (predict one 5 ms step +
update) in each mode, and one flight prediction (computed when
``PoleVehicleEstimator.prediction`` is read).

``--demo``: one lockstep demo flight (``bench/bench_demo.py``'s, SITL subprocess),
the estimator's calls of each tick (its frames' ``update_mocap`` + ``estimate``)
timed in the flight loop itself (thread CPU time), by pole mode; then the same
recorded calls replayed in this process on the compiled path (``[estimator] jit``,
the default) and on the numpy path (``jit = false``), with the largest difference
between the two paths' estimates.

    python bench/bench_estimation.py [--demo]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "flightstack"))

from test_estimation_sim import mocap_frames, simulate  # noqa: E402

from flightstack.estimation import FREE, EstimatorConfig, PoleVehicleEstimator  # noqa: E402
from flightstack.estimation.pole_ekf import axis_of  # noqa: E402
from planner.config import PoleConfig, VehicleConfig  # noqa: E402


def stats(xs) -> str:
    a = np.array(xs) * 1e6
    return f"median {np.median(a):7.1f} us  p90 {np.percentile(a, 90):7.1f} us  (n = {len(a)})"


class Timer:
    """Wall time and this thread's CPU time of a block (the CPU time leaves out
    what the shared cores spent on other processes)."""

    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.thread_time()
        return self

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self.w
        self.cpu = time.thread_time() - self.c


def main() -> None:
    veh, pole = VehicleConfig(), PoleConfig()
    truth = simulate(veh, pole, 3.3, throw_at=2.0, seed=4)
    frames = mocap_frames(truth, seed=5)
    t_build = time.perf_counter()
    est = PoleVehicleEstimator(veh, pole, EstimatorConfig())
    t_build = time.perf_counter() - t_build
    upd = {"attached": [], "free": []}
    estimate = {"attached": [], "free": []}
    ekf = {"attached": [], "free": []}
    ekf_cpu = {"attached": [], "free": []}
    pred = []
    fi = 0
    for k, (_t, a_q, omega) in enumerate(truth.commands):
        now = k * 0.01
        while fi < len(frames) and frames[fi][0] <= now + 1e-9:
            f = frames[fi][1]
            t0 = time.perf_counter()
            est.update_mocap(f)
            upd[est.mode or "attached"].append(time.perf_counter() - t0)
            fi += 1
            # The pole EKF alone, on a copy-free re-run of one step: predict 5 ms + update.
            pb = f.bodies["pole"]
            n = axis_of(pb.q)
            if est.mode == FREE:
                x, P = est.free.x.copy(), est.free.P.copy()
                with Timer() as tm:
                    est.free.predict(est.free.t + 0.005)
                    est.free.apply(est.free.innovation(pb.p, n))
                ekf["free"].append(tm.wall)
                ekf_cpu["free"].append(tm.cpu)
                est.free.ekf.x, est.free.ekf.P = x, P
                est.free.t -= 0.005
            else:
                x, P = est.attached.x.copy(), est.attached.P.copy()
                seg = [(0.005, np.array([0.0, 0.0, 0.0]))]
                d = pb.p - f.bodies["vehicle"].p
                with Timer() as tm:
                    est.attached.predict(seg, est.attached.t + 0.005)
                    est.attached.apply(est.attached.innovation(d, n, 2e-6 * np.eye(3)))
                ekf["attached"].append(tm.wall)
                ekf_cpu["attached"].append(tm.cpu)
                est.attached.ekf.x, est.attached.ekf.P = x, P
                est.attached.t -= 0.005
        t0 = time.perf_counter()
        _v, p = est.estimate(now)
        estimate[p.mode].append(time.perf_counter() - t0)
        if est._prediction_from is not None and est._prediction is None:  # a new one
            t0 = time.perf_counter()
            _ = est.prediction
            pred.append(time.perf_counter() - t0)
        est.set_inputs(now, a_q, omega)
    print(f"machine: {platform.machine()}, {platform.python_implementation()} "
          f"{platform.python_version()}, {platform.node()}")  # fmt: skip
    print(f"estimator construction (CasADi functions built): {t_build * 1e3:.1f} ms")
    for mode in ("attached", "free"):
        print(f"pole EKF predict + update, {mode:8s}: {stats(ekf[mode])}")
        print(f"  the same, CPU time of the thread:  {stats(ekf_cpu[mode])}")
    for mode in ("attached", "free"):
        print(f"update_mocap (vehicle + pole), {mode:8s}: {stats(upd[mode])}")
        print(f"estimate(now), 30 ms ahead, {mode:8s}: {stats(estimate[mode])}")
    print(f"flight prediction (50 Hz in free flight, when read): {stats(pred)}")
    target = 100e-6
    worst = max(np.median(ekf["attached"]), np.median(ekf["free"]))
    print(f"target median <= 100 us: worst-mode median {worst * 1e6:.1f} us "
          f"({'met' if worst <= target else 'NOT met'}, ratio {worst / target:.2f})")  # fmt: skip


def _mode(est) -> str:
    if est.mode is None:
        return "none"
    if est.mode == FREE:
        return "free, at rest" if est.free.resting else "free, in flight"
    return "attached"


def demo() -> None:
    """One lockstep demo flight, the estimator timed per tick; then its calls replayed."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_demo

    from flightstack.estimation import estimator as est_mod
    from planner.config import load_planner_configs
    from planner.throw import plan_throw

    cls = est_mod.PoleVehicleEstimator
    calls, per_tick, made = [], [], []
    acc = [0.0]
    orig = cls.__init__, cls.update_mocap, cls.estimate, cls.set_inputs

    def init(self, *args, **kw):
        made.append(args)
        orig[0](self, *args, **kw)

    def update_mocap(self, frame):
        c = time.thread_time()
        orig[1](self, frame)
        acc[0] += time.thread_time() - c
        calls.append(("frame", frame))

    def estimate(self, now):
        c = time.thread_time()
        out = orig[2](self, now)
        per_tick.append((_mode(self), acc[0] + time.thread_time() - c))
        acc[0] = 0.0
        calls.append(("estimate", now, out))
        return out

    def set_inputs(self, t, a_q, omega):
        calls.append(("inputs", t, a_q, omega))
        orig[3](self, t, a_q, omega)

    cls.__init__, cls.update_mocap, cls.estimate, cls.set_inputs = (
        init, update_mocap, estimate, set_inputs,
    )  # fmt: skip
    pc = load_planner_configs(None)
    plan = plan_throw(pc.vehicle, pc.pole, pc.throw)
    with tempfile.TemporaryDirectory() as tmp:
        r = bench_demo.one_flight(Path(tmp) / "demo", plan, realtime=False, seed=1)
    cls.__init__, cls.update_mocap, cls.estimate, cls.set_inputs = orig
    outcome = "success" if r["success"] else "ABORT " + r["reason"]
    print(f"\nlockstep demo: {outcome}, {r['ticks']} ticks, real-time factor "
          f"{r['sim_s'] / r['wall_s']:.1f}x (flight loop {r['sim_s'] / r['loop_s']:.1f}x), "
          f"load average {os.getloadavg()[0]:.1f}")  # fmt: skip
    print(
        "estimator per tick in the flight loop (its frames' update_mocap + estimate, thread CPU):"
    )
    for mode in ("attached", "free, in flight", "free, at rest"):
        print(f"  {mode:16s}: {stats([c for m, c in per_tick if m == mode])}")
    ticks = [c for _m, c in per_tick]
    print(f"  {'all':16s}: {stats(ticks)}, mean {np.mean(ticks) * 1e6:.1f} us")

    veh_cfg, pole_cfg, cfg = made[0]
    replays = {}
    for jit in (True, False):
        est = PoleVehicleEstimator(veh_cfg, pole_cfg, dataclasses.replace(cfg, jit=jit))
        cpu, out, acc0, per_call = [], [], 0.0, {"frame": [], "estimate": [], "messages": []}
        for c in calls:
            t0 = time.thread_time()
            if c[0] == "frame":
                est.update_mocap(c[1])
                dt = time.thread_time() - t0
                acc0 += dt
                per_call["frame"].append(dt)
            elif c[0] == "estimate":
                v, p = est.estimate(c[1])
                dt = time.thread_time() - t0
                out.append((v, p))
                cpu.append(acc0 + dt)
                per_call["estimate"].append(dt)
                acc0 = 0.0
                t0 = time.thread_time()
                v.message()
                if p.valid:
                    p.message()
                per_call["messages"].append(time.thread_time() - t0)
            else:
                est.set_inputs(*c[1:])
        replays[jit] = cpu, out
        print(f"replayed, {'compiled (jit) ' if jit else 'numpy (no jit)'}: {stats(cpu)}, "
              f"mean {np.mean(cpu) * 1e6:.1f} us")  # fmt: skip
        for name, what in (
            ("frame", "update_mocap"),
            ("estimate", "estimate"),
            ("messages", "both estimates' message() (logging, after the setpoint)"),
        ):
            print(f"  per call, {what}: {stats(per_call[name])}")  # fmt: skip
    diff = 0.0
    for (v1, p1), (v2, p2) in zip(replays[True][1], replays[False][1], strict=True):
        if v1.valid and p1.valid and p2.valid:
            diff = max(
                diff, float(np.max(np.abs(v1.p - v2.p))), float(np.max(np.abs(p1.s_p - p2.s_p)))
            )
    print(f"largest difference of the two paths' estimates (vehicle p, pole s_p): {diff:.1e}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", action="store_true", help="also time the lockstep demo's estimator")
    if ap.parse_args().demo:
        main()
        demo()
    else:
        main()
