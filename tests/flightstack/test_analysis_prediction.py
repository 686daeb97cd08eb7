"""The catch-point prediction section (flightstack.analysis.prediction) on synthetic
free flights: the pole flies by the model itself (planner.flight), the estimates are
its states, with a known error or none, and truth or mocap is the reference."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.analysis.load import RunData, TopicData
from flightstack.analysis.prediction import (
    LEADS_S,
    _within,
    crossing,
    lower_tip,
    section_prediction,
)
from planner.config import PoleConfig
from planner.flight import predict_flight, release_state

POLE = PoleConfig()
NO_DRAG = PoleConfig(c_z=0.0, c_xy=0.0, c_rot=0.0)
T_RELEASE = 2.0  # run clock of the release


def _topic(name: str, t: np.ndarray, **cols) -> TopicData:
    return TopicData(name, "test", np.round(np.asarray(t) * 1e9).astype(np.int64), cols)


def _run(topics: dict, pole: PoleConfig, offset_m: float = 0.0) -> RunData:
    cfg = {
        "pole": {"L": pole.L, "mass": pole.mass, "c_z": pole.c_z, "c_xy": pole.c_xy,
                 "c_rot": pole.c_rot},
        "experiment": {"estimator": {"tip_height_offset": offset_m, "prediction_rate": 50.0}},
    }  # fmt: skip
    return RunData(Path("run.mcap"), topics, {}, {"config": cfg}, "sim", True)


def flight(s0: np.ndarray, pole: PoleConfig, dv=(0.0, 0.0, 0.0), offset_m: float = 0.0):
    """Run (estimates: the flight's states, 100 Hz (planner.flight.DT), with ``dv``
    added to v) and truth (the same samples) of one free flight from ``s0`` at T_RELEASE."""
    f = predict_flight(s0, pole, max_time=3.0)
    tt = T_RELEASE + f.t
    truth = _topic("/truth/pole", tt, p=f.states[:, 0:3], n=f.states[:, 6:9])
    est = f.states.copy()
    est[:, 3:6] += dv
    k = len(est)
    run = _run(
        {
            "/estimate/pole": _topic(
                "/estimate/pole",
                tt,
                mode=np.array(["free"] * k),
                p=est[:, 0:3],
                v=est[:, 3:6],
                n=est[:, 6:9],
                omega=est[:, 9:12],
            ),  # fmt: skip
        },
        pole,
        offset_m,
    )
    return run, RunData(Path("sitl.mcap"), {"/truth/pole": truth}, {}, {}, "sim", True), f


@st.composite
def throws(draw):
    vx, vz = draw(st.floats(-1.5, 1.5)), draw(st.floats(3.0, 6.0))
    alpha, alpha_dot = draw(st.floats(-0.5, 0.5)), draw(st.floats(-3, 3))
    return release_state(0.0, 2.0, vx, vz, alpha, alpha_dot, POLE.L)


@settings(max_examples=6, deadline=None)
@given(s0=throws(), offset=st.floats(-1.0, 0.5))
def test_exact_estimates_predict_the_crossing_they_make(s0, offset):
    """Estimates that are the flight's own states predict its crossing: the errors are
    the truth samples' interpolation only (sub-millimetre, sub-millisecond), at catch
    heights below and above the release."""
    run, truth, f = flight(s0, POLE, offset_m=offset)
    sec = section_prediction(run, truth, None, 0.0)
    tip0 = s0[2] - POLE.L * abs(s0[8])
    assert sec["catch_height_m"] == pytest.approx(tip0 + offset)
    assert sec["available"] and sec["reference"] == "truth"
    exact = predict_flight(s0, POLE, tip_height=tip0 + offset, max_time=3.0)
    assert sec["crossing"]["after_release_s"] == pytest.approx(exact.tip_time, abs=1e-4)
    n_cross = exact.tip_state[6:9]
    tilt = math.degrees(math.acos(abs(n_cross[2])))
    assert sec["crossing"]["tilt_deg"] == pytest.approx(tilt, abs=0.5)
    pred = sec["predictions"]
    assert pred["n"] >= 20 and pred["no_crossing"] == 0
    assert max(np.abs(pred["time_error_ms"])) < 0.5
    assert max(pred["position_error_m"]) < 1e-3
    # every prediction came before the crossing, 20 ms apart (the estimator's 50 Hz)
    lead = np.asarray(pred["lead_s"])
    assert np.all(lead > 0) and np.allclose(np.diff(lead), -0.02, atol=1e-6)
    assert sec["within"]["0.01"] == pytest.approx(lead[0])


@settings(max_examples=6, deadline=None)
@given(s0=throws(), dvx=st.floats(-0.3, 0.3), dvy=st.floats(-0.3, 0.3))
def test_a_velocity_error_misses_by_the_lead_times_the_error(s0, dvx, dvy):
    """Without drag the horizontal motion is v t: a constant horizontal velocity error
    in every estimate puts each predicted catch point |dv| * lead off, and leaves the
    crossing time alone."""
    run, truth, _ = flight(s0, NO_DRAG, dv=(dvx, dvy, 0.0))
    sec = section_prediction(run, truth, None, 0.0)
    pred = sec["predictions"]
    lead = np.asarray(pred["lead_s"])
    expect = math.hypot(dvx, dvy) * lead
    np.testing.assert_allclose(pred["position_error_m"], expect, atol=1e-3)
    assert max(np.abs(pred["time_error_ms"])) < 0.5
    for want, at in sec["at_lead"].items():
        if at is not None:
            assert at["lead_s"] >= float(want) - 1e-9
            assert at["lead_s"] == min(x for x in lead if x >= float(want) - 1e-9)


def test_mocap_is_the_reference_without_truth():
    """A real flight has no truth: the pole's own mocap frames (noisy, a frame lost now
    and then) give the crossing, within a millimetre and a millisecond of the truth's."""
    s0 = release_state(0.0, 2.0, 0.4, 5.0, 0.3, 1.5, POLE.L)
    run, truth, f = flight(s0, POLE)
    rng = np.random.default_rng(3)
    keep = rng.random(len(f.t)) > 0.05
    n = f.states[keep, 6:9]
    # the pole body's z axis along n: the shortest rotation from e_z (sitl.server)
    half = 0.5 * np.arctan2(np.hypot(n[:, 0], n[:, 1]), n[:, 2])
    k = np.sin(half) / np.maximum(np.hypot(n[:, 0], n[:, 1]), 1e-12)
    q = np.column_stack([np.cos(half), -n[:, 1] * k, n[:, 0] * k, np.zeros(len(n))])
    p = f.states[keep, 0:3] + rng.normal(0.0, 0.0005, (int(keep.sum()), 3))
    tc = T_RELEASE + f.t[keep]
    run.topics["/mocap/pole"] = _topic(
        "/mocap/pole", tc + 0.004, p=p, q=q, t_capture=tc,
        tracking_valid=np.ones(len(tc), bool),
    )  # fmt: skip
    by_truth = section_prediction(run, truth, None, 0.0)
    by_mocap = section_prediction(run, None, None, 0.0)
    assert by_mocap["reference"] == "mocap"
    a, b = by_mocap["crossing"], by_truth["crossing"]
    assert a["after_release_s"] == pytest.approx(b["after_release_s"], abs=1e-3)
    np.testing.assert_allclose(a["point"], b["point"], atol=1e-3)


def test_no_free_flight_or_no_crossing_says_why():
    s0 = release_state(0.0, 2.0, 0.0, 3.0, 0.0, 0.0, POLE.L)
    run, truth, _ = flight(s0, POLE, offset_m=5.0)  # a catch far above the apex
    sec = section_prediction(run, truth, None, 0.0)
    assert sec["available"] is False and "never came down through" in sec["note"]
    empty = _run({}, POLE)
    assert "not in log" in section_prediction(empty, None, None, 0.0)["note"]
    assert "not in log" in section_prediction(run, None, None, 0.0)["note"]  # no reference


@settings(max_examples=100, deadline=None)
@given(errors=st.lists(st.floats(0.0, 0.1), min_size=1, max_size=30))
def test_within_is_the_longest_lead_after_which_every_error_fits(errors):
    lead = np.linspace(1.0, 0.02, len(errors))
    err = np.asarray(errors)
    out = _within(lead, err)
    for tol, first in out.items():
        ok = err <= float(tol)
        if first is None:
            assert not ok[-1]
        else:
            k = int(np.flatnonzero(lead == first)[0])
            assert ok[k:].all() and (k == 0 or not ok[k - 1])


def test_crossing_interpolates_the_first_downward_pass_after_a_time():
    t = np.linspace(0.0, 2.0, 201)
    z = 1.0 + 5.0 * t - 0.5 * 9.81 * t**2  # up from 1 m, down through 1 m at ~1.02 s
    tip = np.column_stack([t, np.zeros_like(t), z])
    tc, pc, tilt = crossing(t, tip, 1.0, 0.0)
    assert tilt is None  # no axis given
    axis = np.column_stack([np.sin(t), np.zeros_like(t), np.cos(t)])  # tilting at 1 rad/s
    assert crossing(t, tip, 1.0, 0.0, axis)[2] == pytest.approx(math.degrees(tc), abs=0.1)
    assert tc == pytest.approx(2 * 5.0 / 9.81, abs=1e-3) and pc[0] == pytest.approx(tc, abs=1e-9)
    assert crossing(t, tip, 1.0, 1.5) is None  # nothing after 1.5 s
    assert crossing(t, tip, 3.0, 0.0) is None  # never that high
    p = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    n = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])  # either way up: the lower end
    np.testing.assert_allclose(lower_tip(p, n, 0.5)[:, 2], [0.5, 0.5])
    assert LEADS_S == tuple(sorted(LEADS_S, reverse=True))
