"""`flightstack demo`: one complete simulated experiment, start to report.

Plans the throw (``DIR/plan.json``), starts the SITL as its own process
(``python -m sitl``, lockstep by default, on free ports, truth log
``DIR/sitl.mcap``), flies it (``DIR/run.mcap``), stops the SITL with SIGINT,
analyzes (``DIR/report/summary.json`` and PNGs) and prints a short summary.
The SITL is reached only over MAVLink and NatNet, as a real vehicle would be.

Exit 0 when the throw met the success criterion and the vehicle landed; 3
after an abort, 1 when the flight ended but the throw missed the criterion.
With ``--no-analysis`` the throw is not judged: 0 once the vehicle landed.
"""

from __future__ import annotations

import argparse
import datetime as dt
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from flightstack.errors import FlightstackError

SITL_START_TIMEOUT_S = 60.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, metavar="DIR", help="run directory (runs/<time>)")
    parser.add_argument("--seed", type=int, default=1, help="SITL seed (default 1)")
    parser.add_argument(
        "--realtime", action="store_true", help="run on the wall clock instead of lockstep"
    )
    parser.add_argument("--config", help="config directory (default configs/)")
    parser.add_argument(
        "--backend", choices=("pymavlink", "mavsdk"), default="pymavlink", help="MAVLink backend"
    )
    parser.add_argument(
        "--sitl-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="extra argument for the SITL, e.g. --sitl-arg=--inject=link_loss@1:2 or "
        "--sitl-arg=--link-loss=0.02 (repeatable)",
    )
    parser.add_argument("--no-plots", action="store_true", help="summary.json only, no PNGs")
    parser.add_argument(
        "--no-analysis",
        action="store_true",
        help="the logs only (plan.json, run.mcap, sitl.mcap): no report, the throw not "
        "judged (later: flightstack analyze DIR); for batches of runs",
    )
    parser.add_argument("--quiet", action="store_true", help="print only the summary")
    parser.add_argument(
        "--runs",
        type=int,
        default=1,
        metavar="N",
        help="a campaign: N runs with seeds SEED..SEED+N-1 in DIR/seed-NNN, then their "
        "table (DIR/report/runs.md: success rate with its 95 %% interval, release errors, "
        "the pole filter's NIS)",
    )


class SitlProcess:
    """``python -m sitl`` as a child process; learns the NatNet address from its banner."""

    def __init__(self, argv: list[str], log_path: Path) -> None:
        self.log_path = log_path
        self._log = log_path.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl", *argv],
            stdout=self._log,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.natnet: tuple[str, int] | None = None
        self._banner = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self._log.write(line)
            self._log.flush()
            if self.natnet is None and line.startswith("sitl:") and "NatNet" in line:
                addr = line.split("NatNet", 1)[1].split(",", 1)[0].strip()
                host, _, port = addr.rpartition(":")
                if port.isdigit():
                    self.natnet = (host, int(port))
                self._banner.set()
        self._banner.set()

    def wait_ready(self, timeout: float) -> tuple[str, int]:
        if not self._banner.wait(timeout) or self.natnet is None:
            self.stop()
            tail = self.log_path.read_text().strip().splitlines()[-1:] or ["no output"]
            raise FlightstackError(f"the SITL did not start: {tail[0]} (see {self.log_path})")
        return self.natnet

    def stop(self, timeout: float = 15.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._reader.join(timeout=5)
        self._log.close()
        return self.proc.returncode


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def default_out() -> Path:
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S")
    return Path("runs") / stamp


def run(args: argparse.Namespace) -> int:
    if args.runs < 1:
        raise FlightstackError(f"--runs {args.runs}: expected 1 or more")
    out: Path = args.out or default_out()
    out.mkdir(parents=True, exist_ok=True)
    if args.runs > 1:
        return _campaign(args, out)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))
    t_wall = time.monotonic()
    outcome, _plan, fly_s = _fly_once(args, out, args.seed, None)
    sim_s = outcome.t_end
    wall_s = time.monotonic() - t_wall

    summary = None
    if args.no_analysis:
        print(
            f"{sim_s:.1f} s simulated in {fly_s:.2f} s of flight wall time; "
            f"{'landed and disarmed' if outcome.success else 'ABORT: ' + outcome.reason}; "
            f"the throw not judged (--no-analysis: flightstack analyze {out})"
        )
        print(f"run directory: {out}")
    else:
        say("demo: analyzing")
        from flightstack.analysis import analyze_run

        summary = analyze_run(out, plots=not args.no_plots)
        print(format_summary(summary, outcome, out, sim_s, wall_s, fly_s))
    if not outcome.success:
        print(f"flightstack demo: ABORT in {outcome.last_phase}: {outcome.reason}", file=sys.stderr)
        return outcome.exit_code
    if summary is not None and not summary.get("success"):
        reasons = "; ".join(summary.get("success_reasons", [])) or "criterion not met"
        print(f"flightstack demo: throw failed: {reasons}", file=sys.stderr)
        return 1
    return 0


def _fly_once(args: argparse.Namespace, out: Path, seed: int, plan: Any) -> tuple:
    """Start the SITL with ``seed``, plan (unless ``plan`` is given), fly into ``out``:
    (outcome, plan, flight wall seconds including its set-up)."""
    from flightstack.commands.fly import fly, make_link
    from flightstack.config import load_experiment_config
    from planner.config import load_planner_configs
    from planner.plan import save_plan
    from planner.throw import plan_throw

    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))
    cfgs = load_experiment_config(args.config)
    # Our end of the link first, on a free port; the SITL sends to it.
    if args.backend == "pymavlink":
        link = make_link(args.backend, "udpin:127.0.0.1:0", cfgs, 1)
        port = link.local_address[1]
    else:  # MAVSDK binds by itself: ask the OS for a free port, then hand it over
        port = free_udp_port()
        link = make_link(args.backend, f"udpin:127.0.0.1:{port}", cfgs, 1)
    mode = "--realtime" if args.realtime else "--lockstep"
    sitl_argv = [
        "--mavlink", f"udpout:127.0.0.1:{port}", "--natnet", "127.0.0.1:0", mode,
        "--seed", str(seed), "--log", str(out / "sitl.mcap"),
    ]  # fmt: skip
    if args.config:
        sitl_argv += ["--config", str(args.config)]
    sitl_argv += args.sitl_arg
    # The SITL starts up (a new Python process) while the throw is planned here; in
    # lockstep its clock waits for our first message, in real time it hovers held.
    say(f"demo: starting the SITL ({mode[2:]}, seed {seed})")
    sitl = SitlProcess(sitl_argv, out / "sitl.log")
    try:
        if plan is None:
            say(f"demo: planning the throw -> {out / 'plan.json'}")
            pc = load_planner_configs(args.config)
            plan = plan_throw(pc.vehicle, pc.pole, pc.throw)
        save_plan(plan, out / "plan.json")
        # the flight's slowest import (the estimator's filterpy, and scipy.stats with it:
        # ~0.7 s) while the SITL still starts up, not in the flight's set-up
        import flightstack.estimation.estimator  # noqa: F401

        natnet = sitl.wait_ready(SITL_START_TIMEOUT_S)
        fly_args = argparse.Namespace(
            config=args.config,
            connect=link.url,
            natnet=f"{natnet[0]}:{natnet[1]}",
            plan=str(out / "plan.json"),
            log=str(out / "run.mcap"),
            backend=args.backend,
            lockstep=not args.realtime,
            sysid=1,
            quiet=args.quiet,
        )

        from flightstack.experiment import WARNING_PREFIX

        def progress(phase: str, now: float, text: str) -> None:
            line = f"demo: t = {now:6.2f} s  {phase:<9} {text}"
            if text.startswith(WARNING_PREFIX):  # shown even with --quiet
                print(line, file=sys.stderr, flush=True)
            else:
                say(line)

        t_fly = time.monotonic()
        link_owner, link = link, None  # fly() closes it from here on
        outcome = fly(fly_args, progress, link=link_owner, plan=plan)
        fly_s = time.monotonic() - t_fly
    finally:
        if link is not None:  # planning or the SITL's start-up failed
            link.close()
        sitl.stop()
    return outcome, plan, fly_s


def _campaign(args: argparse.Namespace, out: Path) -> int:
    """``--runs N``: N flights, one plan, seeds SEED.., then the table of them all."""
    plan = None
    flown = 0
    for k in range(args.runs):
        seed = args.seed + k
        run_dir = out / f"seed-{seed:03d}"
        run_dir.mkdir(parents=True, exist_ok=True)
        outcome, plan, fly_s = _fly_once(args, run_dir, seed, plan)
        flown += outcome.success
        end = "landed and disarmed" if outcome.success else f"ABORT: {outcome.reason}"
        print(f"run {k + 1} of {args.runs} ({run_dir.name}): {outcome.t_end:.1f} s simulated "
              f"in {fly_s:.1f} s, {end}", flush=True)  # fmt: skip
    if args.no_analysis:
        print(f"{flown} of {args.runs} flights ended landed and disarmed; the throws not "
              f"judged (--no-analysis: flightstack analyze {out})")  # fmt: skip
        return 0 if flown == args.runs else 1
    from flightstack.analysis import analyze_directory
    from flightstack.analysis.report import campaign_stats

    rows = analyze_directory(out, plots=not args.no_plots)
    st = campaign_stats(rows)
    lo, hi = st["success_rate_95ci"]
    print(f"{st['successes']} of {st['runs']} throws succeeded (95 % interval "
          f"{100 * lo:.0f}-{100 * hi:.0f} %); table: {out / 'report' / 'runs.md'}")  # fmt: skip
    print(f"run directory: {out}")
    if st["successes"] < st["runs"]:
        print(f"flightstack demo: {st['runs'] - st['successes']} of {st['runs']} throws did "
              "not succeed (see runs.md)", file=sys.stderr)  # fmt: skip
        return 1
    return 0


def format_summary(
    summary: dict, outcome, out: Path, sim_s: float, wall_s: float, fly_s: float | None = None
) -> str:
    """The few lines a user wants after a demo. The real-time factor is the flight's
    (``outcome.wall_s``: connecting to the end); ``fly_s`` adds its set-up (the first run
    on a machine compiles the estimator there) and the log's close, ``wall_s`` planning
    and the SITL's start-up too."""
    lines = []
    rel = summary.get("release", {})
    if rel.get("available") is False or "delta" not in rel:
        lines.append(f"release: {rel.get('note', 'not seen')}")
    else:
        d, tol = rel["delta"], rel.get("tolerance", {})
        lines.append(
            f"release {rel['after_throw_start_s']:.3f} s after the throw began "
            f"(plan T = {rel['plan_T']:.3f} s)"
        )
        lines.append(
            f"  against the plan: dx {d['x_q']:+.3f} m, dz {d['z_q']:+.3f} m, "
            f"|dv| {d['v']:.3f} m/s, dtheta {d['theta']:+.3f} rad, dalpha {d['alpha']:+.3f} rad, "
            f"dalpha_dot {d['alpha_dot']:+.3f} rad/s"
        )
        if tol:
            lines.append(
                f"  tolerances:       |dx|,|dz| <= {tol['x_q']:g} m, |dv| <= {tol['v']:g} m/s, "
                f"angles <= {tol['theta']:g} rad, rate <= {tol['alpha_dot']:g} rad/s, "
                f"time <= {tol['t_release']:g} s"
            )
    verdict = "SUCCESS" if summary.get("success") else "FAILED"
    flight = "landed and disarmed" if outcome.success else f"ABORT: {outcome.reason}"
    lines.append(f"throw {verdict}; flight: {flight}")
    if (summary.get("prediction") or {}).get("available"):
        from flightstack.analysis.report import prediction_line  # (analysis loads lazily)

        lines.append(
            f"catch point predicted (lead: error): {prediction_line(summary['prediction'])}"
        )
    if (summary.get("nis") or {}).get("consistency"):
        from flightstack.analysis.report import nis_warning

        if (warning := nis_warning(summary)) is not None:
            lines.append(f"warning: {warning}")
    flight_s = getattr(outcome, "wall_s", None)
    if flight_s and fly_s is not None:
        lines.append(
            f"{sim_s:.1f} s simulated: the flight took {flight_s:.2f} s wall, "
            f"{sim_s / flight_s:.1f}x real time (set-up before it {fly_s - flight_s:.2f} s; "
            f"{wall_s:.1f} s in all with planning and the SITL's start-up)"
        )
    else:
        rtf = f", {sim_s / wall_s:.1f}x real time" if wall_s > 0 else ""
        lines.append(f"{sim_s:.1f} s simulated in {wall_s:.1f} s wall{rtf}")
    lines.append(f"run directory: {out}")
    return "\n".join(lines)
