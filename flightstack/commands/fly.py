"""`flightstack fly`: fly a planned throw on a vehicle over MAVLink, closed loop.

Connects to the vehicle (``--connect``) and the NatNet server (``--natnet``),
runs the experiment state machine of :mod:`flightstack.experiment` and logs the
run to ``--log``. ``--lockstep`` takes the loop's time from the SITL's tick
markers; otherwise a drift-free monotonic clock at ``[link] setpoint_rate_hz``
paces it — the same loop either way. Exit 0 when the throw was flown and the
vehicle landed; 3 with a one-line reason after an abort; 2 for a user error.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from flightstack.errors import FlightstackError

log = logging.getLogger(__name__)


def add_lab_arguments(parser: argparse.ArgumentParser) -> None:
    """--config, --connect, --natnet, --sysid: the vehicle and the mocap (fly, check)."""
    parser.add_argument("--config", help="config directory or experiment.toml (default configs/)")
    parser.add_argument(
        "--connect",
        default="udpin:127.0.0.1:14540",
        metavar="URL",
        help="vehicle link: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial "
        "device (default udpin:127.0.0.1:14540)",
    )
    parser.add_argument(
        "--natnet", metavar="HOST:PORT", help="NatNet server (default [mocap] server)"
    )
    parser.add_argument("--sysid", type=int, default=1, help="vehicle system id (default 1)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_lab_arguments(parser)
    parser.add_argument(
        "--plan", metavar="PATH", help="plan file (default: plan the throw from the configs now)"
    )
    parser.add_argument("--log", default="run.mcap", metavar="PATH", help="run log (MCAP)")
    parser.add_argument(
        "--backend", choices=("pymavlink", "mavsdk"), default="pymavlink", help="MAVLink backend"
    )
    parser.add_argument(
        "--lockstep", action="store_true", help="time from the SITL's tick markers (SITL only)"
    )
    parser.add_argument("--quiet", action="store_true", help="print only the result")


def parse_host_port(text: str, what: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise FlightstackError(f"{what} {text!r}: expected HOST:PORT")
    return host or "127.0.0.1", int(port)


def make_link(backend: str, url: str, cfgs, sysid: int):
    """The MAVLink link of ``backend`` (both have the same interface)."""
    if backend == "mavsdk":
        from flightstack.link_mavsdk import MavsdkLink

        return MavsdkLink(url, cfgs.vehicle, sysid, cfgs.experiment.link)
    from flightstack.link import MavlinkLink

    return MavlinkLink(url, cfgs.vehicle, sysid, cfgs.experiment.link)


def load_or_plan(path: str | None, config: str | None, quiet: bool = False):
    """The plan of ``path``, or a fresh one from the configs."""
    if path is not None:
        from planner.plan import load_plan

        return load_plan(path)
    from planner.config import load_planner_configs
    from planner.throw import plan_throw

    c = load_planner_configs(config)
    if not quiet:
        print("fly: no --plan given, planning the throw from the configs", file=sys.stderr)
    return plan_throw(c.vehicle, c.pole, c.throw)


def fly(args: argparse.Namespace, progress=None, link=None, plan=None):
    """Set everything up, run the experiment, tear down; returns the Outcome.

    ``link`` / ``plan``: already made ones (the demo binds its link first, so
    the SITL can be pointed at its port); they are closed here too.
    """
    from flightstack.clock import LockstepClock, RealTimeClock
    from flightstack.config import load_experiment_config
    from flightstack.estimation.estimator import PoleVehicleEstimator
    from flightstack.experiment import Experiment
    from flightstack.mocap import MocapClient
    from planner.config import to_dict
    from runlog import RunLogger

    cfgs = load_experiment_config(args.config)
    exp = cfgs.experiment
    # The control loop shares the GIL with the log writer thread: hand it back
    # within 0.5 ms instead of the default 5 ms (real-time tick jitter).
    sys.setswitchinterval(5e-4)
    if plan is None:
        plan = load_or_plan(args.plan, args.config, getattr(args, "quiet", False))
    natnet = parse_host_port(args.natnet or exp.mocap.server, "--natnet")
    if link is None:
        link = make_link(args.backend, args.connect, cfgs, args.sysid)
    logger = None
    mocap = None
    try:
        if args.lockstep:
            clock = LockstepClock(link)
        else:
            rate = exp.link.setpoint_rate_hz
            # busy_wait: the clock's final spin covers the whole period (never sleeps)
            clock = (
                RealTimeClock(rate, spin_s=2.0 / rate)
                if exp.timing.polls()
                else RealTimeClock(rate)
            )
        mocap = MocapClient(
            server=natnet, now=link.now, up_axis=exp.mocap.up_axis, lockstep=args.lockstep
        )
        if exp.estimator.jit and not getattr(args, "quiet", False) and _first_compile():
            print(
                "fly: first run on this machine: compiling the estimator (about 15-30 s, "
                "cached afterwards)",
                file=sys.stderr,
                flush=True,
            )
        estimator = PoleVehicleEstimator(cfgs.vehicle, cfgs.pole, exp.estimator)
        run_meta = {
            "command": "fly",
            "config": {
                "experiment": to_dict(exp),
                "vehicle": to_dict(cfgs.vehicle),
                "pole": to_dict(cfgs.pole),
                "experiment_file": str(cfgs.path) if cfgs.path else None,
            },
            "connect": args.connect,
            "natnet": f"{natnet[0]}:{natnet[1]}",
            "backend": args.backend,
            "lockstep": bool(args.lockstep),
            "plan": {"T": plan.T, "L": plan.L, "s_T": plan.final_state().tolist(),
                     "path": args.plan},
        }  # fmt: skip
        logger = RunLogger(
            args.log, clock="sim" if args.lockstep else "unix", run=run_meta, writer=exp.log.writer
        )
        logger.add_metadata("plan", plan.to_json())
        unix_offset = None if args.lockstep else time.time() - time.monotonic()
        experiment = Experiment(
            cfgs, plan, link, clock, mocap, estimator, logger, progress, unix_offset=unix_offset
        )
        outcome = experiment.run()
        stats = getattr(link, "stats", None)
        if stats is not None and hasattr(stats, "to_dict"):
            logger.add_metadata("link_stats", stats.to_dict())
        logger.add_metadata("mocap_stats", dict(mocap.stats))
        if not args.lockstep:
            logger.add_metadata(
                "clock",
                {
                    "jitter": clock.jitter_stats(),
                    "stalls": experiment.stalls,
                    "late_frame_waits": experiment.late_frame_waits,
                    "late_frames_caught": experiment.late_frames_caught,
                    "schedule_shift_ms": clock.shifted_s * 1000.0,
                    # the phase lock's lag at the end ([mocap] phase_lag_adapt: the frames'
                    # arrival jitter, else phase_lag_s)
                    "phase_lag_ms": (
                        experiment.phase_lock.lag_s * 1000.0 if experiment.phase_lock else None
                    ),
                },
            )
        outcome.clock = clock
        return outcome
    finally:
        if mocap is not None:
            mocap.close()
        link.close()
        if logger is not None:
            logger.close()


def _first_compile() -> bool:
    """No compiled estimator step in the cache yet (a fresh machine; the SITL's steps,
    compiled first by ``demo``, do not count)."""
    from flightstack.estimation.pole_ekf import _cache_dir

    try:
        return not any(_cache_dir().glob("frame_attached-*.so"))
    except OSError:
        return False


def _progress_printer(quiet: bool):
    from flightstack.experiment import WARNING_PREFIX

    def show(phase: str, now: float, text: str) -> None:
        if not quiet or text.startswith(WARNING_PREFIX):  # warnings even with --quiet
            print(f"fly: t = {now:7.2f} s  {phase:<9} {text}", file=sys.stderr, flush=True)

    return show


def run(args: argparse.Namespace) -> int:
    if args.log:
        Path(args.log).parent.mkdir(parents=True, exist_ok=True)
    out = fly(args, _progress_printer(args.quiet))
    p99 = out.compute_p99()
    timing = f", loop compute p99 {p99:.2f} ms" if p99 is not None else ""
    if out.success:
        print(f"fly: success: {out.reason} ({out.ticks} ticks{timing}); log {args.log}")
        return 0
    landed = "landed" if out.landed else "landing not confirmed"
    print(f"flightstack fly: ABORT in {out.last_phase}: {out.reason} ({landed})", file=sys.stderr)
    return out.exit_code
