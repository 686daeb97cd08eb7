"""The vehicle as the log shows it: its rate loop's lag and its thrust scale.

The controllers and the estimator model the autopilot's body-rate loop as a first-order
lag (``VehicleConfig.rate_tau``) and its thrust curve as ``vehicle.toml`` gives it. A
real vehicle differs, and the throw is sensitive to the lag (at twice or half of it the
release misses its 5 cm). So every analysis fits the lag to what the vehicle did:

- **Rate lag**: the body rates the vehicle reports (``/telemetry/ATTITUDE``, FRD, at
  their own sample times) against the rates that were sent (``/setpoint``
  ``omega_sent``, held until the next one), while the flight stack flew the vehicle
  (phases balance, throw and recover). Model: after a dead time ``delay`` (uplink and
  autopilot), first order with time constant ``tau``, exact between setpoints. The fit
  minimises the squared rate error over a grid of (tau, delay), then a finer grid
  around the best: one delay, a lag per axis (yaw is often slower on a real quad), and
  the one lag of all three axes at that delay.
- **Thrust scale**: the estimator's ``k`` (real / configured thrust curve,
  ``/estimate/vehicle``) while flying, which ``[control] thrust_scale`` divides by.

The delay is measured from the setpoint's send to the vehicle's response, so it
includes the uplink. In lockstep the vehicle's clock (ATTITUDE ``time_boot_ms``) is the
log's; in real time it is put on the log's by the smallest arrival-minus-stamp offset
seen, which leaves the telemetry's shortest way back in the delay too.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from flightstack.analysis.load import RunData, config_value

FLYING = ("balance", "throw", "recover")  # phases in which the vehicle follows /setpoint
SETTLE_S = 0.2  # s after the first flying setpoint before samples count (initial state)
TAU_RANGE = (0.002, 0.3)  # s
DELAY_MAX = 0.08  # s


def _inputs(run: RunData) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Setpoint times, FLU rates sent, flying flags; ATTITUDE (t on the log clock, FLU)."""
    sp, att = run.get("/setpoint"), run.get("/telemetry/ATTITUDE")
    if sp is None or att is None or sp.n < 20 or att.n < 20:
        return None
    sent = sp["sent"].astype(bool) if "sent" in sp else np.ones(sp.n, dtype=bool)
    ts = np.asarray(sp["t"], dtype=float)[sent]
    u = np.asarray(sp["omega_sent"], dtype=float)[sent]
    flying = np.isin(sp["phase"][sent], FLYING)
    stamp = np.asarray(att["time_boot_ms"], dtype=float) / 1000.0
    lockstep = bool(run.run.get("lockstep", run.clock == "sim"))
    offset = 0.0 if lockstep else float(np.min(np.asarray(att["t"], dtype=float) - stamp))
    w = np.column_stack([att["rollspeed"], -att["pitchspeed"], -att["yawspeed"]])  # FRD -> FLU
    samples = np.column_stack([stamp + offset, w])
    return ts, u, flying, samples


def _states(ts: np.ndarray, u: np.ndarray, w0: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """The lag's state at each setpoint time for each tau: (len(taus), len(ts), 3)."""
    out = np.empty((len(taus), len(ts), 3))
    cur = np.repeat(w0[None, :], len(taus), axis=0)
    out[:, 0] = cur
    decay = np.exp(-np.diff(ts)[:, None] / taus[None, :])  # (steps, taus)
    for i in range(len(ts) - 1):
        a = decay[i][:, None]
        cur = u[i] + (cur - u[i]) * a
        out[:, i + 1] = cur
    return out


def _errors(ts, u, flying, samples, taus, delays) -> np.ndarray:
    """Mean squared rate error per (tau, delay, axis)."""
    t_s, w_s = samples[:, 0], samples[:, 1:]
    w0 = w_s[min(np.searchsorted(t_s, ts[0]), len(t_s) - 1)]
    W = _states(ts, u, w0, taus)
    t_first = ts[np.argmax(flying)] + SETTLE_S
    out = np.full((len(taus), len(delays), 3), np.inf)
    for j, d in enumerate(delays):
        t_in = t_s - d  # the input time that governs each sample
        idx = np.searchsorted(ts, t_in, side="right") - 1
        ok = (idx >= 0) & (idx < len(ts) - 1) & (t_s >= t_first)
        ok[ok] &= flying[idx[ok]]
        if ok.sum() < 20:
            continue
        i = idx[ok]
        h = (t_in[ok] - ts[i])[None, :, None]
        pred = u[i][None] + (W[:, i] - u[i][None]) * np.exp(-h / taus[:, None, None])
        out[:, j] = np.mean((pred - w_s[ok][None]) ** 2, axis=1)
    return out


def _delay(e: np.ndarray) -> int:
    """The delay index that fits best with a lag of each axis's own."""
    return int(np.argmin(np.sum(np.min(e, axis=0), axis=1)))


def fit_rate_lag(run: RunData) -> dict[str, Any]:
    """The rate loop's first-order lag and dead time, fitted (see the module)."""
    got = _inputs(run)
    if got is None:
        return {"available": False, "note": "not in log: /setpoint, /telemetry/ATTITUDE"}
    ts, u, flying, samples = got
    if not flying.any():
        return {"available": False, "note": "no setpoint of a flying phase (balance, throw)"}
    taus = np.geomspace(*TAU_RANGE, 64)
    delays = np.arange(0.0, DELAY_MAX + 1e-9, 0.002)
    e = _errors(ts, u, flying, samples, taus, delays)
    if not np.isfinite(e).any():
        return {"available": False, "note": "too few rate samples while flying"}
    # finer around the coarse optimum (grid steps of ~10 % and 2 ms): one dead time, a
    # lag per axis, and the one lag of all three at that dead time
    j = _delay(e)
    per = taus[np.argmin(e[:, j], axis=0)]
    common = taus[np.argmin(np.sum(e[:, j], axis=1))]
    fine_t = np.geomspace(min(per.min(), common) / 1.15, max(per.max(), common) * 1.15, 81)
    fine_d = np.unique(np.clip(np.arange(delays[j] - 0.002, delays[j] + 0.0021, 0.0002), 0, None))
    e = _errors(ts, u, flying, samples, fine_t, fine_d)
    j = _delay(e)
    per = fine_t[np.argmin(e[:, j], axis=0)]
    i = int(np.argmin(np.sum(e[:, j], axis=1)))
    w = samples[:, 1:]
    spread = float(np.sqrt(np.mean((w - w.mean(axis=0)) ** 2)))
    configured = config_value(run, "vehicle", "rate_tau")
    return {
        "available": True,
        "tau_s": float(fine_t[i]),
        "delay_s": float(fine_d[j]),
        "tau_per_axis_s": {"roll": float(per[0]), "pitch": float(per[1]), "yaw": float(per[2])},
        "rmse_rad_s": math.sqrt(float(np.mean(e[i, j]))),
        "rate_rms_rad_s": spread,
        "configured_tau_s": configured,
        "samples": int(len(samples)),
    }


def thrust_scale(run: RunData) -> dict[str, Any]:
    """The estimator's thrust scale k while the flight stack flew the vehicle."""
    est, sp = run.get("/estimate/vehicle"), run.get("/setpoint")
    if est is None or "thrust_scale" not in est or sp is None:
        return {"available": False, "note": "not in log: /estimate/vehicle thrust_scale"}
    flying = np.isin(sp["phase"], FLYING)
    if not flying.any():
        return {"available": False, "note": "no setpoint of a flying phase (balance, throw)"}
    t0, t1 = float(sp.t[np.argmax(flying)]), float(sp.t[len(flying) - 1 - np.argmax(flying[::-1])])
    sel = (est.t >= t0 + 1.0) & (est.t <= t1)  # after a second of flight: k has converged
    k = np.asarray(est["thrust_scale"], dtype=float)[sel]
    k = k[np.isfinite(k)]
    if not k.size:
        return {"available": False, "note": "no vehicle estimate while flying"}
    return {
        "available": True,
        "k_median": float(np.median(k)),
        "k_p05": float(np.percentile(k, 5)),
        "k_p95": float(np.percentile(k, 95)),
        "samples": int(k.size),
    }


def section_vehicle(run: RunData) -> dict[str, Any]:
    """``summary.json``'s ``vehicle``: the rate lag and the thrust scale."""
    return {"rate_lag": fit_rate_lag(run), "thrust_scale": thrust_scale(run)}
