"""Benchmark of the throw planner on the Fig. 5 problem (100 nodes) and of the pole-flight
prediction.

    /work/venv/bin/python bench/bench_planner.py [--repeats 7]

Measures, in one process:
- cold plan: build the transcription (NLP, derivatives, Ipopt) and solve from the
  straight-line guess; the first one in the process also pays CasADi/Ipopt/MUMPS
  start-up and is reported apart;
- warm re-solve: s_T perturbed by a few cm and hundredths of a radian, started from
  the previous primal/dual solution with the already built solver;
- a straightforward CasADi Opti formulation of the same problem (same RK4 shooting,
  piecewise-linear inputs, cost, bounds, F_N >= 0, Ipopt options), build + solve;
- predict_flight from the plan's release (what the estimator calls at 50 Hz).
Targets (2-core machine): cold <= 100 ms, warm <= 15 ms, >= 10x faster than Opti,
prediction well under 20 ms.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import time

import casadi as ca
import numpy as np

from planner.config import load_planner_configs
from planner.flight import plan_release_state, predict_flight
from planner.models import G, normal_force_2d, throw_dynamics_2d
from planner.throw import RK4_SUBSTEPS, ThrowTranscription, build_plan


def opti_plan(vehicle, pole, throw, substeps: int = RK4_SUBSTEPS):
    """(65) written the obvious way with casadi.Opti: (cost, iterations, build_s, solve_s)."""
    t0 = time.perf_counter()
    N, T, L = throw.nodes, throw.T, pole.L
    w = throw.weights
    opti = ca.Opti()
    X = opti.variable(7, N + 1)
    U = opti.variable(2, N + 1)
    dt = T / N / substeps
    J = 0
    for k in range(N):
        x = X[:, k]
        for j in range(substeps):

            def rhs(xx, tau, k=k):
                u = U[:, k] + (U[:, k + 1] - U[:, k]) * tau
                cost = w.alpha * xx[5] ** 2 + w.a_q * (u[0] - G) ** 2 + w.omega_y * u[1] ** 2
                return throw_dynamics_2d(xx, u, L), cost

            ta, tm, tb = j / substeps, (j + 0.5) / substeps, (j + 1) / substeps
            k1, l1 = rhs(x, ta)
            k2, l2 = rhs(x + dt / 2 * k1, tm)
            k3, l3 = rhs(x + dt / 2 * k2, tm)
            k4, l4 = rhs(x + dt * k3, tb)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            J = J + dt / 6 * (l1 + 2 * l2 + 2 * l3 + l4)
        opti.subject_to(X[:, k + 1] == x)
        if k > 0:
            opti.subject_to(normal_force_2d(X[:, k], U[:, k], L) >= 0)
    opti.subject_to(opti.bounded(vehicle.a_q_min, U[0, :], vehicle.a_q_max))
    opti.subject_to(opti.bounded(-vehicle.omega_max, U[1, :], vehicle.omega_max))
    opti.subject_to(X[:, 0] == 0)
    opti.subject_to(U[:, 0] == ca.vertcat(G, 0))
    opti.subject_to(X[:, N] == ca.DM(throw.s_T))
    opti.subject_to(U[:, N] == ca.DM(throw.u_T))
    opti.minimize(J)
    s = np.linspace(0, 1, N + 1)
    opti.set_initial(X, np.outer(throw.s_T, s))
    opti.set_initial(U, np.outer([G, 0.0], 1 - s) + np.outer(throw.u_T, s))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": 1e-8})
    t1 = time.perf_counter()
    sol = opti.solve()
    t2 = time.perf_counter()
    return float(sol.value(J)), int(sol.stats()["iter_count"]), t1 - t0, t2 - t1


def ms(x: float) -> str:
    return f"{1e3 * x:7.1f} ms"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    c = load_planner_configs()
    vehicle, pole, shipped = c.vehicle, c.pole, c.throw
    # The seed's problem (65) alone, as the Opti formulation states it; the shipped
    # configs' plan (input_lag: the inner loop's rows as well) is timed after it.
    throw = dataclasses.replace(shipped, input_lag=False)
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"machine: {platform.processor() or platform.machine()}, {platform.python_version()}, "
          f"casadi {ca.__version__}, nodes {throw.nodes}, RK4 substeps {RK4_SUBSTEPS}")  # fmt: skip

    def cold():
        t0 = time.perf_counter()
        tr = ThrowTranscription(throw.nodes, lag=throw.input_lag)
        t1 = time.perf_counter()
        sol = tr.solve(vehicle, pole, throw)
        t2 = time.perf_counter()
        return tr, sol, t1 - t0, t2 - t1

    tr, sol, b0, s0 = cold()
    print(f"first cold plan in process: build {ms(b0)}  solve {ms(s0)}  total {ms(b0 + s0)}"
          f"  ({sol.iterations} it, cost {sol.cost:.6f})")  # fmt: skip
    builds, solves, cpus = [], [], []
    for _ in range(args.repeats):
        c0 = time.process_time()
        tr, sol, b, s = cold()
        cpus.append(time.process_time() - c0)
        builds.append(b)
        solves.append(s)
    totals = [b + s for b, s in zip(builds, solves, strict=True)]
    cold_med = statistics.median(totals)
    print(f"cold plan (median of {args.repeats}): build {ms(statistics.median(builds))}  "
          f"solve {ms(statistics.median(solves))}  total {ms(cold_med)}  "
          f"max {ms(max(totals))}  CPU {ms(statistics.median(cpus))}  "
          f"({sol.iterations} it)")  # fmt: skip

    rng = np.random.default_rng(1)
    tr.solver("warm")  # built once, like the cold solver
    warm_t, warm_it, warm_cpu = [], [], []
    for _ in range(args.repeats * 3):
        d = np.zeros(7)
        d[0:2] = rng.uniform(-0.05, 0.05, 2)  # a few cm
        d[4:6] = rng.uniform(-0.03, 0.03, 2)  # hundredths of a radian
        pert = dataclasses.replace(throw, s_T=tuple(np.array(throw.s_T) + d))
        t0, c0 = time.perf_counter(), time.process_time()
        ws = tr.solve(vehicle, pole, pert, warm=sol)
        warm_t.append(time.perf_counter() - t0)
        warm_cpu.append(time.process_time() - c0)
        warm_it.append(ws.iterations)
    warm_med = statistics.median(warm_t)
    print(f"warm re-solve (median of {len(warm_t)}): {ms(warm_med)}  max {ms(max(warm_t))}  "
          f"CPU {ms(statistics.median(warm_cpu))}  "
          f"iterations {min(warm_it)}..{max(warm_it)}")  # fmt: skip

    o_cost, o_it, o_build, o_solve = opti_plan(vehicle, pole, throw)
    o_total = o_build + o_solve
    print(f"Opti formulation: build {ms(o_build)}  solve {ms(o_solve)}  total {ms(o_total)}  "
          f"({o_it} it, cost {o_cost:.6f}, ours {sol.cost:.6f})")  # fmt: skip
    print(
        f"ratio Opti / cold plan: {o_total / cold_med:.1f}x; Opti / warm: {o_total / warm_med:.0f}x"
    )

    t0 = time.perf_counter()
    plan = build_plan(sol, vehicle, pole, throw)
    print(f"re-integration check (100 DOP853 intervals): {ms(time.perf_counter() - t0)}")
    s_p = plan_release_state(plan)
    predict_flight(s_p, pole, tip_height=1.5)  # builds the CasADi integrator once
    pt = []
    for _ in range(50):
        t0 = time.perf_counter()
        f = predict_flight(s_p, pole, tip_height=1.5)
        pt.append(time.perf_counter() - t0)
    print(f"predict_flight (apex, tip at 1.5 m, landing after {f.landing_time:.2f} s): "
          f"median {ms(statistics.median(pt))}  max {ms(max(pt))}")  # fmt: skip
    lag_cold, lag_warm = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        tl = ThrowTranscription(shipped.nodes, lag=True)
        lsol = tl.solve(vehicle, pole, shipped)
        lag_cold.append(time.perf_counter() - t0)
    tl.solver("warm")
    for _ in range(args.repeats * 3):
        d = np.zeros(7)
        d[0:2] = rng.uniform(-0.05, 0.05, 2)
        d[4:6] = rng.uniform(-0.03, 0.03, 2)
        pert = dataclasses.replace(shipped, s_T=tuple(np.array(shipped.s_T) + d))
        t0 = time.perf_counter()
        tl.solve(vehicle, pole, pert, warm=lsol)
        lag_warm.append(time.perf_counter() - t0)
    print(f"with the inner loop (throw.toml input_lag, the shipped default): cold "
          f"{ms(statistics.median(lag_cold))}  warm {ms(statistics.median(lag_warm))} "
          f"(medians; {lsol.iterations} it, cost {lsol.cost:.6f})")  # fmt: skip
    ok = cold_med <= 0.1 and warm_med <= 0.015 and o_total / cold_med >= 10
    print(f"targets (cold <= 100 ms, warm <= 15 ms, >= 10x Opti): {'met' if ok else 'MISSED'}")


if __name__ == "__main__":
    main()
