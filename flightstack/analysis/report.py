"""Analyze a run (or a directory of runs): summary.json, plots, report.md.

A run directory is DESIGN.md's ``DIR/plan.json DIR/run.mcap DIR/sitl.mcap``; the
report goes to ``DIR/report/`` by default. A directory without ``run.mcap`` whose
sub-directories are runs gets one report per run and a table of all of them
(``runs.md``, ``runs.json``).
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path
from typing import Any

from flightstack.analysis.load import RunData, load_run
from flightstack.analysis.summary import build_analysis, build_summary
from flightstack.analysis.throw import STATE_NAMES, ThrowCriteria
from flightstack.errors import FlightstackError
from runlog import decode_metadata

_log = logging.getLogger(__name__)

RUN_LOG = "run.mcap"
TRUTH_LOG = "sitl.mcap"
PLAN_FILE = "plan.json"


def load_plan_file(path: Path) -> Any:
    """The plan via the planner's validating loader (errors name file and field)."""
    from planner.errors import PlannerError
    from planner.plan import load_plan

    try:
        return load_plan(path)
    except PlannerError as exc:
        raise FlightstackError(str(exc)) from exc


def plan_from_log(run: RunData) -> Any:
    """The plan the flight stack recorded in run.mcap (metadata `plan`), if any."""
    record = run.metadata.get("plan")
    if record is None:
        return None
    from planner.errors import PlannerError
    from planner.plan import plan_from_json

    try:
        return plan_from_json(decode_metadata(record), f"{run.path} metadata 'plan'")
    except PlannerError as exc:
        _log.warning("%s", exc)
        return None


def _json_safe(obj: Any) -> Any:
    """summary.json is strict JSON: NaN/inf become null, numpy becomes plain."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if hasattr(obj, "tolist"):
        return _json_safe(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def resolve_inputs(
    target: Path, truth: Path | None = None, plan: Path | None = None
) -> tuple[Path, Path | None, Path | None, Path]:
    """(run.mcap, sitl.mcap or None, plan.json or None, run directory)."""
    if target.is_dir():
        run_dir, run_path = target, target / RUN_LOG
    else:
        run_dir, run_path = target.parent, target
    if not run_path.is_file():
        raise FlightstackError(f"{run_path}: no such run log")
    if truth is None and (run_dir / TRUTH_LOG).is_file():
        truth = run_dir / TRUTH_LOG
    if truth is not None and not truth.is_file():
        raise FlightstackError(f"{truth}: no such truth log")
    if plan is None and (run_dir / PLAN_FILE).is_file():
        plan = run_dir / PLAN_FILE
    if plan is not None and not plan.is_file():
        raise FlightstackError(f"{plan}: no such plan file")
    return run_path, truth, plan, run_dir


def analyze_run(
    target: str | os.PathLike[str],
    truth: str | os.PathLike[str] | None = None,
    plan: str | os.PathLike[str] | None = None,
    out: str | os.PathLike[str] | None = None,
    criteria: ThrowCriteria | None = None,
    plots: bool = True,
) -> dict[str, Any]:
    """Analyze one run; writes summary.json, the plots and report.md into ``out``.

    ``plots=False`` skips the PNGs (the summary alone, e.g. for campaigns).
    """
    run_path, truth_path, plan_path, run_dir = resolve_inputs(
        Path(target),
        Path(truth) if truth is not None else None,
        Path(plan) if plan is not None else None,
    )
    out_dir = Path(out) if out is not None else run_dir / "report"
    run = load_run(run_path)
    truth_data = load_run(truth_path) if truth_path is not None else None
    plan_obj = load_plan_file(plan_path) if plan_path is not None else plan_from_log(run)
    analysis = build_analysis(run, truth_data, plan_obj, plan_path, criteria)
    summary = build_summary(analysis)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary["plots"] = {}
    if plots:  # matplotlib is imported only when plots are drawn
        from flightstack.analysis.plots import make_plots

        summary["plots"] = make_plots(analysis, out_dir)
    summary = _json_safe(summary)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    (out_dir / "report.md").write_text(render_report(summary))
    return summary


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "**no**"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def _section(title: str, data: Any) -> list[str]:
    """A collapsible section with the summary's JSON of one topic area."""
    if isinstance(data, dict) and data.get("available") is False:
        return [f"### {title}", "", f"_{data.get('note', 'not in log')}_", ""]
    text = json.dumps(data, indent=1)
    if len(text) > 6000:
        text = text[:6000] + "\n... (see summary.json)"
    return [
        f"### {title}",
        "",
        "<details><summary>details</summary>",
        "",
        "```json",
        text,
        "```",
        "",
        "</details>",
        "",
    ]


def _get(d: Any, *path: str) -> Any:
    for key in path:
        if not isinstance(d, dict) or key not in d:
            return None
        d = d[key]
    return d


def _verdict(s: dict[str, Any]) -> str:
    if s["success"]:
        return "**Throw succeeded** (criterion of issue 4, from SITL truth)."
    if s["logs"]["truth"].get("available") is False:
        est = s.get("release_estimated", {})
        own = (
            f" On the flight stack's own estimates the criterion is "
            f"{'met' if est['success'] else 'not met'}."
            if est.get("available")
            else ""
        )
        return f"**Throw not judged: no SITL truth log** (success is false).{own}"
    return "**Throw FAILED** (criterion of issue 4, from SITL truth)."


def vehicle_fit_line(s: dict[str, Any]) -> str | None:
    """One line on the vehicle as flown: fitted rate lag and thrust scale (None if neither)."""
    lag = _get(s, "vehicle", "rate_lag") or {}
    k = _get(s, "vehicle", "thrust_scale") or {}
    parts = []
    if lag.get("available"):
        conf = lag.get("configured_tau_s")
        vs = f" (vehicle.toml rate_tau {conf * 1e3:.0f} ms)" if conf else ""
        parts.append(
            f"rate lag {lag['tau_s'] * 1e3:.1f} ms{vs} after {lag['delay_s'] * 1e3:.0f} ms"
        )
    if k.get("available"):
        parts.append(f"thrust scale k {k['k_median']:.3f} (real / configured thrust curve)")
    return "vehicle as flown: " + ", ".join(parts) if parts else None


def lag_warning(s: dict[str, Any]) -> str | None:
    """When the fitted rate lag is far from the configured one (the throw is sensitive)."""
    lag = _get(s, "vehicle", "rate_lag") or {}
    conf = lag.get("configured_tau_s")
    if not lag.get("available") or not conf or lag["rmse_rad_s"] > 0.5 * lag["rate_rms_rad_s"]:
        return None
    if abs(math.log(lag["tau_s"] / conf)) < math.log(1.25):
        return None
    return (
        f"the vehicle's rate lag ({lag['tau_s'] * 1e3:.1f} ms) is not vehicle.toml's rate_tau "
        f"({conf * 1e3:.0f} ms): set it there and plan again; the plan, the controllers and "
        "the estimator model it"
    )


def nis_warning(s: dict[str, Any]) -> str | None:
    """When a pole filter mode's NIS says its noise model is off (``summary`` "nis"
    "consistency"): what to change."""
    judged = (s.get("nis") or {}).get("consistency") or {}
    off = {m: c for m, c in judged.items() if c["verdict"] != "consistent"}
    if not off:
        return None
    parts = []
    for mode, c in off.items():
        times = f"{c['ratio']:.1f}x" if c["ratio"] >= 1 else f"{1 / c['ratio']:.1f}x below"
        parts.append(f"{mode} {c['mean_accepted']:.1f}, {times} the expected {s['nis']['dof']}")
    if any(c["verdict"] == "high" for c in off.values()):
        advice = (
            "the filter expects less noise than it gets: set [estimator] noise_pos / "
            "noise_ang to the mocap's (its calibration report), or its model misses motion"
        )
    else:
        advice = (
            "the filter expects more noise than it gets: [estimator] noise_pos / noise_ang "
            "above the mocap's cost accuracy and slow the release detection"
        )
    return f"the pole filter's NIS ({'; '.join(parts)}): {advice}"


def key_facts(s: dict[str, Any]) -> list[tuple[str, str]]:
    """The one-glance table: each row says "not in log" when its source is missing."""
    nil = "not in log"
    rows = []
    rel = s["release"]
    rows.append(
        (
            "release vs plan T",
            nil if rel.get("available") is False else f"{rel['delta']['t_release'] * 1e3:+.0f} ms",
        )
    )
    est_rel = s.get("release_estimated", {})
    if est_rel.get("available"):
        lag = ""
        if rel.get("available") is not False:
            lag = f", {1e3 * (est_rel['t_release'] - rel['t_release']):+.0f} ms after the truth's"
        rows.append(
            (
                "release seen by the estimator",
                f"{est_rel['after_throw_start_s']:.3f} s after throw start{lag}; criterion on "
                f"estimates: {'met' if est_rel['success'] else 'not met'}",
            )
        )
    thr = _get(s, "tracking", "throw_vs_plan")
    if isinstance(thr, dict) and "x_q" in thr:
        rows.append(
            (
                "throw tracking RMS (x, z, θ, α)",
                f"{thr['x_q']['rms'] * 100:.1f} cm, {thr['z_q']['rms'] * 100:.1f} cm, "
                f"{thr['theta']['rms']:.3f} rad, {thr['alpha']['rms']:.3f} rad",
            )
        )
    else:
        thr = _get(s, "tracking", "throw_vs_plan_estimated")
        if isinstance(thr, dict) and "x_q" in thr:
            rows.append(
                (
                    "throw tracking RMS, controller's estimate (x, z, θ, α)",
                    f"{thr['x_q']['rms'] * 100:.1f} cm, {thr['z_q']['rms'] * 100:.1f} cm, "
                    f"{thr['theta']['rms']:.3f} rad, {thr['alpha']['rms']:.3f} rad",
                )
            )
        else:
            rows.append(("throw tracking RMS", nil))
    est = s["estimator"]
    att = _get(est, "attached", "p_error", "rms")
    free = _get(est, "free", "p_error", "rms")
    rows.append(
        (
            "pole estimate RMS position error (attached / free)",
            nil if est.get("available") is False else f"{_mm(att)} / {_mm(free)}",
        )
    )
    rows.append(("catch point predicted (lead: error)", prediction_line(s.get("prediction"))))
    nis = s["nis"]
    rows.append(
        (
            "pole NIS mean / rejected",
            nil
            if nis.get("available") is False
            else f"{_nis_means(nis)} (expected {nis['dof']}) / "
            f"{100 * (nis.get('rejected_fraction') or 0):.1f} % rejected"
            + (f"; **{w}**" if (w := nis_warning(s)) else ""),
        )
    )
    if (veh := nis.get("vehicle")) is not None:
        v = veh["nis"]
        rows.append(
            (
                "vehicle NIS p50 / p99 / frames rejected",
                f"{v['p50']:.2f} / {v['p99']:.2f} (expected 3) / {veh['frames_rejected']}"
                if v.get("n")
                else f"- / - / {veh['frames_rejected']}",
            )
        )
    sp = s["setpoints"]
    rows.append(
        (
            "setpoint rate / jitter p99",
            nil
            if sp.get("available") is False
            else f"{_fmt(sp['rate_hz'])} Hz / {sp['jitter_ms'].get('p99', 0):.3f} ms "
            f"({sp['clock']} clock)"
            + (
                f"; as sent {sp['sent_jitter_ms']['p99']:.3f} ms"
                if sp.get("sent_jitter_ms", {}).get("n")
                else ""
            ),
        )
    )
    tm = s.get("timing", {})
    rows.append(
        (
            "loop compute p99",
            nil if tm.get("available") is False else f"{_fmt(_get(tm, 'compute_ms', 'p99'))} ms",
        )
    )
    loss = _get(s, "mavlink", "packet_loss")
    rows.append(
        (
            "MAVLink packet loss",
            nil
            if loss is None
            else f"{loss['lost']} of {loss['lost'] + loss['received']} "
            f"({100 * (loss['loss_fraction'] or 0):.2f} %, {loss['source']})",
        )
    )
    bodies = _get(s, "mocap", "bodies") or {}
    rows.append(
        (
            "mocap frames dropped",
            ", ".join(
                f"{k}: {v.get('dropped_frames', '?')} of {v['received']}" for k, v in bodies.items()
            )
            or nil,
        )
    )
    steps = {k: v["capture_steps"] for k, v in bodies.items() if v.get("capture_steps")}
    if steps:
        rows.append(
            (
                "mocap capture-time steps (> 0.5 ms)",
                ", ".join(
                    f"{k}: {v['count']}"
                    + (
                        f" (largest {v['largest_ms']:+.1f} ms at frame {v['largest_at_frame']})"
                        if v["count"]
                        else ""
                    )
                    for k, v in steps.items()
                ),
            )
        )
    rows.append(("aborts / failsafes / errors", str(len(s["aborts"]))))
    outcome = s.get("outcome", {})
    if outcome.get("available") is not False:
        rows.append(("flight stack outcome", f"{outcome.get('outcome')}: {outcome.get('reason')}"))
    fit = vehicle_fit_line(s)
    if fit is not None:
        warning = lag_warning(s)
        rows.append(
            ("vehicle as flown", fit.split(": ", 1)[1] + (f"; **{warning}**" if warning else ""))
        )
    return rows


def prediction_line(sec: dict[str, Any] | None) -> str:
    """How early the catch point was known: the errors at a few leads, the plan's."""
    if not sec:
        return "not in log"
    if not sec.get("available"):
        return sec.get("note", "not available")
    parts = [
        f"{k} s: {100 * v['position_error_m']:.1f} cm, {v['time_error_ms']:+.0f} ms"
        for k, v in (sec.get("at_lead") or {}).items()
        if v is not None
    ]
    plan = sec.get("plan")
    if plan is not None:
        parts.append(f"plan: {100 * plan['position_error_m']:.1f} cm")
    within = (sec.get("within") or {}).get("0.02")
    if within is not None:
        parts.append(f"within 2 cm from {within:.2f} s ahead")
    tilt = (sec.get("crossing") or {}).get("tilt_deg")
    if tilt is not None:
        limit = sec["crossing"]["cup_tilt_limit_deg"]
        parts.append(f"it comes in {tilt:.0f} deg from vertical (a cup takes {limit:.0f})")
    return "; ".join(parts) + f" ({sec['reference']})"


def _nis_means(nis: dict[str, Any]) -> str:
    by_mode = nis.get("mean_by_mode")
    if by_mode:
        return ", ".join(f"{m} {_fmt(v)}" for m, v in by_mode.items())
    return _fmt(nis.get("mean"))


def _mm(x: Any) -> str:
    return "–" if x is None else f"{x * 1e3:.1f} mm"


def render_report(s: dict[str, Any]) -> str:
    """The Markdown report page: verdict, release table, plots, sections, events."""
    logs = s["logs"]
    lines = [
        f"# Run report: {Path(logs['run']['path']).parent.name or logs['run']['path']}",
        "",
        f"{_verdict(s)} Summary: [summary.json](summary.json).",
        "",
    ]
    if s["success_reasons"]:
        lines += ["Reasons: " + "; ".join(s["success_reasons"]), ""]
    run = logs["run"]
    lines += [
        f"- run log: `{run['path']}` ({'complete' if run['complete'] else 'UNFINISHED'}, "
        f"clock {run['clock']}, seed {run['seed']}, version {run['version']}, "
        f"commit {run['git_commit']})",
    ]
    truth = logs["truth"]
    if truth.get("available") is False:
        lines.append(f"- truth log: {truth['note']}")
    else:
        lines.append(
            f"- truth log: `{truth['path']}` ({'complete' if truth['complete'] else 'UNFINISHED'}"
            f", clock alignment: {logs['truth_clock_alignment']})"
        )
    lines += [f"- plan: `{logs['plan']}`" if logs["plan"] else "- plan: not found", ""]
    lines += ["| at a glance | |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in key_facts(s)]
    lines.append("")
    rel = s["release"]
    lines += ["## Release against the plan", ""]
    if rel.get("available") is False:
        lines += [f"_{rel['note']}_", ""]
    else:
        lines += [
            f"Released {_fmt(rel['after_throw_start_s'])} s after the throw began "
            f"(plan T = {_fmt(rel['plan_T'])} s).",
            "",
            "| quantity | flown | plan | Δ | tolerance | ok |",
            "|---|---|---|---|---|---|",
            f"| t_release [s] | {_fmt(rel['after_throw_start_s'])} | {_fmt(rel['plan_T'])} | "
            f"{_fmt(rel['delta']['t_release'])} | {_fmt(rel['tolerance']['t_release'])} | "
            f"{_fmt(rel['within']['t_release'])} |",
        ]
        for n in STATE_NAMES:
            check = "v" if n in ("vx_q", "vz_q") else n
            lines.append(
                f"| {n} | {_fmt(rel['flown'][n])} | {_fmt(rel['plan'][n])} | "
                f"{_fmt(rel['delta'][n])} | {_fmt(rel['tolerance'][check])} | "
                f"{_fmt(rel['within'][check])} |"
            )
        lines += [
            f"| \\|Δv\\| [m/s] | | | {_fmt(rel['delta']['v'])} | "
            f"{_fmt(rel['tolerance']['v'])} | {_fmt(rel['within']['v'])} |",
            "",
        ]
    lines += ["## Plots", ""]
    if not s.get("plots"):
        lines += ["_not drawn (plots=False / --no-plots)_", ""]
    for name, info in s.get("plots", {}).items():
        note = "" if info["status"] == "ok" else f" — _{info['status']}_"
        lines += [f"### {info['title']}{note}", "", f"![{info['title']}]({name})", ""]
    lines += ["## Details", ""]
    for key, title in (
        ("release_estimated", "Release from the flight stack's estimates"),
        ("outcome", "Experiment outcome (flight stack)"),
        ("tracking", "Tracking per phase"),
        ("estimator", "Estimator against truth"),
        ("prediction", "Catch-point prediction (the pole's lower tip at the catch height)"),
        ("nis", "NIS"),
        ("setpoints", "Setpoint rate and jitter"),
        ("timing", "Loop timing"),
        ("mavlink", "MAVLink link"),
        ("mocap", "Motion capture"),
        ("runlog", "Logger"),
        ("vehicle", "The vehicle as flown (fitted rate lag, thrust scale)"),
    ):
        lines += _section(title, s[key])
    lines += ["## Aborts and failsafes", ""]
    lines += [
        f"- {_fmt(e['t'], 6)} s [{e['source']}/{e['name']}] {e['message']}" for e in s["aborts"]
    ] or ["none"]
    # The timeline: phases, release, modes, warnings and errors; the rest collapsed.
    key = [
        e
        for e in s["events"]
        if e["source"] == "sitl" or e["level"] >= WARNING_LEVEL or _is_milestone(e)
    ]
    lines += ["", "## Timeline", ""]
    lines += _event_table(_collapse_repeats(key)) if key else ["no events"]
    lines += ["", f"<details><summary>all {len(s['events'])} events</summary>", ""]
    lines += _event_table(s["events"])
    lines += ["", "</details>"]
    return "\n".join(lines) + "\n"


WARNING_LEVEL = 3  # foxglove.LogLevel.WARNING
MILESTONES = ("phase", "release", "mode", "arm", "disarm", "inject", "land", "ground")


def _is_milestone(e: dict[str, Any]) -> bool:
    return e["message"].lower().startswith(MILESTONES)


def _collapse_repeats(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per run of identical messages from one source: "... (x12 until 11.9 s)"."""
    out: list[dict[str, Any]] = []
    count = 0
    for e in events:
        prev = out[-1] if out else None
        same = prev is not None and (prev["source"], prev["name"], prev["base"]) == (
            e["source"],
            e["name"],
            e["message"],
        )
        if same:
            count += 1
            prev["message"] = f"{prev['base']} (x{count} until {e['t']:.2f} s)"
            continue
        count = 1
        out.append({**e, "base": e["message"]})
    return out


def _event_table(events: list[dict[str, Any]]) -> list[str]:
    lines = ["| t [s] | since throw [s] | source | level | message |", "|---|---|---|---|---|"]
    for e in events:
        lines.append(
            f"| {_fmt(e['t'], 6)} | {_fmt(e['t_since_throw'], 4)} | {e['source']}/{e['name']} | "
            f"{e['level']} | {e['message'].replace('|', '/')} |"
        )
    return lines


def find_runs(directory: Path) -> list[Path]:
    """Run directories (holding run.mcap) directly below ``directory``, sorted."""
    return sorted(p for p in directory.iterdir() if p.is_dir() and (p / RUN_LOG).is_file())


def _capture_step_counts(summary: dict[str, Any]) -> list[int]:
    bodies = _get(summary, "mocap", "bodies") or {}
    return [v["capture_steps"]["count"] for v in bodies.values() if v.get("capture_steps")]


def run_row(name: str, summary: dict[str, Any]) -> dict[str, Any]:
    rel = summary["release"]
    delta = rel.get("delta", {}) if rel.get("available", True) else {}
    return {
        "run": name,
        "success": summary["success"],
        "release_dt_s": delta.get("t_release"),
        "dx_m": delta.get("x_q"),
        "dz_m": delta.get("z_q"),
        "dv_mps": delta.get("v"),
        "dtheta_rad": delta.get("theta"),
        "dalpha_rad": delta.get("alpha"),
        "dalpha_dot_radps": delta.get("alpha_dot"),
        "catch_0.2s_m": _get(summary, "prediction", "at_lead", "0.2", "position_error_m"),
        # the pole filter's consistency: its accepted frames' mean NIS per mode (expected 5)
        "nis_attached": _get(summary, "nis", "consistency", "attached", "mean_accepted"),
        "nis_free": _get(summary, "nis", "consistency", "free", "mean_accepted"),
        # the vehicle filter's rejected frames, and steps in the mocap capture times
        "veh_rejected": _get(summary, "nis", "vehicle", "frames_rejected"),
        "capture_steps": max(steps) if (steps := _capture_step_counts(summary)) else None,
        "aborts": len(summary["aborts"]),
        "seed": summary["logs"]["run"]["seed"],
        "complete": summary["logs"]["run"]["complete"],
        "reasons": "; ".join(summary["success_reasons"]),
    }


def analyze_directory(
    directory: str | os.PathLike[str],
    out: str | os.PathLike[str] | None = None,
    criteria: ThrowCriteria | None = None,
    plots: bool = True,
) -> list[dict[str, Any]]:
    """Analyze every run below ``directory``; writes runs.md and runs.json."""
    directory = Path(directory)
    runs = find_runs(directory)
    if not runs:
        raise FlightstackError(f"{directory}: no run.mcap in it or in its sub-directories")
    out_dir = Path(out) if out is not None else directory / "report"
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for run_dir in runs:
        report_dir = out_dir / run_dir.name if out is not None else run_dir / "report"
        try:
            summary = analyze_run(run_dir, out=report_dir, criteria=criteria, plots=plots)
            row = run_row(run_dir.name, summary)
            row["report"] = os.path.relpath(report_dir / "report.md", out_dir)
        except FlightstackError as exc:
            row = {"run": run_dir.name, "success": False, "reasons": f"analysis failed: {exc}"}
        rows.append(row)
    table = {"stats": campaign_stats(rows), "runs": rows}
    (out_dir / "runs.json").write_text(json.dumps(_json_safe(table), indent=2) + "\n")
    (out_dir / "runs.md").write_text(render_table(rows))
    return rows


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate k/n (sound for small n and k = 0, n)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    lo = 0.0 if k == 0 else max(0.0, centre - half)  # exact ends, not rounded ones
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


DELTA_COLUMNS = (
    "release_dt_s",
    "dx_m",
    "dz_m",
    "dv_mps",
    "dtheta_rad",
    "dalpha_rad",
    "dalpha_dot_radps",
    "catch_0.2s_m",  # the catch point predicted 0.2 s ahead: its error
    "nis_attached",  # the pole filter's mean NIS per mode (expected 5): its consistency
    "nis_free",
)


def campaign_stats(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate (with its 95 % interval) and mean/std of each release error."""
    ok = sum(1 for r in rows if r["success"])
    lo, hi = wilson_interval(ok, len(rows))
    stats: dict[str, Any] = {
        "runs": len(rows),
        "successes": ok,
        "success_rate": ok / len(rows),
        "success_rate_95ci": [lo, hi],
        "deltas": {},
    }
    for c in DELTA_COLUMNS:
        vals = [r[c] for r in rows if isinstance(r.get(c), int | float)]
        if vals:
            mean = sum(vals) / len(vals)
            std = math.sqrt(sum((v - mean) ** 2 for v in vals) / len(vals))
            stats["deltas"][c] = {"n": len(vals), "mean": mean, "std": std}
    return stats


def render_table(rows: list[dict[str, Any]]) -> str:
    ok = sum(1 for r in rows if r["success"])
    cols = [
        "run",
        "success",
        "release_dt_s",
        "dx_m",
        "dz_m",
        "dv_mps",
        "dtheta_rad",
        "dalpha_rad",
        "dalpha_dot_radps",
        "catch_0.2s_m",
        "nis_attached",
        "nis_free",
        "veh_rejected",
        "capture_steps",
        "aborts",
        "reasons",
    ]
    st = campaign_stats(rows)
    lo, hi = st["success_rate_95ci"]
    lines = [f"# Runs: {ok} of {len(rows)} succeeded", ""]
    lines += [
        f"Success rate {100 * st['success_rate']:.0f} % (95 % interval "
        f"{100 * lo:.0f}-{100 * hi:.0f} %).",
        "",
    ]
    if st["deltas"]:
        lines += ["| across the runs (release errors; catch_0.2s_m: the catch point's error "
                  "0.2 s ahead; nis_*: the pole filter's mean NIS, expected 5) | mean | std | n |",
                  "|---|---|---|---|"]  # fmt: skip
        lines += [
            f"| {c} | {_fmt(d['mean'])} | {_fmt(d['std'])} | {d['n']} |"
            for c, d in st["deltas"].items()
        ]
        lines.append("")
    lines += ["| " + " | ".join(cols) + " |"]
    lines.append("|" + "---|" * len(cols))
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c)
            if c == "run" and r.get("report"):
                cells.append(f"[{v}]({r['report']})")
            else:
                cells.append(_fmt(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
