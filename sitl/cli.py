"""Command line of the SITL: ``python -m sitl`` and ``flightstack sitl`` share it.

Exits 0 after ``--duration`` sim seconds or Ctrl-C (the log is finished either
way), 2 with a one-line reason on a user error (bad config, port in use).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys

from planner.config import PoleConfig, VehicleConfig, load_spec, resolve_file
from planner.errors import ConfigError
from sitl.config import find_sitl_config, load_sitl_config
from sitl.errors import SitlError
from sitl.injection import parse_inject


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="config directory or sitl.toml / vehicle.toml / pole.toml")
    p.add_argument(
        "--mavlink",
        action="append",
        metavar="URL",
        help="offboard link, udpout:HOST:PORT or udpin:HOST:PORT (default "
        "udpout:127.0.0.1:14540); repeat once per vehicle, else vehicle i uses PORT+i-1",
    )
    p.add_argument(
        "--natnet", metavar="HOST:PORT", help="NatNet command address (default 127.0.0.1:1510)"
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true", help="SITL owns the clock (default)")
    mode.add_argument("--realtime", action="store_true", help="run on the wall clock")
    p.add_argument("--gcs", metavar="URL", help="ground-station link, e.g. udpout:127.0.0.1:14550")
    p.add_argument("--seed", type=int, help="seed of every random process (default: sitl.toml)")
    p.add_argument("--log", metavar="PATH", help="truth log (MCAP), e.g. sitl.mcap")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S sim seconds")
    p.add_argument("--vehicles", type=int, metavar="N", help="vehicles in the world (sysid 1..N)")
    p.add_argument(
        "--start", choices=("hover", "ground"), help="start held in hover or on the ground"
    )
    p.add_argument(
        "--inject",
        action="append",
        default=[],
        metavar="KIND@T[:DUR[:VALUE]]",
        help="fault injection, T in sim s after the first OFFBOARD entry: link_loss, "
        "mocap_silence, pole_push, mocap_offset, thrust_loss, pilot_takeover, kill, gcs_hold",
    )
    f = p.add_argument_group("offboard link faults (both directions, sim time)")
    f.add_argument("--link-loss", type=float, metavar="P", help="datagram loss probability")
    f.add_argument("--link-delay", type=float, metavar="S", help="mean one-way delay")
    f.add_argument("--link-jitter", type=float, metavar="S", help="delay standard deviation")
    f.add_argument("--link-duplicate", type=float, metavar="P", help="duplication probability")
    f.add_argument("--link-corrupt", type=float, metavar="P", help="byte corruption probability")
    p.add_argument("--signing-key", metavar="HEX", help="MAVLink 2 signing secret (64 hex digits)")
    p.add_argument("-v", "--verbose", action="store_true", help="log every event to stderr")


def overrides_from_args(args: argparse.Namespace) -> dict:
    """The sitl.toml overrides the flags ask for."""
    o: dict = {}
    if args.lockstep or args.realtime:
        o.setdefault("clock", {})["mode"] = "realtime" if args.realtime else "lockstep"
    if args.seed is not None:
        o["seed"] = args.seed
    if args.vehicles is not None:
        o["vehicles"] = args.vehicles
    if args.start is not None:
        o.setdefault("physics", {})["start"] = args.start
    if args.natnet:
        host, _, port = args.natnet.rpartition(":")
        try:
            o["mocap"] = {"address": host or "127.0.0.1", "port": int(port)}
        except ValueError:
            raise ConfigError(f"--natnet {args.natnet!r}: expected HOST:PORT") from None
    if args.signing_key is not None:
        o.setdefault("mavlink", {})["signing_key"] = args.signing_key
    faults = {
        "loss": args.link_loss,
        "delay_s": args.link_delay,
        "jitter_s": args.link_jitter,
        "duplicate": args.link_duplicate,
        "corrupt": args.link_corrupt,
    }
    faults = {k: v for k, v in faults.items() if v is not None}
    if faults:
        o["links"] = {"offboard": {"up": dict(faults), "down": dict(faults)}}
    return o


def run(args: argparse.Namespace) -> int:
    from sitl.server import SitlServer

    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration {args.duration} must be > 0")
    cfg = load_sitl_config(
        find_sitl_config(args.config),
        overrides_from_args(args),
        inject=[parse_inject(s) for s in args.inject],
    )
    vehicle = load_spec(VehicleConfig, resolve_file(args.config, "vehicle.toml"))
    pole = load_spec(PoleConfig, resolve_file(args.config, "pole.toml"))
    server = SitlServer(
        cfg,
        vehicle,
        pole,
        mavlink_urls=args.mavlink,
        gcs_url=args.gcs,
        log_path=args.log,
        duration=args.duration,
        run_meta={"argv": sys.argv},
    )
    hosts = ", ".join(f"{v.sysid}: {v.endpoints[0].url}" for v in server.vehicles)
    print(
        f"sitl: {cfg.clock.mode}, {cfg.vehicles} vehicle(s) [{hosts}], NatNet "
        f"{server.natnet_address[0]}:{server.natnet_address[1]}, seed {cfg.seed}",
        file=sys.stderr,
        flush=True,
    )
    previous = signal.getsignal(signal.SIGINT)
    stopper = lambda *_: server.stop()  # noqa: E731
    signal.signal(signal.SIGINT, stopper)
    signal.signal(signal.SIGTERM, stopper)
    try:
        server.run()
    finally:
        signal.signal(signal.SIGINT, previous)
    s = server.summary()
    brief = {
        "t": round(s["t"], 3),
        "ticks": s["ticks"],
        "lockstep_timeouts": s["lockstep_timeouts"],
        "poll_pauses": s["poll_pauses"],
    }
    print(f"sitl: stopped {json.dumps(brief)}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sitl", description="SITL emulator: PX4-style MAVLink vehicle + NatNet"
    )
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except (ConfigError, SitlError) as exc:
        print(f"sitl: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
