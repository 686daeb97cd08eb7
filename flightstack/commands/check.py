"""``flightstack check``: the link, the vehicle's parameters and the motion capture,
checked on the ground before a flight (nothing armed, nothing commanded).

Exit status 0 when nothing failed (warnings allowed), 1 when a check failed.
"""

from __future__ import annotations

import argparse

from flightstack.commands.fly import add_lab_arguments, parse_host_port
from flightstack.errors import FlightstackError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_lab_arguments(parser)
    parser.add_argument(
        "--plan",
        metavar="PATH",
        help="also judge this plan's throw, from where the vehicle is, against the geofence",
    )
    parser.add_argument(
        "--listen",
        type=float,
        default=2.0,
        metavar="S",
        help="seconds of frames and telemetry to judge (default 2; keep the vehicle still)",
    )
    parser.add_argument(
        "--timeout", type=float, default=5.0, metavar="S", help="connect timeouts (default 5)"
    )


def run(args: argparse.Namespace) -> int:
    from flightstack.checks import WARN, check_all, failed
    from flightstack.config import load_experiment_config
    from flightstack.link import MavlinkLink
    from flightstack.mocap import MocapClient

    cfgs = load_experiment_config(args.config)
    exp = cfgs.experiment
    plan = None
    if args.plan:
        from planner.plan import load_plan

        plan = load_plan(args.plan)
        if abs(plan.L - cfgs.pole.L) > 1e-6:
            raise FlightstackError(
                f"{args.plan}: the plan was made for L = {plan.L:g} m but pole.toml has "
                f"L = {cfgs.pole.L:g} m"
            )
    natnet = parse_host_port(args.natnet or exp.mocap.server, "--natnet")
    link = MavlinkLink(args.connect, cfgs.vehicle, args.sysid, exp.link)
    mocap = None
    try:
        mocap = MocapClient(server=natnet, now=link.now, up_axis=exp.mocap.up_axis)
        checks = check_all(
            cfgs, link, mocap, listen_s=args.listen, timeout_s=args.timeout, plan=plan
        )
    finally:
        if mocap is not None:
            mocap.close()
        link.close()
    for c in checks:
        print(c.line())
    bad = failed(checks)
    warnings = sum(c.status == WARN for c in checks)
    if bad:
        names = ", ".join(c.name for c in bad)
        print(f"check: NOT ready to fly: {len(bad)} failed ({names})")
        return 1
    print(f"check: ready to fly ({warnings} warning{'s' * (warnings != 1)})")
    return 0
