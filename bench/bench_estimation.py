"""Cost of one pole-EKF predict + update (issue 5 target: median <= 100 us).

Runs the estimator on synthetic mocap frames (tests/flightstack/test_estimation_sim.py:
balance, swing, release, free flight; 200 Hz, 1 mm / 0.5 deg, 30 ms latency) and
times, per frame, ``update_mocap`` (vehicle KF predict + correct, pole EKF
predict + gate + update, release test) and, per 100 Hz tick, ``estimate(now)``
(both carried 30 ms forward). Also the pole EKF alone (predict one 5 ms step +
update) in each mode, and one flight prediction.

    python bench/bench_estimation.py
"""

from __future__ import annotations

import platform
import sys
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
        n_pred = est.prediction
        t0 = time.perf_counter()
        _v, p = est.estimate(now)
        dt = time.perf_counter() - t0
        if est.prediction is not n_pred:
            pred.append(dt)
        else:
            estimate[p.mode].append(dt)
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
    print(f"estimate(now) + flight prediction (free): {stats(pred)}")
    target = 100e-6
    worst = max(np.median(ekf["attached"]), np.median(ekf["free"]))
    print(f"target median <= 100 us: worst-mode median {worst * 1e6:.1f} us "
          f"({'met' if worst <= target else 'NOT met'}, ratio {worst / target:.2f})")  # fmt: skip


if __name__ == "__main__":
    main()
