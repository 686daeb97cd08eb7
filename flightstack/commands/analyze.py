"""`flightstack analyze RUN_DIR|run.mcap [--truth sitl.mcap] [--out DIR]`.

Writes ``summary.json``, the PNG plots and ``report.md`` (default
``RUN_DIR/report``). A directory of run directories gets a report per run and
a table of all runs (``runs.md``). Exit 0 when the analysis ran (whatever the
throw's outcome); ``--require-success`` exits 1 if a throw failed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from flightstack.errors import FlightstackError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "target",
        type=Path,
        metavar="RUN_DIR|run.mcap",
        help="a run directory, a run.mcap, or a directory of run directories",
    )
    parser.add_argument("--truth", type=Path, help="SITL truth log (default: RUN_DIR/sitl.mcap)")
    parser.add_argument("--plan", type=Path, help="plan file (default: RUN_DIR/plan.json)")
    parser.add_argument("--out", type=Path, help="output directory (default: RUN_DIR/report)")
    parser.add_argument("--no-plots", action="store_true", help="summary and report only, no PNGs")
    parser.add_argument(
        "--require-success",
        action="store_true",
        help="exit 1 unless every throw met the success criterion",
    )


def run(args: argparse.Namespace) -> int:
    from flightstack.analysis import analyze_directory, analyze_run
    from flightstack.analysis.report import (
        RUN_LOG,
        lag_warning,
        nis_warning,
        prediction_line,
        vehicle_fit_line,
    )

    target: Path = args.target
    if not target.exists():
        raise FlightstackError(f"{target}: no such file or directory")
    if target.is_dir() and not (target / RUN_LOG).is_file():
        if args.truth or args.plan:
            raise FlightstackError("--truth/--plan apply to one run, not a directory of runs")
        print(f"analyzing the runs in {target} ...", flush=True)
        rows = analyze_directory(target, out=args.out, plots=not args.no_plots)
        ok = sum(1 for r in rows if r["success"])
        out = args.out or target / "report"
        print(f"{ok} of {len(rows)} throws succeeded; table: {out / 'runs.md'}")
        return 1 if args.require_success and ok < len(rows) else 0
    print(f"analyzing {target} ...", flush=True)
    summary = analyze_run(
        target, truth=args.truth, plan=args.plan, out=args.out, plots=not args.no_plots
    )
    out = args.out or (target if target.is_dir() else target.parent) / "report"
    rel = summary["release"]
    if rel.get("available") is False:
        print(f"release: {rel['note']}")
    else:
        d = rel["delta"]
        print(
            f"release {rel['after_throw_start_s']:.3f} s after throw start "
            f"(plan {rel['plan_T']:.3f} s): dx {d['x_q']:+.3f} m, dz {d['z_q']:+.3f} m, "
            f"|dv| {d['v']:.3f} m/s, dtheta {d['theta']:+.3f}, dalpha {d['alpha']:+.3f} rad, "
            f"dalpha_dot {d['alpha_dot']:+.3f} rad/s"
        )
    verdict = (
        "SUCCESS" if summary["success"] else "FAILED: " + "; ".join(summary["success_reasons"])
    )
    print(f"throw {verdict}")
    if summary["prediction"].get("available"):
        print(f"catch point predicted (lead: error): {prediction_line(summary['prediction'])}")
    fit = vehicle_fit_line(summary)
    if fit is not None:
        print(fit)
    for warning in (lag_warning(summary), nis_warning(summary)):
        if warning is not None:
            print(f"warning: {warning}")
    print(f"report: {out / 'report.md'}")
    return 1 if args.require_success and not summary["success"] else 0
