"""Plan a throw of your own: change T or s_T, check the design condition, solve (65), save.

Shows the planner's public API end to end, without the command line:

1. load ``configs/vehicle.toml``, ``pole.toml``, ``throw.toml`` with the changed
   duration ``T`` or release state ``s_T`` as overrides
   (``planner.config.load_spec``, which validates them like the file itself);
2. check the design condition F_N(s_T, u_T) = 0, eq. (64)
   (``planner.throw.check_design_condition``); with ``--fix-thrust`` the release
   thrust a_T is set to the value that satisfies it (``planner.models.release_thrust``);
3. solve problem (65) with Ipopt and re-integrate the plan (``planner.throw.plan_throw``);
4. predict where the pole goes after the release (``planner.flight.predict_flight``);
5. write the plan file (``planner.plan.save_plan``), readable by ``flightstack fly``.

Positions are in the plan's frame: origin at the hover point where the throw
starts, x forward, z up (the seed's frame I). ``--start-height`` says how high
above the ground that point is (the SITL starts at 2 m), so the landing is found
at z = -start_height.

Run::

    python examples/plan_custom_throw.py --T 2.2 --out /tmp/plan.json
    python examples/plan_custom_throw.py --alpha-dot 2.4 --fix-thrust
"""

from __future__ import annotations

import argparse
import sys

from planner.config import PoleConfig, ThrowConfig, VehicleConfig, load_spec, resolve_file
from planner.errors import PlannerError
from planner.flight import plan_release_state, predict_flight
from planner.models import release_thrust
from planner.plan import STATE_NAMES, save_plan
from planner.throw import check_design_condition, plan_throw


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", metavar="DIR|FILE", help="config directory (default configs/)")
    parser.add_argument("--T", type=float, help="maneuver duration, s (default from throw.toml)")
    for i, name in enumerate(STATE_NAMES):
        parser.add_argument(
            f"--{name.replace('_', '-')}",
            type=float,
            dest=name,
            metavar="V",
            help=f"release state s_T[{i}] {name} (default from throw.toml)",
        )
    parser.add_argument(
        "--fix-thrust",
        action="store_true",
        help="set the release thrust a_T so that F_N(s_T, u_T) = 0 holds",
    )
    parser.add_argument("--start-height", type=float, default=2.0, help="m above ground (2.0)")
    parser.add_argument("--catch-height", type=float, default=1.0, help="m, plan frame (1.0)")
    parser.add_argument("--out", default="plan.json", help="plan file to write (plan.json)")
    args = parser.parse_args(argv)

    try:
        vehicle = load_spec(VehicleConfig, resolve_file(args.config, "vehicle.toml"))
        pole = load_spec(PoleConfig, resolve_file(args.config, "pole.toml"))
        throw_file = resolve_file(args.config, "throw.toml")
        throw = load_spec(ThrowConfig, throw_file)
        s_T = list(throw.s_T)
        for i, name in enumerate(STATE_NAMES):
            if getattr(args, name) is not None:
                s_T[i] = getattr(args, name)
        overrides: dict = {"s_T": s_T}
        if args.T is not None:
            overrides["T"] = args.T
        if args.fix_thrust:
            overrides["u_T"] = [release_thrust(s_T, pole.L), throw.u_T[1]]
        throw = load_spec(ThrowConfig, throw_file, overrides)
        fn = check_design_condition(pole, throw)
        print(f"design condition: F_N/m_p = {fn:+.4f} m/s^2 at T (|.| <= {throw.F_N_tol:g})")
        plan = plan_throw(vehicle, pole, throw)
        flight = predict_flight(
            plan_release_state(plan),
            pole,
            tip_height=args.catch_height,
            ground=-args.start_height,
        )
        out = save_plan(plan, args.out)
    except (PlannerError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1

    s = plan.solver
    print(f"solved (65): {s['status']}, {s['iterations']} iterations, cost {s['cost']:.3f}")
    print(f"T = {plan.T:g} s, release thrust a_T = {plan.input[-1, 0]:.3f} m/s^2")
    print(
        "release state  "
        + "  ".join(f"{n}={v:+.3f}" for n, v in zip(STATE_NAMES, plan.state[-1], strict=True))
    )
    print(f"F_N/m_p: min {plan.F_N_per_mass.min():+.4f}, at T {plan.F_N_per_mass[-1]:+.4f} m/s^2")
    ap = flight.apex_position
    print(f"apex: x = {ap[0]:.3f} m, z = {ap[2]:.3f} m at +{flight.apex_time:.3f} s")
    if flight.tip_time is not None:
        tp = flight.tip_position
        print(
            f"catch: lower tip through z = {args.catch_height:g} m at "
            f"+{flight.tip_time:.3f} s, x = {tp[0]:.3f} m"
        )
    if flight.landing_time is not None:
        lp = flight.landing_position
        print(f"landing: x = {lp[0]:.3f} m at +{flight.landing_time:.3f} s")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
