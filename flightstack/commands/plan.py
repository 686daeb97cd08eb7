"""`flightstack plan`: solve the throw problem (65), verify it, write plan.json (and a figure)."""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from flightstack.errors import FlightstackError
from planner.config import (
    PoleConfig,
    ThrowConfig,
    VehicleConfig,
    load_spec,
    resolve_file,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="DIR|FILE", help="config directory or one .toml file")
    parser.add_argument("--out", default="plan.json", help="plan file to write (default plan.json)")
    parser.add_argument("--plot", metavar="PNG", help="also write a figure like the seed's Fig. 5")
    parser.add_argument("--T", type=float, help="maneuver duration, s (overrides throw.toml)")
    parser.add_argument("--nodes", type=int, help="number of intervals")
    parser.add_argument("--substeps", type=int, help="RK4 substeps per interval")
    parser.add_argument(
        "--s-T", type=float, nargs=7, metavar="V",
        help="final state x_q z_q vx_q vz_q theta alpha alpha_dot",
    )  # fmt: skip
    parser.add_argument("--u-T", type=float, nargs=2, metavar="V", help="final input a_q omega_y")
    parser.add_argument(
        "--weights", type=float, nargs=3, metavar=("ALPHA", "A_Q", "OMEGA_Y"),
        help="cost weights of (65)",
    )  # fmt: skip
    parser.add_argument(
        "--no-input-lag", action="store_true",
        help="the seed's problem (65) alone, not limited to what the vehicle's inner loop "
        "can follow (throw.toml input_lag)",
    )  # fmt: skip
    parser.add_argument(
        "--catch-height", type=float, metavar="Z",
        help="report when and where the pole's lower tip descends through Z (m, from the "
        "throw start; default: its height at the release), and its tilt there",
    )  # fmt: skip


def _overrides(args: argparse.Namespace) -> dict:
    over: dict = {}
    for key, value in (("T", args.T), ("nodes", args.nodes), ("substeps", args.substeps),
                       ("s_T", args.s_T), ("u_T", args.u_T)):  # fmt: skip
        if value is not None:
            over[key] = list(value) if isinstance(value, list) else value
    if args.no_input_lag:
        over["input_lag"] = False
    if args.weights is not None:
        over["weights"] = dict(zip(("alpha", "a_q", "omega_y"), args.weights, strict=True))
    return over


def run(args: argparse.Namespace) -> int:
    # here, not at the top: every command's parser is built at start-up, and the
    # planner's solver and scipy take ~1 s to import that the other commands do not need
    from planner.flight import plan_release_state, predict_flight
    from planner.plan import save_plan
    from planner.throw import plan_throw

    vehicle = load_spec(VehicleConfig, resolve_file(args.config, "vehicle.toml"))
    pole = load_spec(PoleConfig, resolve_file(args.config, "pole.toml"))
    throw = load_spec(ThrowConfig, resolve_file(args.config, "throw.toml"), _overrides(args))
    t0 = time.perf_counter()
    plan = plan_throw(vehicle, pole, throw)
    total = time.perf_counter() - t0
    # The plan's origin is the throw start, start_height above the floor.
    s_release = plan_release_state(plan)
    height = args.catch_height
    if height is None:  # where a catcher would wait: the lower tip's height at the release
        height = float(s_release[2] - pole.L * abs(s_release[8]))
    flight = predict_flight(s_release, pole, tip_height=height, ground=-throw.start_height)
    try:
        out = save_plan(plan, args.out)
    except OSError as exc:
        raise FlightstackError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    _summary(plan, flight, vehicle, throw, total, pole)
    print(f"wrote {out}")
    if args.plot:
        from planner.plot import plot_plan

        try:
            print(f"wrote {plot_plan(plan, args.plot, flight)}")
        except (OSError, ValueError) as exc:  # ValueError: unknown image format
            raise FlightstackError(f"cannot write the figure {args.plot}: {exc}") from None
    return 0


def _summary(plan, flight, vehicle, throw, total: float, pole) -> None:
    from planner.plan import STATE_NAMES

    s = plan.solver
    print(
        f"throw (65): {s['status']}, {s['iterations']} iterations, solve "
        f"{1e3 * s['solve_time_s']:.0f} ms (total with build and check {1e3 * total:.0f} ms), "
        f"cost {s['cost']:.4f}"
    )
    print(f"  {'':10s} {'planned':>10s} {'requested':>10s}")
    for name, got, want in zip(STATE_NAMES, plan.state[-1], throw.s_T, strict=True):
        print(f"  {name:10s} {got:10.4f} {want:10.4f}")
    for name, got, want in zip(("a_q(T)", "omega_y(T)"), plan.input[-1], throw.u_T, strict=True):
        print(f"  {name:10s} {got:10.4f} {want:10.4f}")
    a, w = plan.input[:, 0], plan.input[:, 1]
    print(
        f"  inputs: a_q in [{a.min():.2f}, {a.max():.2f}] (bounds [{vehicle.a_q_min:g}, "
        f"{vehicle.a_q_max:g}]) m/s^2, max |omega_y| {np.abs(w).max():.2f} "
        f"(bound {vehicle.omega_max:g}) rad/s"
    )
    lag = plan.params.get("input_lag")
    if lag:
        print(
            f"  within the inner loop: thrust_tau {1e3 * lag['thrust_tau']:g} ms, rate_tau "
            f"{1e3 * lag['rate_tau']:g} ms, |dOmega_y/dt| <= {lag['ang_accel_max']:g} rad/s^2"
        )
    else:
        print("  without the inner loop's lag (input_lag = false): the seed's (65) alone")
    fn = plan.F_N_per_mass
    print(f"  F_N/m_p: min {fn.min():.4f} m/s^2, at T {fn[-1]:.4f} m/s^2 (release when 0)")
    v = plan.verification
    print(
        f"  re-integration at T: {1e3 * v['final_error_pos_m']:.3f} mm, "
        f"{1e3 * v['final_error_ang_rad']:.3f} mrad (limits {1e3 * v['max_error_pos_m']:g} mm, "
        f"{1e3 * v['max_error_ang_rad']:g} mrad)"
    )
    ap = flight.apex_position
    print(
        f"  pole after release: apex z = {ap[2]:.3f} m (x = {ap[0]:.3f} m) "
        f"at +{flight.apex_time:.3f} s"
    )
    if flight.tip_time is not None:
        tp, n = flight.tip_position, flight.tip_state[6:9]
        tilt = math.degrees(math.acos(min(1.0, abs(float(n[2])))))
        print(
            f"  lower tip through z = {flight.tip_height:.3g} m at +{flight.tip_time:.3f} s, "
            f"x = {tp[0]:.3f} m, {tilt:.0f} deg from vertical (a cup takes "
            f"{math.degrees(pole.cup_tilt_limit):.0f}: pole.toml cup_tilt_limit)"
        )
    if flight.landing_time is not None:
        lp = flight.landing_position
        print(
            f"  lands on the floor ({-flight.ground:g} m below the throw start) at "
            f"x = {lp[0]:.3f} m, "
            f"+{flight.landing_time:.3f} s"
        )
