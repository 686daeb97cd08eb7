"""The vehicle as flown: the rate lag fitted from setpoints and telemetry, the thrust scale."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.analysis.identify import fit_rate_lag, thrust_scale
from flightstack.analysis.load import RunData, TopicData


def _topic(name: str, stamps: np.ndarray, **cols) -> TopicData:
    return TopicData(name, name, np.round(np.asarray(stamps) * 1e9).astype(np.int64), cols)


def _synthetic_run(tau, delay, seed=0, noise=0.0, axis_tau=None) -> RunData:
    """Setpoints at 100 Hz (random steps and sweeps, FLU) and ATTITUDE at 50 Hz from an
    exact first-order lag after ``delay``: what the fit must find."""
    rng = np.random.default_rng(seed)
    ts = np.arange(0.0, 12.0, 0.01)
    u = np.cumsum(rng.normal(0.0, 0.15, (len(ts), 3)), axis=0)
    u -= np.linspace(0, 1, len(ts))[:, None] * u[-1]  # no drift
    taus = np.array(axis_tau if axis_tau is not None else [tau] * 3)
    # the truth: each sample integrated from rest at t = delay through the held inputs
    t_att = np.arange(0.005, 11.9, 0.02)
    w_att = np.zeros((len(t_att), 3))
    w, t_w, k = np.zeros(3), delay, 0  # state, its time, the input in force
    for j, t in enumerate(t_att):
        while t_w < t:
            t_next = min(t, ts[k + 1] + delay) if k + 1 < len(ts) else t
            w = u[k] + (w - u[k]) * np.exp(-(t_next - t_w) / taus)
            t_w = t_next
            if k + 1 < len(ts) and t_w >= ts[k + 1] + delay:
                k += 1
        w_att[j] = w if t >= delay else 0.0
    w_att += rng.normal(0.0, noise, w_att.shape)
    phase = np.where(ts < 1.0, "stream", np.where(ts < 6.0, "balance", "throw"))
    sp = _topic("/setpoint", ts, t=ts, omega_sent=u, phase=phase, sent=np.ones(len(ts), dtype=bool))
    att = _topic(
        "/telemetry/ATTITUDE",
        t_att + 0.01,  # arrival after the sample (lockstep: stamps are the log's clock)
        t=t_att + 0.01,
        time_boot_ms=np.round(t_att * 1000.0),
        rollspeed=w_att[:, 0],
        pitchspeed=-w_att[:, 1],  # FRD on the wire
        yawspeed=-w_att[:, 2],
    )
    k = np.where(ts < 1.0, 1.0, 0.87)
    est = _topic("/estimate/vehicle", ts, t=ts, thrust_scale=k)
    run = {"lockstep": True, "config": {"vehicle": {"rate_tau": 0.02}}}
    topics = {"/setpoint": sp, "/telemetry/ATTITUDE": att, "/estimate/vehicle": est}
    return RunData(Path("synthetic"), topics, {}, run, "sim", True)


@given(st.floats(0.005, 0.08), st.floats(0.0, 0.04), st.integers(0, 1000))
@settings(max_examples=8, deadline=None)
def test_the_fit_finds_the_lag_and_delay_it_was_made_with(tau, delay, seed):
    fit = fit_rate_lag(_synthetic_run(tau, delay, seed))
    assert fit["available"]
    # ATTITUDE stamps are whole milliseconds: the delay within one, the lag within 5 %
    assert abs(fit["delay_s"] - delay) <= 0.0012, fit
    assert fit["tau_s"] == pytest.approx(tau, rel=0.05), fit
    assert fit["configured_tau_s"] == 0.02


def test_per_axis_lags_and_noise():
    fit = fit_rate_lag(_synthetic_run(0.02, 0.01, 3, noise=0.01, axis_tau=[0.015, 0.02, 0.045]))
    per = fit["tau_per_axis_s"]
    assert abs(per["roll"] - 0.015) < 0.002 and abs(per["pitch"] - 0.02) < 0.002
    assert abs(per["yaw"] - 0.045) < 0.005
    assert fit["rmse_rad_s"] < 0.1 * fit["rate_rms_rad_s"]


def test_thrust_scale_while_flying_only():
    k = thrust_scale(_synthetic_run(0.02, 0.0))
    assert k["available"] and k["k_median"] == 0.87 and k["k_p05"] == 0.87


def test_without_telemetry_it_says_so():
    run = _synthetic_run(0.02, 0.0)
    del run.topics["/telemetry/ATTITUDE"]
    fit = fit_rate_lag(run)
    assert fit["available"] is False and "ATTITUDE" in fit["note"]


def test_report_warns_when_the_fitted_lag_is_far_from_the_configured_one():
    from flightstack.analysis.report import lag_warning, vehicle_fit_line

    lag = {"available": True, "tau_s": 0.031, "delay_s": 0.0, "configured_tau_s": 0.02,
           "rmse_rad_s": 0.01, "rate_rms_rad_s": 0.4}  # fmt: skip
    s = {"vehicle": {"rate_lag": lag, "thrust_scale": {"available": True, "k_median": 0.9}}}
    assert "31.0 ms" in vehicle_fit_line(s) and "k 0.900" in vehicle_fit_line(s)
    assert "rate_tau" in lag_warning(s)
    lag["tau_s"] = 0.022
    assert lag_warning(s) is None
    lag["tau_s"], lag["rmse_rad_s"] = 0.031, 0.3  # a fit that explains little: no verdict
    assert lag_warning(s) is None
    assert math.isfinite(lag["tau_s"])
