"""How well the pole's flight was predicted: the catch point, against where the pole went.

A catcher (the mission's next step) flies to where the pole's lower tip will cross
the catch height, and has to know it early. This section re-runs the estimator's
free-flight prediction (:func:`flightstack.estimation.prediction.predict_pole`, the
very function it runs at ``[estimator] prediction_rate`` in flight, with the same
catch height: the lower tip's height at the release plus ``tip_height_offset``)
from the logged free-flight estimates, and compares each with the crossing the
pole made: from SITL truth when given, else from the pole's own motion capture
(what a real flight has; its ~1 mm noise is far below the errors judged here).
The plan's open-loop prediction (its release state s_T placed where the throw
began) is the baseline: what a catcher could wait at before the throw.

Per prediction: its lead (how long before the actual crossing it was made), the
error of the predicted crossing time and of the crossing point (horizontal, in the
catch plane). The summary keeps them all, the predictions nearest to a few leads,
and the longest lead from which every later prediction stays within each tolerance.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from flightstack.analysis.load import RunData, TopicData, config_value
from flightstack.analysis.throw import throw_heading, throw_start
from flightstack.estimation.prediction import predict_pole
from planner.config import PoleConfig
from planner.flight import plan_release_state
from planner.frames import quat_axis_z

#: leads (s before the crossing) at which the summary quotes the nearest prediction
LEADS_S = (0.6, 0.4, 0.2, 0.1)
#: catch-point tolerances (m) for "within ... from a lead of ... s on"
TOLERANCES_M = (0.01, 0.02, 0.05)


def _pole_config(run: RunData) -> PoleConfig:
    cfg = config_value(run, "pole", default={}) or {}
    known = {k: float(v) for k, v in cfg.items() if k in PoleConfig.__dataclass_fields__}
    return PoleConfig(**known)


def _estimator_value(run: RunData, name: str, default: float) -> float:
    value = config_value(run, "experiment", "estimator", name, default=default)
    return float(value) if isinstance(value, int | float) else default


def lower_tip(p: np.ndarray, n: np.ndarray, L: float) -> np.ndarray:
    """The lower end of poles (K, 3) with centre p and unit axis n."""
    sign = np.where(n[:, 2:3] >= 0.0, -1.0, 1.0)
    return p + sign * L * n


def crossing(
    t: np.ndarray, tip: np.ndarray, height: float, after: float, axis: np.ndarray | None = None
) -> tuple | None:
    """The first downward crossing of ``height`` by the tip samples after ``after``:
    (time, point, tilt from the vertical in degrees or None without ``axis``), linear
    between the two samples around it."""
    keep = t >= after
    t, tip = t[keep], tip[keep]
    g = tip[:, 2] - height
    hits = np.flatnonzero((g[:-1] > 0.0) & (g[1:] <= 0.0))
    if not hits.size:
        return None
    j = int(hits[0])
    w = g[j] / (g[j] - g[j + 1])
    tilt = None
    if axis is not None:
        n = axis[keep][j] + w * (axis[keep][j + 1] - axis[keep][j])
        tilt = math.degrees(math.acos(min(1.0, abs(float(n[2])) / float(np.linalg.norm(n)))))
    return float(t[j] + w * (t[j + 1] - t[j])), tip[j] + w * (tip[j + 1] - tip[j]), tilt


def actual_crossing(
    run: RunData, truth: RunData | None, offset: float, L: float, height: float, after: float
) -> tuple[str, tuple | None]:
    """Where and when (run clock) the pole's lower tip crossed ``height``: truth, or mocap."""
    pole = truth.get("/truth/pole") if truth is not None else None
    if pole is not None and pole.n and "n" in pole:
        t = pole.t + offset
        n = np.asarray(pole["n"], float)
        tip = lower_tip(np.asarray(pole["p"], float), n, L)
        return "truth", crossing(t, tip, height, after, n)
    mocap = _mocap_pole(run)
    if mocap is None:
        return "none", None
    t = np.asarray(mocap["t_capture"], float) if "t_capture" in mocap else mocap.t
    q = np.asarray(mocap["q"], float)
    n = np.array([quat_axis_z(qi) for qi in q])
    return "mocap", crossing(t, lower_tip(np.asarray(mocap["p"], float), n, L), height, after, n)


def _mocap_pole(run: RunData) -> TopicData | None:
    body = config_value(run, "experiment", "estimator", "pole_body", default="pole")
    data = run.get(f"/mocap/{body}")
    if data is None or not data.n or "q" not in data:
        return None
    if "tracking_valid" in data:
        ok = np.asarray(data["tracking_valid"], bool)
        if not ok.all():
            return _subset(data, ok)
    return data


def _subset(data: TopicData, keep: np.ndarray) -> TopicData:
    cols = {k: np.asarray(data[k])[keep] for k in data if k not in ("log_time",)}
    return TopicData(data.topic, data.schema_name, data.log_time_ns[keep], cols)


def _free_estimates(run: RunData, t_from: float | None) -> tuple[np.ndarray, np.ndarray] | None:
    """Times and s_p (K, 12) of the free-flight pole estimates after ``t_from``."""
    est = run.get("/estimate/pole")
    if est is None or not est.n or "mode" not in est:
        return None
    free = est["mode"].astype(str) == "free"
    if t_from is not None:
        free &= est.t >= t_from
    if not free.any():
        return None
    s = np.hstack([np.asarray(est[k], float)[free] for k in ("p", "v", "n", "omega")])
    return est.t[free], s


def _plan_prediction(run, plan, pole, t_throw, height, ground, horizon) -> tuple | None:
    """The plan's crossing (run clock, point): s_T at the throw's origin along its heading."""
    veh = run.get("/estimate/vehicle")
    if plan is None or veh is None or not veh.n or t_throw is None:
        return None
    s3 = plan_release_state(plan, veh.interp("p", t_throw), throw_heading(run))
    t_release = t_throw + float(plan.T)
    pred = predict_pole(t_release, s3, pole, height, ground, horizon, stop_at_tip=True)
    if pred.tip_time is None:
        return None
    return pred.tip_time, np.asarray(pred.tip_position, float)


def _error(t_pred: float, p_pred: np.ndarray, t_act: float, p_act: np.ndarray) -> dict:
    return {
        "time_error_ms": float(1000.0 * (t_pred - t_act)),
        "position_error_m": float(np.hypot(*(p_pred[0:2] - p_act[0:2]))),
    }


def section_prediction(run: RunData, truth: RunData | None, plan: Any, offset: float) -> dict:
    """The ``prediction`` section of summary.json (see the module docstring)."""
    t_throw = throw_start(run)
    free = _free_estimates(run, t_throw)
    if free is None:
        return {"available": False, "note": "not in log: a free-flight /estimate/pole"}
    t_free, s_free = free
    pole = _pole_config(run)
    L = pole.L
    t_release = float(t_free[0])
    p0, n0 = s_free[0, 0:3], s_free[0, 6:9]
    height = float(p0[2] - L * abs(n0[2])) + _estimator_value(run, "tip_height_offset", 0.0)
    ground = _estimator_value(run, "ground", 0.0)
    horizon = _estimator_value(run, "prediction_horizon", 3.0)
    rate = _estimator_value(run, "prediction_rate", 50.0)
    source, actual = actual_crossing(run, truth, offset, L, height, t_release)
    out: dict[str, Any] = {
        "available": actual is not None,
        "reference": source,
        "catch_height_m": height,
        "release_t": t_release,
    }
    if actual is None:
        out["note"] = (
            "not in log: /truth/pole or the pole's /mocap"
            if source == "none"
            else f"the pole's lower tip never came down through {height:.2f} m ({source})"
        )
        return out
    t_act, p_act, tilt = actual
    out["crossing"] = {
        "after_release_s": t_act - t_release,
        "point": [float(v) for v in p_act],
        # how the pole comes in: a cup takes it up to the pole's cup_tilt_limit
        "tilt_deg": tilt,
        "cup_tilt_limit_deg": math.degrees(pole.cup_tilt_limit),
    }
    leads, dt_ms, dp_m, missed = [], [], [], 0
    next_t = -math.inf
    for t, s in zip(t_free, s_free, strict=True):
        if t >= t_act:
            break
        if t < next_t - 1e-6:
            continue  # the estimator's own cadence
        next_t = t + 1.0 / rate
        # the catch point only: the flight after it (to the landing) is not needed
        pred = predict_pole(t, s, pole, height, ground, horizon, stop_at_tip=True)
        if pred.tip_time is None:
            missed += 1
            continue
        e = _error(pred.tip_time, np.asarray(pred.tip_position, float), t_act, p_act)
        leads.append(t_act - t)
        dt_ms.append(e["time_error_ms"])
        dp_m.append(e["position_error_m"])
    out["predictions"] = {
        "n": len(leads),
        "no_crossing": missed,
        "lead_s": [float(x) for x in leads],
        "time_error_ms": dt_ms,
        "position_error_m": dp_m,
    }
    out["at_lead"] = _at_leads(np.array(leads), np.array(dt_ms), np.array(dp_m))
    out["within"] = _within(np.array(leads), np.array(dp_m))
    plan_cross = _plan_prediction(run, plan, pole, t_throw, height, ground, horizon)
    out["plan"] = None if plan_cross is None else _error(*plan_cross, t_act, p_act)
    return out


def _at_leads(lead: np.ndarray, dt_ms: np.ndarray, dp_m: np.ndarray) -> dict[str, Any]:
    """The prediction made nearest to, and not after, each of :data:`LEADS_S`."""
    out: dict[str, Any] = {}
    for want in LEADS_S:
        ok = np.flatnonzero(lead >= want - 1e-9)
        if not ok.size:
            out[f"{want:g}"] = None
            continue
        k = int(ok[np.argmin(lead[ok])])
        out[f"{want:g}"] = {
            "lead_s": float(lead[k]),
            "time_error_ms": float(dt_ms[k]),
            "position_error_m": float(dp_m[k]),
        }
    return out


def _within(lead: np.ndarray, dp_m: np.ndarray) -> dict[str, float | None]:
    """Per tolerance, the longest lead from which every later prediction is within it."""
    out: dict[str, float | None] = {}
    for tol in TOLERANCES_M:
        ok = dp_m <= tol
        if not ok.size or not ok[-1]:
            out[f"{tol:g}"] = None
            continue
        bad = np.flatnonzero(~ok)
        first = int(bad[-1]) + 1 if bad.size else 0
        out[f"{tol:g}"] = float(lead[first])
    return out
