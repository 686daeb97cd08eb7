"""The numbers of one run: everything ``summary.json`` holds.

Each section works on whatever the logs contain; a section whose topics are
missing says ``{"available": false, "note": "not in log: <topic>"}`` instead of
failing. Times are seconds on the run log's clock unless named otherwise.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from flightstack.analysis.identify import section_vehicle
from flightstack.analysis.load import RunData, TopicData, config_value
from flightstack.analysis.prediction import section_prediction
from flightstack.analysis.throw import (
    STATE_NAMES,
    ThrowCriteria,
    ThrowResult,
    alpha_of_axis,
    evaluate_throw,
    flown_states,
    throw_origin_xz,
    throw_start,
)
from runlog import decode_metadata

ERROR_LEVEL = 4  # foxglove.LogLevel.ERROR
NIS_GATE_PROBABILITY = 0.9999  # flightstack.estimation's default gate_probability
POLE_NIS_DOF = 5
# A filter mode whose mean NIS over its accepted frames is off the expected (its dof) by
# more than this factor either way is judged inconsistent: 0.5x-2x leaves room for what
# a conservative tuning gives (the attached filter's ~0.95x in the SITL: its offset's
# covariance holds the vehicle filter's, tuned for the throw) and for a real room's
# unmodelled motion, while noise_pos / noise_ang 2x off the mocap's moves it 2-4x
NIS_CONSISTENT = (0.5, 2.0)


def not_in_log(*topics: str) -> dict[str, Any]:
    return {"available": False, "note": "not in log: " + ", ".join(topics)}


def _stats(x: np.ndarray, scale: float = 1.0) -> dict[str, float]:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)] * scale
    if x.size == 0:
        return {"n": 0}
    return {
        "n": int(x.size),
        "mean": float(np.mean(x)),
        "std": float(np.std(x)),
        "min": float(np.min(x)),
        "max": float(np.max(x)),
        "p50": float(np.percentile(x, 50)),
        "p99": float(np.percentile(x, 99)),
    }


def _rms(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


@dataclass
class Analysis:
    """The inputs of one analysis and the throw result they give."""

    run: RunData
    truth: RunData | None
    plan: Any | None
    plan_path: Path | None
    truth_offset_s: float
    offset_method: str
    throw: ThrowResult
    t_throw: float | None  # run clock
    criteria: ThrowCriteria

    @property
    def t0(self) -> float:
        """Plot time origin: throw start if known, else the first log time."""
        if self.t_throw is not None:
            return self.t_throw
        starts = [d.t[0] for d in self.run.topics.values() if d.n]
        return float(min(starts)) if starts else 0.0

    @cached_property
    def prediction(self) -> dict[str, Any]:
        """The catch-point prediction section (once: its ~50 predictions take a while)."""
        return section_prediction(self.run, self.truth, self.plan, self.truth_offset_s)

    def truth_topic(self, topic: str) -> TopicData | None:
        return self.truth.get(topic) if self.truth is not None else None

    def truth_t_to_run(self, t: np.ndarray) -> np.ndarray:
        return np.asarray(t) + self.truth_offset_s


def clock_offset(run: RunData, truth: RunData | None) -> tuple[float, str]:
    """Offset with t_truth = t_run - offset: 0 when both logs use sim time.

    Otherwise the vehicle's ``time_boot_ms`` stamps in received telemetry map the
    run clock to the SITL's clock (exact in lockstep, off by the link latency in
    real time).
    """
    if truth is None:
        return 0.0, "no truth"
    if run.clock == truth.clock == "sim":
        return 0.0, "both logs on sim time"
    diffs = []
    for data in run.matching("/telemetry/").values():
        if "time_boot_ms" in data and data.n:
            diffs.append(data.t - np.asarray(data["time_boot_ms"], dtype=float) / 1000.0)
    if truth.clock == "sim" and diffs:
        return float(np.median(np.concatenate(diffs))), "telemetry time_boot_ms"
    return 0.0, f"assumed equal ({run.clock} vs {truth.clock})"


def build_analysis(
    run: RunData,
    truth: RunData | None,
    plan: Any | None,
    plan_path: Path | None = None,
    criteria: ThrowCriteria | None = None,
) -> Analysis:
    crit = criteria or ThrowCriteria()
    offset, method = clock_offset(run, truth)
    result = evaluate_throw(run, truth, plan, crit, truth_offset_s=offset)
    return Analysis(run, truth, plan, plan_path, offset, method, result, throw_start(run), crit)


# ------------------------------------------------------------------ sections


def section_logs(a: Analysis) -> dict[str, Any]:
    def describe(d: RunData) -> dict[str, Any]:
        times = [x.t for x in d.topics.values() if x.n]
        span = (
            [float(min(t[0] for t in times)), float(max(t[-1] for t in times))] if times else None
        )
        return {
            "path": str(d.path),
            "complete": d.complete,
            "clock": d.clock,
            "seed": d.run.get("seed"),
            "version": d.run.get("version"),
            "git_commit": d.run.get("git_commit"),
            "time_span_s": span,
            "topics": {k: v.n for k, v in sorted(d.topics.items())},
            "malformed_messages": d.malformed,
        }

    out = {"run": describe(a.run)}
    if out["run"]["seed"] is None and a.truth is not None:
        out["run"]["seed"] = a.truth.run.get("seed")  # the SITL's seed drives the world
    out["truth"] = describe(a.truth) if a.truth is not None else not_in_log("sitl.mcap")
    out["truth_clock_offset_s"] = a.truth_offset_s
    out["truth_clock_alignment"] = a.offset_method
    out["plan"] = (
        str(a.plan_path)
        if a.plan_path
        else "run.mcap metadata 'plan'"
        if a.plan is not None
        else None
    )
    return out


def estimates_as_truth(run: RunData) -> RunData | None:
    """The flight stack's own estimates in the truth topics' shape, for real flights.

    /estimate/vehicle -> /truth/vehicle (p, v, q); /estimate/pole -> /truth/pole
    (n, omega) and /truth/contact (attached = mode "attached").
    """
    veh, pole = run.get("/estimate/vehicle"), run.get("/estimate/pole")
    if veh is None or pole is None or not veh.n or not pole.n:
        return None
    if not {"p", "v", "q"} <= set(veh) or not {"n", "omega", "mode"} <= set(pole):
        return None
    attached = pole["mode"].astype(str) == "attached"
    topics = {
        "/truth/vehicle": TopicData(
            "/truth/vehicle", veh.schema_name, veh.log_time_ns, {k: veh[k] for k in ("p", "v", "q")}
        ),
        "/truth/pole": TopicData(
            "/truth/pole",
            pole.schema_name,
            pole.log_time_ns,
            {k: pole[k] for k in ("p", "n", "omega")},
        ),
        "/truth/contact": TopicData(
            "/truth/contact", pole.schema_name, pole.log_time_ns, {"attached": attached}
        ),
    }
    return RunData(run.path, topics, run.metadata, run.run, run.clock, run.complete)


def section_release_estimated(a: Analysis) -> dict[str, Any]:
    """The criterion applied to the flight stack's estimates (no truth needed).

    What a real flight can report; with a SITL run it shows how far the stack's
    own view of the release is from the truth's.
    """
    est = estimates_as_truth(a.run)
    if est is None:
        return not_in_log("/estimate/vehicle", "/estimate/pole")
    r = evaluate_throw(a.run, est, a.plan, a.criteria)
    if r.t_release is None:
        return {"available": False, "note": "; ".join(r.reasons)}
    return {
        "available": True,
        "success": r.success,
        "reasons": r.reasons,
        "t_release": r.t_release,
        "after_throw_start_s": r.release_after_start_s,
        "flown": r.flown,
        "delta": r.delta,
        "within": r.within,
    }


def section_release(a: Analysis) -> dict[str, Any]:
    r = a.throw
    if r.t_release is None:
        return {"available": False, "note": "; ".join(r.reasons)}
    return {
        "available": True,
        "t_release": r.t_release,
        "source": r.release_source,
        "t_throw_start": r.t_throw_start,
        "after_throw_start_s": r.release_after_start_s,
        "plan_T": r.plan_T,
        "flown": r.flown,
        "plan": r.plan,
        "delta": r.delta,
        "tolerance": r.tolerance,
        "within": r.within,
        "origin_xz": r.origin_xz,
        "heading_deg": math.degrees(r.heading_rad),
    }


def phase_segments(sp: TopicData) -> list[tuple[str, float, float, np.ndarray]]:
    """Contiguous runs of one phase in /setpoint: (phase, t_start, t_end, mask)."""
    phases = sp["phase"].astype(str)
    out = []
    start = 0
    for i in range(1, len(phases) + 1):
        if i == len(phases) or phases[i] != phases[start]:
            mask = np.zeros(len(phases), dtype=bool)
            mask[start:i] = True
            end = float(sp.t[i]) if i < len(phases) else float(sp.t[i - 1])
            out.append((phases[start], float(sp.t[start]), end, mask))
            start = i
    return out


def section_tracking(a: Analysis) -> dict[str, Any]:
    sp = a.run.get("/setpoint")
    if sp is None or "phase" not in sp:
        return not_in_log("/setpoint (phase)")
    veh = a.truth_topic("/truth/vehicle")
    pole = a.truth_topic("/truth/pole")
    phases: dict[str, Any] = {}
    for name, t0, t1, mask in phase_segments(sp):
        entry = phases.setdefault(
            name, {"segments": 0, "duration_s": 0.0, "setpoints": 0, "t_first": t0}
        )
        entry["segments"] += 1
        entry["duration_s"] += t1 - t0
        entry["setpoints"] += int(mask.sum())
        if "saturated" in sp:
            entry["saturated_fraction"] = float(np.mean(sp["saturated"][mask].astype(float)))
        if "a_q" in sp:
            entry["a_q_mean"] = float(np.nanmean(sp["a_q"][mask]))
        if "omega" in sp:
            entry["omega_max"] = float(np.nanmax(np.abs(sp["omega"][mask]))) if mask.any() else 0.0
        if veh is not None and pole is not None:
            tt = sp.t[mask] - a.truth_offset_s
            p = veh.interp("p", tt)
            alpha = np.interp(tt, pole.t, alpha_of_axis(pole["n"], a.throw.heading_rad))
            entry["truth_position_std_m"] = [float(x) for x in np.std(p, axis=0)]
            entry["truth_alpha_rms_rad"] = _rms(alpha)
            entry["truth_alpha_max_rad"] = float(np.max(np.abs(alpha))) if alpha.size else None
    out: dict[str, Any] = {"available": True, "phases": phases}
    throw = a.throw
    if a.plan is not None and veh is not None and pole is not None and throw.t_throw_start:
        t_end = throw.t_release if throw.t_release is not None else throw.t_throw_start + a.plan.T
        tt = veh.t[(veh.t >= throw.t_throw_start) & (veh.t <= t_end)]
        if tt.size:
            heading = throw.heading_rad
            origin = throw_origin_xz(a.truth, throw.t_throw_start, heading)
            flown = flown_states(a.truth, tt, origin, heading)
            planned = a.plan.states_at(tt - throw.t_throw_start)
            err = flown - planned
            out["throw_vs_plan"] = {
                n: {"rms": _rms(err[:, i]), "max_abs": float(np.max(np.abs(err[:, i])))}
                for i, n in enumerate(STATE_NAMES)
            }
    elif a.plan is None:
        out["throw_vs_plan"] = {"available": False, "note": "no plan"}
    else:
        out["throw_vs_plan"] = not_in_log("/truth/vehicle", "/truth/pole")
    ctl = a.run.get("/control/throw")
    if ctl is not None and ctl.n and {"plan", "flown"} <= set(ctl) and np.ndim(ctl["flown"]) == 2:
        # The controller's own view: the plan against its estimated 2D state.
        err = np.asarray(ctl["flown"], float) - np.asarray(ctl["plan"], float)
        out["throw_vs_plan_estimated"] = {
            n: {"rms": _rms(err[:, i]), "max_abs": float(np.nanmax(np.abs(err[:, i])))}
            for i, n in enumerate(STATE_NAMES[: err.shape[1]])
        }
    else:
        out["throw_vs_plan_estimated"] = not_in_log("/control/throw")
    return out


def _find(data: TopicData, *names: str) -> str | None:
    return next((n for n in names if n in data), None)


def estimate_vs_truth(a: Analysis) -> dict[str, Any] | None:
    """Estimate and truth at the estimate's times (None if either is missing)."""
    est = a.run.get("/estimate/pole")
    pole = a.truth_topic("/truth/pole")
    if est is None or pole is None or not est.n:
        return None
    tt = est.t - a.truth_offset_s
    out: dict[str, Any] = {"t": est.t}
    for key in ("p", "v", "n", "omega"):
        if key in est and key in pole and np.ndim(est[key]) == 2:
            out[key] = (np.asarray(est[key], dtype=float), pole.interp(key, tt))
    sigma = _sigma(est)
    veh = a.run.get("/estimate/vehicle")
    if (
        sigma is not None
        and veh is not None
        and "cov_diag" in veh
        and np.ndim(veh["cov_diag"]) == 2
    ):
        # Attached, the pole's position inherits the vehicle's position variance.
        var_q = veh.interp("cov_diag", est.t)[:, :3]
        attached = (
            est["mode"].astype(str) == "attached" if "mode" in est else np.zeros(len(tt), bool)
        )
        sigma[attached] = np.sqrt(sigma[attached] ** 2 + np.clip(var_q[attached], 0, None))
    if sigma is not None:
        out["sigma_p"] = sigma
    if "mode" in est:
        out["mode"] = est["mode"].astype(str)
    return out


def _sigma(est: TopicData) -> np.ndarray | None:
    """Pole position std (N, 3) from the estimate's covariance diagonal, if logged.

    ``flightstack.estimation`` logs ``cov_diag`` of s_p = (p, v, n, Omega) in free
    flight (12 values) and of (a, b, a', b') while attached (4 values); attached,
    p = p_q + (a, b, sqrt(L^2 - a^2 - b^2)) (27) gives sigma_x = sigma_a,
    sigma_y = sigma_b, sigma_z = |n_x/n_z| sigma_a + |n_y/n_z| sigma_b to first
    order; :func:`estimate_vs_truth` adds the vehicle estimate's position variance.
    """
    key = _find(est, "cov_diag", "P_diag", "covariance_diag", "var_diag")
    if key is None:
        return None
    rows = est[key]
    n = np.asarray(est["n"], dtype=float) if "n" in est and np.ndim(est["n"]) == 2 else None
    out = np.full((len(rows), 3), np.nan)
    for i, row in enumerate(rows):
        var = np.clip(np.asarray(row, dtype=float).ravel(), 0.0, None)
        if var.size >= 12 or (var.size >= 3 and var.size != 4):
            out[i] = np.sqrt(var[:3])
        elif var.size == 4 and n is not None and abs(n[i, 2]) > 1e-6:
            sa, sb = np.sqrt(var[0]), np.sqrt(var[1])
            sz = abs(n[i, 0] / n[i, 2]) * sa + abs(n[i, 1] / n[i, 2]) * sb
            out[i] = [sa, sb, sz]
    return out if np.isfinite(out).any() else None


def section_estimator(a: Analysis) -> dict[str, Any]:
    if a.run.get("/estimate/pole") is None:
        return not_in_log("/estimate/pole")
    ev = estimate_vs_truth(a)
    if ev is None:
        return not_in_log("/truth/pole (sitl.mcap)")
    out: dict[str, Any] = {"available": True, "samples": len(ev["t"])}
    modes = ev.get("mode")
    groups = {"all": np.ones(len(ev["t"]), dtype=bool)}
    if modes is not None:
        groups.update({m: modes == m for m in sorted(set(modes))})
    for gname, mask in groups.items():
        g: dict[str, Any] = {"samples": int(mask.sum())}
        for key in ("p", "v", "omega"):
            if key in ev:
                e = np.linalg.norm(ev[key][0][mask] - ev[key][1][mask], axis=1)
                g[f"{key}_error"] = {"rms": _rms(e), "max": float(np.nanmax(e)) if e.size else None}
        if "n" in ev:
            dots = np.sum(ev["n"][0][mask] * ev["n"][1][mask], axis=1)
            ang = np.degrees(np.arccos(np.clip(dots, -1, 1)))
            g["n_error_deg"] = {
                "rms": _rms(ang),
                "max": float(np.nanmax(ang)) if ang.size else None,
            }
        if "sigma_p" in ev and "p" in ev:
            err = np.abs(ev["p"][0][mask] - ev["p"][1][mask])
            inside = err <= 2 * ev["sigma_p"][mask]
            g["p_within_2sigma_fraction"] = float(np.mean(inside)) if inside.size else None
        out[gname] = g
    return out


def nis_data(a: Analysis) -> tuple[np.ndarray, np.ndarray, float, int] | None:
    """(t, NIS, gate, dof) of the pole estimator, if logged.

    The pole measurement is the position (3) and the two tangent components of
    the axis (``pole_ekf``): 5 degrees of freedom; the gate is the chi-square
    quantile at the run's ``estimator.gate_probability``.
    """
    est = a.run.get("/estimate/pole")
    if est is None:
        return None
    key = _find(est, "nis", "NIS")
    if key is None:
        return None
    nis = np.asarray(est[key], dtype=float)
    dof_key = _find(est, "nis_dof", "dof")
    dof = int(np.nanmax(est[dof_key])) if dof_key else POLE_NIS_DOF
    prob = config_value(a.run, "experiment", "estimator", "gate_probability")
    prob = float(prob) if isinstance(prob, int | float) else NIS_GATE_PROBABILITY
    return est.t, nis, chi2_ppf(prob, dof), dof


def chi2_ppf(prob: float, dof: int) -> float:
    """``scipy.stats.chi2.ppf(prob, dof)``, bit for bit, without importing scipy.stats.

    Inside (0, 1) scipy computes it as ``2 * gammaincinv(dof / 2, prob)``; importing
    scipy.special costs ~0.2 s against ~0.55 s for scipy.stats. The ends and odd
    arguments go to scipy.stats itself.
    """
    if 0.0 < prob < 1.0 and dof > 0:
        from scipy.special import gammaincinv

        return float(2 * gammaincinv(dof / 2, prob))
    from scipy.stats import chi2

    return float(chi2.ppf(prob, dof))


def section_nis(a: Analysis) -> dict[str, Any]:
    data = nis_data(a)
    if data is None:
        return not_in_log("/estimate/pole (nis)")
    _, nis, gate, dof = data
    finite = nis[np.isfinite(nis)]
    out = {
        "available": True,
        "dof": dof,
        "gate": gate,
        "expected_mean": float(dof),
        **_stats(finite),
        "above_gate_fraction": float(np.mean(finite > gate)) if finite.size else None,
    }
    est = a.run.topics["/estimate/pole"]
    if "rejected" in est:
        out["rejected_fraction"] = float(np.mean(est["rejected"].astype(bool)))
    if (veh := _vehicle_gate(a)) is not None:
        out["vehicle"] = veh
    if "mode" in est:
        modes = est["mode"].astype(str)
        out["mean_by_mode"] = {
            m: float(np.nanmean(nis[modes == m])) if np.isfinite(nis[modes == m]).any() else None
            for m in sorted(set(modes))
        }
        out["consistency"] = _nis_consistency(nis, modes, est, dof)
    return out


def _vehicle_gate(a: Analysis) -> dict[str, Any] | None:
    """The vehicle filter's gate from ``/estimate/vehicle``: the newest frame's NIS at
    each tick (3 dof) and the frames rejected over the flight (a reset's trail)."""
    veh = a.run.get("/estimate/vehicle")
    if veh is None or "frames_rejected" not in veh or "nis" not in veh:
        return None
    rejected = veh["frames_rejected"].astype(float)
    return {
        "nis": _stats(veh["nis"].astype(float)),
        "frames_rejected": int(np.nanmax(rejected)) if rejected.size else 0,
    }


def _nis_consistency(nis: np.ndarray, modes: np.ndarray, est: TopicData, dof: int) -> dict:
    """Per filter mode: the mean NIS of the frames it accepted (a rejected outlier says
    nothing of the noise model) against ``dof``: "consistent", "high" (the filter expects
    less noise than it gets) or "low" (more), by :data:`NIS_CONSISTENT`."""
    accepted = ~est["rejected"].astype(bool) if "rejected" in est else np.ones(len(nis), bool)
    lo, hi = NIS_CONSISTENT
    out = {}
    for m in sorted(set(modes)):
        x = nis[(modes == m) & accepted & np.isfinite(nis)]
        if x.size < 20:  # a mode seen for a few frames (a reset) is not judged
            continue
        ratio = float(np.mean(x)) / dof
        out[m] = {
            "mean_accepted": ratio * dof,
            "ratio": ratio,
            "n": int(x.size),
            "verdict": "high" if ratio > hi else "low" if ratio < lo else "consistent",
        }
    return out


def section_setpoints(a: Analysis) -> dict[str, Any]:
    sp = a.run.get("/setpoint")
    if sp is None or sp.n < 2:
        return not_in_log("/setpoint")
    period = np.diff(sp.t)
    nominal = float(np.median(period))
    out: dict[str, Any] = {
        "available": True,
        "count": sp.n,
        "rate_hz": 1.0 / nominal if nominal > 0 else None,
        "period_ms": _stats(period, 1e3),
        "jitter_ms": _stats(np.abs(period - nominal), 1e3),
        "clock": a.run.clock,
    }
    sent = _send_times(a, sp)
    if sent is not None:  # real time: the period as the vehicle got it
        gaps = np.diff(sent)
        out["sent_period_ms"] = _stats(gaps, 1e3)
        out["sent_jitter_ms"] = _stats(np.abs(gaps - nominal), 1e3)
    if "saturated" in sp:
        out["saturated_fraction"] = float(np.mean(sp["saturated"].astype(float)))
    if "sent" in sp:
        out["not_sent"] = int(np.sum(~sp["sent"].astype(bool)))
    if "thrust" in sp:
        out["thrust"] = _stats(sp["thrust"])
    return out


def _send_times(a: Analysis, sp: TopicData) -> np.ndarray | None:
    """Real time: when each setpoint went out, its tick's time plus that tick's time to
    the send (``/timing/loop`` ``compute_ms``, the same tick's record); None in lockstep
    (sim time) or without those records."""
    loop = a.run.get("/timing/loop")
    if a.run.clock == "sim" or loop is None or "compute_ms" not in loop or loop.n < 2:
        return None
    i = np.clip(np.searchsorted(loop.t, sp.t), 0, loop.n - 1)
    same = np.abs(loop.t[i] - sp.t) < 1e-6
    if "sent" in sp:
        same &= sp["sent"].astype(bool)
    if np.count_nonzero(same) < 2:
        return None
    return sp.t[same] + np.asarray(loop["compute_ms"], dtype=float)[i[same]] / 1e3


def section_timing(a: Analysis) -> dict[str, Any]:
    """Per-tick compute time and mocap-frame-to-setpoint latency (`/timing/loop`)."""
    loop = a.run.get("/timing/loop")
    if loop is None or not loop.n:
        return not_in_log("/timing/loop")
    out: dict[str, Any] = {"available": True, "ticks": loop.n}
    for key in ("compute_ms", "frame_to_setpoint_ms"):
        if key in loop:
            out[key] = _stats(loop[key])
    if "frames" in loop:
        out["ticks_without_mocap_frame"] = int(np.sum(np.asarray(loop["frames"]) == 0))
    jitter = a.run.metadata.get("clock")
    if jitter is not None and "jitter" in jitter:
        clock = decode_metadata(jitter)
        out["realtime_clock"] = clock["jitter"]
        for key in ("stalls", "schedule_shift_ms", "late_frame_waits", "late_frames_caught"):
            if key in clock:
                out[key] = clock[key]
    return out


def section_outcome(a: Analysis) -> dict[str, Any]:
    """The experiment's own verdict (`/experiment/result`, last record)."""
    res = a.run.get("/experiment/result")
    if res is None or not res.n:
        return not_in_log("/experiment/result")
    out: dict[str, Any] = {"available": True}
    for key in res:
        if key == "log_time":
            continue
        v = np.asarray(res[key])[-1]
        out[key] = v.item() if hasattr(v, "item") else v
    return out


def section_mavlink(a: Analysis) -> dict[str, Any]:
    tele = {k: v for k, v in a.run.matching("/telemetry/").items() if "seq" in v and v.n}
    stats_topic = next(
        (d for d in a.run.topics.values() if d.schema_name.endswith("LinkStats") and d.n), None
    )
    link_meta = a.run.metadata.get("link_stats")
    if not tele and stats_topic is None and link_meta is None:
        return not_in_log("/telemetry/* (seq)")
    out: dict[str, Any] = {"available": True}
    if link_meta is not None:
        # The link's own counters see every packet, logged or not: the best figure.
        ls = decode_metadata(link_meta)
        received = (
            sum(ls.get("received", {}).values()) if isinstance(ls.get("received"), dict) else 0
        )
        lost = int(ls.get("seq_lost", 0) or 0)
        out["link_stats"] = ls
        out["packet_loss"] = {
            "source": "link counters (run.mcap metadata link_stats)",
            "received": received,
            "lost": lost,
            "loss_fraction": lost / (lost + received) if lost + received else None,
        }
    if tele:
        # MAVLink seq counts every message of one (sysid, compid), so merge topics.
        t = np.concatenate([d.log_time_ns for d in tele.values()])
        seq = np.concatenate([np.asarray(d["seq"], dtype=int) for d in tele.values()])
        sysid = np.concatenate(
            [
                np.asarray(d["sysid"], dtype=int) if "sysid" in d else np.ones(d.n, int)
                for d in tele.values()
            ]
        )
        compid = np.concatenate(
            [
                np.asarray(d["compid"], dtype=int) if "compid" in d else np.ones(d.n, int)
                for d in tele.values()
            ]
        )
        senders = {}
        for s, c in sorted(set(zip(sysid.tolist(), compid.tolist(), strict=True))):
            mask = (sysid == s) & (compid == c)
            order = np.argsort(t[mask], kind="stable")
            d = np.diff(seq[mask][order]) % 256
            lost = int(np.sum(np.where((d >= 1) & (d < 128), d - 1, 0)))
            received = int(mask.sum())
            senders[f"{s}/{c}"] = {
                "received": received,
                "lost_from_seq_gaps": lost,
                "duplicates": int(np.sum(d == 0)),
                "reordered": int(np.sum(d >= 128)),
                "loss_fraction": lost / (lost + received) if lost + received else None,
            }
        out["seq_gaps"] = senders
        out["seq_gaps_note"] = (
            "gaps in the logged telemetry's MAVLink seq: an upper bound of the loss, since "
            "messages the link received but did not log also advance seq"
        )
        if "packet_loss" not in out:
            lost = sum(v["lost_from_seq_gaps"] for v in senders.values())
            got = sum(v["received"] for v in senders.values())
            out["packet_loss"] = {
                "source": "seq gaps of logged telemetry (upper bound; no link_stats in log)",
                "received": got,
                "lost": lost,
                "loss_fraction": lost / (lost + got) if lost + got else None,
            }
        out["received_by_topic"] = {k: v.n for k, v in sorted(tele.items())}
    if stats_topic is not None and "link_stats" not in out:
        last = {
            k: stats_topic[k][-1].item()
            if hasattr(stats_topic[k][-1], "item")
            else stats_topic[k][-1]
            for k in stats_topic
            if k not in ("t", "log_time") and np.ndim(stats_topic[k]) == 1
        }
        out["link_stats"] = {k: v for k, v in last.items() if isinstance(v, int | float | str)}
    return out


def section_mocap(a: Analysis) -> dict[str, Any]:
    bodies = {k: v for k, v in a.run.matching("/mocap/").items() if v.n}
    if not bodies and "mocap_stats" not in a.run.metadata:
        return not_in_log("/mocap/*")
    out: dict[str, Any] = {"available": True, "bodies": {}}
    for topic, d in sorted(bodies.items()):
        entry: dict[str, Any] = {"received": d.n}
        if "frame_number" in d and d.n > 1:
            diff = np.diff(np.asarray(d["frame_number"], dtype=np.int64))
            entry["dropped_frames"] = int(np.sum(np.where(diff > 1, diff - 1, 0)))
            entry["duplicates"] = int(np.sum(diff == 0))
            entry["out_of_order"] = int(np.sum(diff < 0))
            span = float(d["frame_number"][-1] - d["frame_number"][0]) + 1
            entry["drop_fraction"] = entry["dropped_frames"] / span if span > 0 else None
        if d.n > 1:
            entry["rate_hz"] = (d.n - 1) / float(d.t[-1] - d.t[0]) if d.t[-1] > d.t[0] else None
        if "tracking_valid" in d:
            entry["tracking_invalid"] = int(np.sum(~d["tracking_valid"].astype(bool)))
        if "t_receive" in d and "t_capture" in d:
            entry["latency_ms"] = _stats(
                np.asarray(d["t_receive"], float) - np.asarray(d["t_capture"], float), 1e3
            )
        if "t_capture" in d and "frame_number" in d and d.n > 2:
            entry["capture_steps"] = capture_steps(d["frame_number"], d["t_capture"])
        out["bodies"][topic.removeprefix("/mocap/")] = entry
    if "mocap_stats" in a.run.metadata:
        out["client_stats"] = decode_metadata(a.run.metadata["mocap_stats"])
    return out


#: s: a capture interval this far from its frames' share of the period is a step
CAPTURE_STEP_S = 0.0005
#: s: the stream's first capture times, while the client's clock offset settles
CAPTURE_SETTLE_S = 0.25


def capture_steps(frame_number: np.ndarray, t_capture: np.ndarray) -> dict[str, Any]:
    """Steps in the capture times: consecutive frames whose capture interval is off
    their frame-number interval times the frame period by more than
    :data:`CAPTURE_STEP_S`. Every later capture time moves by such a step: Motive's
    clock reset, or the client's offset from it re-estimated (a step of 3 ms at 5 m/s
    puts every frame 15 mm off the filters' predictions). Not counted: the stream's
    first :data:`CAPTURE_SETTLE_S`, where the offset settles on the first frames."""
    n = np.diff(np.asarray(frame_number, dtype=np.int64))
    tc = np.asarray(t_capture, dtype=float)
    dt = np.diff(tc)
    ok = n > 0
    if not ok.any():
        return {"count": 0}
    period = float(np.median(dt[ok] / n[ok]))
    off = np.where(ok & (tc[1:] > tc[0] + CAPTURE_SETTLE_S), dt - n * period, 0.0)
    steps = np.flatnonzero(np.abs(off) > CAPTURE_STEP_S)
    out: dict[str, Any] = {"count": int(steps.size), "period_ms": period * 1e3}
    if steps.size:
        i = int(steps[np.argmax(np.abs(off[steps]))])
        out["largest_ms"] = float(off[i] * 1e3)
        out["largest_at_frame"] = int(frame_number[i + 1])
    return out


def events_timeline(a: Analysis) -> list[dict[str, Any]]:
    items = [dict(ev, source="run") for ev in a.run.events]
    if a.truth is not None:
        items += [dict(ev, source="sitl", t=ev["t"] + a.truth_offset_s) for ev in a.truth.events]
    items.sort(key=lambda e: e["t"])
    t_throw = a.t_throw
    for ev in items:
        ev["t_since_throw"] = ev["t"] - t_throw if t_throw is not None else None
    return items


def aborts(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Abort, failsafe and error entries of the timeline."""
    keys = ("abort", "failsafe")
    return [
        e
        for e in events
        if e["level"] >= ERROR_LEVEL or any(k in e["message"].lower() for k in keys)
    ]


def section_runlog(a: Analysis) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, d in (("run", a.run), ("truth", a.truth)):
        if d is None:
            continue
        stats = d.metadata.get("runlog_stats")
        warnings = [e["message"] for e in d.events if e["name"] == "runlog"]
        out[name] = {
            "complete": d.complete,
            "stats": decode_metadata(stats) if stats else "not in log (file unfinished)",
            "drop_warnings": warnings,
        }
    return out


def build_summary(a: Analysis) -> dict[str, Any]:
    events = events_timeline(a)
    return {
        "format": "pole-throw-analysis/1",
        "success": a.throw.success,
        "success_reasons": a.throw.reasons,
        "criteria": asdict(a.criteria),
        "logs": section_logs(a),
        "release": section_release(a),
        "release_estimated": section_release_estimated(a),
        "tracking": section_tracking(a),
        "estimator": section_estimator(a),
        "prediction": a.prediction,
        "nis": section_nis(a),
        "outcome": section_outcome(a),
        "setpoints": section_setpoints(a),
        "timing": section_timing(a),
        "mavlink": section_mavlink(a),
        "mocap": section_mocap(a),
        "events": events,
        "aborts": aborts(events),
        "runlog": section_runlog(a),
        "vehicle": section_vehicle(a.run),
    }
