"""Estimator accuracy against SITL truth in lockstep (issue 5's accuracy list).

One ``flightstack demo`` (lockstep, seed 1, default noise 1 mm / 0.5 deg,
200 Hz, 30 ms latency; the session's ``demo_run`` of ``tests/conftest.py``) gives
``run.mcap`` (what the flight logged, ``/estimate/pole`` included) and
``sitl.mcap`` (``/truth/pole``, ``/truth/contact``). Checks:

- the estimate the demo flew on, as logged, against the truth at the same sim times;
- a replay of the logged mocap frames, telemetry rates and setpoints through a
  fresh :class:`PoleVehicleEstimator`, tick by tick as the loop fed them, for
  what the log does not hold: the release time in capture time and the
  tip-crossing prediction 0.3 s ahead;
- the same replay with 5 % of the frames dropped and 1 % outliers (bounds x 1.5).
  Replayed rather than flown: the flight's own raw-mocap monitors are not this
  test's subject.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

import runlog
from flightstack.estimation import FREE, EstimatorConfig, PoleVehicleEstimator
from flightstack.mocap import MocapFrame, RigidBodyPose
from planner import frames
from planner.config import PoleConfig, VehicleConfig

pytestmark = pytest.mark.slow

POLE = PoleConfig()
RATES = ("rollspeed", "pitchspeed", "yawspeed")


@pytest.fixture(scope="module")
def demo(demo_run):
    """The session's one plain ``flightstack demo``: lockstep, its default seed 1."""
    assert "sitl started (lockstep, seed 1)" in [text for _, text in demo_run.events("sitl.mcap")]
    return demo_run


class Truth:
    def __init__(self, path: Path):
        pole, contact = [], []
        for topic, _ns, m in runlog.read(path):
            if topic == "/truth/pole":
                pole.append(m)
            elif topic == "/truth/contact":
                contact.append(m)
        self.t = np.array([m["t"] for m in pole])
        self.p = np.array([m["p"] for m in pole])
        self.v = np.array([m["v"] for m in pole])
        self.n = np.array([m["n"] for m in pole])
        self.attached = np.array([m["attached"] for m in pole])
        self.release = next(m["t"] for m in contact if not m["attached"])
        moving = np.linalg.norm(self.v, axis=1) > 1e-9
        after = np.flatnonzero((self.t > self.release) & ~moving)
        self.landing = float(self.t[after[0]]) if after.size else float(self.t[-1])

    def at(self, t: float) -> int | None:
        i = int(np.clip(np.searchsorted(self.t, t), 1, len(self.t) - 1))
        i = i if abs(self.t[i] - t) < abs(self.t[i - 1] - t) else i - 1
        return i if abs(self.t[i] - t) < 1e-6 else None


def _deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1.0, 1.0))))


def _errors(truth: Truth, estimates):
    """(attached tilt errors, free (pos, vel, axis) errors, NIS by mode) of (t, msg)s."""
    att, free, nis = [], [], {"attached": [], "free": []}
    for t, m in estimates:
        i = truth.at(t)
        if i is None:
            continue
        if m["mode"] == "attached" and truth.attached[i]:
            att.append(_deg(m["n"], truth.n[i]))
        elif m["mode"] == FREE and truth.release + 0.05 < t < truth.landing - 0.02:
            dp = np.linalg.norm(np.array(m["p"]) - truth.p[i])
            dv = np.linalg.norm(np.array(m["v"]) - truth.v[i])
            free.append((dp, dv, _deg(m["n"], truth.n[i])))
        if (
            m["nis"] is not None
            and not m["rejected"]
            and (m["mode"] == "attached" or t < truth.landing)
        ):
            nis[m["mode"]].append(m["nis"])
    rms = lambda x: np.sqrt(np.mean(np.square(x), axis=0))  # noqa: E731
    return rms(att), rms(free), {k: np.array(v) for k, v in nis.items()}


def _check_errors(truth: Truth, estimates, factor: float) -> None:
    """Issue 5's bounds times ``factor`` (1.5 with drops and outliers; for the NIS
    band, its half-widths)."""
    tilt, (pos, vel, axis), nis = _errors(truth, estimates)
    assert tilt <= factor * 0.5, tilt
    assert pos <= factor * 0.005 and vel <= factor * 0.05 and axis <= factor * 1.0, (pos, vel, axis)
    # The logged NIS (accepted frames) repeats between frames; each mode's mean must
    # sit in a band that allows for it (half the samples are repeats: 2x the variance).
    # The band is the mean's 99.9 % interval: one run is one draw of the noise, and the
    # attached filter is a little conservative (its NIS mean 4.6-5.0 over seeds 1-6, all
    # but one below 5), so a 95 % band failed one noise stream in three; an innovation
    # covariance 15 % off still falls outside this one.
    for mode, values in nis.items():
        k = len(values) / 2
        lo, hi = chi2.ppf(0.0005, 5 * k) / k, chi2.ppf(0.9995, 5 * k) / k
        lo, hi = 5 - factor * (5 - lo), 5 + factor * (hi - 5)
        assert lo <= np.mean(values) <= hi, (mode, np.mean(values), lo, hi)


def test_logged_estimate_against_truth(demo):
    logged = [(m["t"], m) for _t, m in demo.topics()["/estimate/pole"]]
    _check_errors(Truth(demo.dir / "sitl.mcap"), logged, 1.0)


def test_replay_with_drops_and_outliers(demo):
    """The demo's frames replayed with 5 % dropped and 1 % of the bodies' positions
    outliers (a 0.2 m jump, the SITL's outlier model), seeded."""
    rng = np.random.default_rng(7)

    def degrade(f: MocapFrame) -> MocapFrame | None:
        if rng.random() < 0.05:
            return None
        bodies = dict(f.bodies)
        for name, b in f.bodies.items():
            if rng.random() < 0.01:
                d = rng.normal(size=3)
                bodies[name] = replace(b, p=b.p + 0.2 * d / np.linalg.norm(d))
        return MocapFrame(f.frame_number, f.t_capture, f.t_receive, bodies)

    msgs = []

    def on_tick(est, now):
        _v, p = est.estimate(now)
        if p.valid:
            msgs.append((now, p.message().to_dict()))

    est = _replay(demo, on_tick, degrade)
    _check_errors(Truth(demo.dir / "sitl.mcap"), msgs, 1.5)
    assert est.pole_resets == 0 and est.attached.rejections + est.free.rejections > 0


def _replay(demo, on_tick, degrade=None):
    """Feed the logged frames, rates and setpoints to a new estimator as the loop did
    (``degrade(frame)`` may alter a frame or drop it: None)."""
    topics = demo.topics()
    bodies: dict[int, dict] = {}
    meta: dict[int, tuple[float, float]] = {}
    for topic in ("/mocap/vehicle", "/mocap/pole"):
        for _t, m in topics[topic]:
            bodies.setdefault(m["frame_number"], {})[m["body"]] = RigidBodyPose(
                m["id"], m["body"], np.array(m["p"]), np.array(m["q"]), m["tracking_valid"],
                m["mean_error"],
            )  # fmt: skip
            meta[m["frame_number"]] = (m["t_capture"], m["t_receive"])
    mocap = [
        (meta[k][1], MocapFrame(k, meta[k][0], meta[k][1], bodies[k]))
        for k in sorted(bodies, key=lambda k: (meta[k][1], k))
    ]
    att = [
        (m["time_boot_ms"] / 1000, frames.rates_frd_to_flu([m[k] for k in RATES]))
        for _t, m in topics["/telemetry/ATTITUDE"]
    ]
    est = PoleVehicleEstimator(VehicleConfig(), POLE, EstimatorConfig())
    fi = ai = 0
    for _t, sp in topics["/setpoint"]:
        now = sp["t"]
        while ai < len(att) and att[ai][0] <= now + 1e-9:
            est.set_angular_rate(*att[ai])
            ai += 1
        while fi < len(mocap) and mocap[fi][0] <= now + 1e-9:
            f = mocap[fi][1] if degrade is None else degrade(mocap[fi][1])
            if f is not None:
                est.update_mocap(f)
            fi += 1
        est.estimate(now)
        on_tick(est, now)
        est.set_inputs(now, sp["a_q_sent"], sp["omega_sent"])
    return est


def test_replay_release_and_tip_crossing_prediction(demo):
    truth = Truth(demo.dir / "sitl.mcap")
    i_rel = int(np.searchsorted(truth.t, truth.release))
    s_rel = np.concatenate([truth.p[i_rel], truth.n[i_rel]])
    height = float(s_rel[2] - POLE.L * abs(s_rel[5])) - 0.3  # below the release tip
    z_tip = truth.p[:, 2] - POLE.L * np.abs(truth.n[:, 2])
    j = int(np.flatnonzero((truth.t > truth.release) & (z_tip <= height))[0])
    w = (z_tip[j - 1] - height) / (z_tip[j - 1] - z_tip[j])
    t_cross = truth.t[j - 1] + w * (truth.t[j] - truth.t[j - 1])
    n_c = truth.n[j - 1] + w * (truth.n[j] - truth.n[j - 1])
    p_c = truth.p[j - 1] + w * (truth.p[j] - truth.p[j - 1])
    tip_true = p_c - POLE.L * np.sign(n_c[2]) * n_c / np.linalg.norm(n_c)
    assert t_cross - truth.release > 0.35, "the flight is too short for a 0.3 s look-ahead"
    seen = {}

    def on_tick(est, now):
        est.tip_height = height
        if est.prediction is not None and abs(now - (t_cross - 0.3)) <= 0.005 + 1e-9:
            seen.setdefault("pred", est.prediction)

    est = _replay(demo, on_tick)
    assert est.release_time is not None
    # F_N crosses zero between two frames: the estimate's crossing may land on the
    # frame before the truth's; at most four frames late.
    assert -0.005 - 1e-9 <= est.release_time - truth.release <= 0.02
    pred = seen["pred"]
    assert np.linalg.norm(pred.tip_position - tip_true) <= 0.02
    assert abs(pred.tip_time - t_cross) <= 0.01
