"""The ``flightstack`` command line: one console script, one module per command.

Each command lives in ``flightstack/commands/<name>.py`` with
``add_arguments(parser)`` and ``run(args) -> int``. User errors (bad config,
port in use, no vehicle, malformed file) end with one line on stderr and a
non-zero exit, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# The loops here invert 3x3..12x12 matrices every few ms; OpenBLAS's worker
# threads only add wake-up latency to those (halves the lockstep demo's speed on
# a busy 2-core machine). Must be set before numpy loads; a user's value wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from flightstack.errors import FlightstackError
from planner.errors import PlannerError

COMMANDS = {
    "plan": "plan the throw (problem (65)) and write plan.json",
    "sitl": "run the SITL emulator (PX4-style MAVLink vehicle + NatNet mocap server)",
    "check": "check the vehicle link, its parameters and the motion capture before a flight",
    "fly": "fly a planned throw on a vehicle over MAVLink",
    "demo": "plan, start the SITL, fly, analyze: one complete simulated experiment",
    "analyze": "analyze a run directory or run.mcap: summary, plots, report",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flightstack", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, help_text in COMMANDS.items():
        module = importlib.import_module(f"flightstack.commands.{name}")
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args._module.run(args) or 0)
    except KeyboardInterrupt:
        print("flightstack: interrupted", file=sys.stderr)
        return 130
    except (PlannerError, FlightstackError) as exc:
        print(f"flightstack {args.command}: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # a user error some library raised as its own type
        if _is_user_error(exc):
            print(f"flightstack {args.command}: {exc}", file=sys.stderr)
            return 2
        raise


def _is_user_error(exc: Exception) -> bool:
    """Errors of the other packages that mean 'bad input', not 'bug'."""
    try:
        from sitl.errors import SitlError
    except ImportError:
        return False
    return isinstance(exc, SitlError)


if __name__ == "__main__":
    sys.exit(main())
