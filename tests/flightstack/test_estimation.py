"""Estimator tests on synthetic data from the planner's models (issue 5).

Truth: ``test_estimation_sim.simulate`` (balance, then a swing that releases the
pole); mocap at 200 Hz, 1 mm / 0.5 deg, 30 ms late, fed in delivery order to
the estimator the way the offboard loop does it (100 Hz ticks: frames that
arrived, then ``estimate(now)``, then ``set_inputs``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.stats import chi2
from test_estimation_sim import Truth, mocap_frames, pole_quat, simulate

from flightstack.estimation import (
    FREE,
    EstimatorConfig,
    PoleEstimateMsg,
    PoleVehicleEstimator,
    VehicleEstimateMsg,
)
from flightstack.estimation.pole_ekf import axis_of, project_unit_axis
from flightstack.estimation.vehicle import lag_rate
from flightstack.mocap import MocapFrame, RigidBodyPose
from planner import models
from planner.config import PoleConfig, VehicleConfig, load_spec
from planner.errors import ConfigError

VEH, POLE = VehicleConfig(), PoleConfig()
G_ACC = models.G
THROW_AT = 2.0


@pytest.fixture(scope="module")
def balance() -> Truth:
    return simulate(VEH, POLE, 2.5, seed=3)


@pytest.fixture(scope="module")
def throw() -> Truth:
    return simulate(VEH, POLE, 3.3, throw_at=THROW_AT, seed=4)


@dataclass
class Run:
    est: PoleVehicleEstimator
    now: np.ndarray
    veh: list
    pole: list
    nis: list  # (t_capture, mode, nis, rejected) of every pole measurement
    modes: list


def run(truth: Truth, frames, cfg: EstimatorConfig | None = None, hook=None) -> Run:
    est = PoleVehicleEstimator(VEH, POLE, cfg or EstimatorConfig())
    fi = 0
    out = Run(est, [], [], [], [], [])
    for k, (_tc, a_q, omega) in enumerate(truth.commands):
        now = k * 0.01
        while fi < len(frames) and frames[fi][0] <= now + 1e-9:
            est.update_mocap(frames[fi][1])
            fi += 1
            f = est.free if est.mode == FREE else est.attached
            if f.nis is not None:
                out.nis.append((est.t_frame, est.mode, f.nis, f.rejected))
        if hook is not None:
            hook(est, now)
        v, p = est.estimate(now)
        out.now.append(now)
        out.veh.append(v)
        out.pole.append(p)
        out.modes.append(p.mode)
        est.set_inputs(now, a_q, omega)
    out.now = np.array(out.now)
    return out


def idx(truth: Truth, t: float) -> int:
    return int(round(t * 1000))


def angle_deg(a, b) -> float:
    c = float(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def nis_band(dof: int, count: int) -> tuple[float, float]:
    """95 % band of the mean of ``count`` independent chi-square(dof) values."""
    return chi2.ppf(0.025, dof * count) / count, chi2.ppf(0.975, dof * count) / count


def attached_errors(truth: Truth, r: Run, t0: float = 0.3, t1: float | None = None):
    tilt = []
    for now, p in zip(r.now, r.pole, strict=True):
        i = idx(truth, now)
        if now < t0 or (t1 is not None and now >= t1) or not truth.attached[i]:
            continue
        tilt.append(angle_deg(p.n, truth.s_p[i, 6:9]))
    return np.sqrt(np.mean(np.square(tilt)))


def free_errors(truth: Truth, r: Run, settle: float = 0.05):
    e = []
    for now, p in zip(r.now, r.pole, strict=True):
        i = idx(truth, now)
        if truth.attached[i] or now < truth.release_time + settle or p.mode != FREE:
            continue
        s = truth.s_p[i]
        e.append(
            (np.linalg.norm(p.p - s[0:3]), np.linalg.norm(p.v - s[3:6]), angle_deg(p.n, s[6:9]))
        )
    return np.sqrt(np.mean(np.square(e), axis=0))


# --------------------------------------------------------------------------- accuracy


def test_attached_tilt_accuracy_and_nis(balance):
    r = run(balance, mocap_frames(balance, seed=11))
    assert attached_errors(balance, r) <= 0.5
    nis = np.array([n for t, m, n, rej in r.nis if t > 0.3])
    lo, hi = nis_band(5, len(nis))
    assert lo <= nis.mean() <= hi, (nis.mean(), lo, hi)


def test_vehicle_latency_compensated(throw):
    frames = mocap_frames(throw, seed=12)
    r = run(throw, frames)
    err_now, err_stale = [], []
    for now, v in zip(r.now, r.veh, strict=True):
        if now < 0.3:
            continue
        i = idx(throw, now)
        err_now.append(np.linalg.norm(v.p - throw.p_q[i]))
        j = idx(throw, now - 0.03)
        err_stale.append(np.linalg.norm(throw.p_q[j] - throw.p_q[i]))
    # The vehicle moves ~6 cm per 30 ms in the swing: compensation must beat staleness.
    assert np.sqrt(np.mean(np.square(err_now))) <= 0.003
    assert np.sqrt(np.mean(np.square(err_now))) < 0.3 * np.sqrt(np.mean(np.square(err_stale)))


def test_free_accuracy_release_and_nis(throw):
    r = run(throw, mocap_frames(throw, seed=13))
    pos, vel, axis = free_errors(throw, r)
    assert pos <= 0.005 and vel <= 0.05 and axis <= 1.0, (pos, vel, axis)
    assert attached_errors(throw, r) <= 0.5
    # release detected within a few frames of the truth (capture time)
    assert r.est.release_time is not None
    assert 0.0 <= r.est.release_time - throw.release_time <= 0.02
    nis = np.array([n for t, m, n, rej in r.nis if m == FREE and t > throw.release_time + 0.05])
    lo, hi = nis_band(5, len(nis))
    assert lo <= nis.mean() <= hi, (nis.mean(), lo, hi)


def test_release_state_continuous(throw):
    r = run(throw, mocap_frames(throw, seed=14))
    k = next(i for i, m in enumerate(r.modes) if m == FREE)
    a, b = r.pole[k - 1], r.pole[k]
    ia, ib = idx(throw, r.now[k - 1]), idx(throw, r.now[k])
    dp_true = throw.s_p[ib, 0:3] - throw.s_p[ia, 0:3]
    dv_true = throw.s_p[ib, 3:6] - throw.s_p[ia, 3:6]
    assert np.linalg.norm((b.p - a.p) - dp_true) < 0.005
    assert np.linalg.norm((b.v - a.v) - dv_true) < 0.1
    assert angle_deg(b.n, a.n) < 2.0 + angle_deg(throw.s_p[ib, 6:9], throw.s_p[ia, 6:9])


def _tip_crossing(truth: Truth, height: float) -> tuple[float, np.ndarray]:
    s = truth.s_p
    z_tip = s[:, 2] - POLE.L * np.abs(s[:, 8])
    after = np.flatnonzero(~truth.attached)
    i0 = after[0]
    below = np.flatnonzero((z_tip[i0:-1] > height) & (z_tip[i0 + 1 :] <= height))
    j = i0 + int(below[0])
    w = (z_tip[j] - height) / (z_tip[j] - z_tip[j + 1])
    sj = s[j] + w * (s[j + 1] - s[j])
    n = sj[6:9] / np.linalg.norm(sj[6:9])
    tip = sj[0:3] - POLE.L * n if n[2] >= 0 else sj[0:3] + POLE.L * n
    return truth.t[j] + w * 1e-3, tip


@pytest.mark.parametrize("degraded", [False, True])
def test_tip_crossing_predicted_early(throw, degraded):
    height = float(throw.s_p[idx(throw, throw.release_time), 2]) - 0.5
    t_cross, tip_true = _tip_crossing(throw, height)
    assert t_cross - throw.release_time > 0.35  # the test needs 0.3 s of look-ahead
    seen = {}

    def hook(est, now):
        est.tip_height = height
        if est.prediction is not None and abs(now - (t_cross - 0.3)) < 0.006:
            seen["pred"] = est.prediction

    frames = mocap_frames(throw, seed=15, drop=0.05 if degraded else 0.0,
                          outliers=0.01 if degraded else 0.0)  # fmt: skip
    run(throw, frames, hook=hook)
    pred = seen["pred"]
    tol = 0.02 * (1.5 if degraded else 1.0)
    assert np.linalg.norm(pred.tip_position - tip_true) <= tol
    assert abs(pred.tip_time - t_cross) <= 0.01


def test_degraded_frames_within_1_5x(throw, balance):
    frames = mocap_frames(throw, seed=16, drop=0.05, outliers=0.01)
    r = run(throw, frames)
    pos, vel, axis = free_errors(throw, r)
    assert pos <= 1.5 * 0.005 and vel <= 1.5 * 0.05 and axis <= 1.5 * 1.0, (pos, vel, axis)
    assert attached_errors(throw, r) <= 1.5 * 0.5
    rb = run(balance, mocap_frames(balance, seed=17, drop=0.05, outliers=0.01))
    assert attached_errors(balance, rb) <= 1.5 * 0.5
    assert any(rej for *_x, rej in rb.nis)  # outliers were seen and rejected
    assert rb.est.pole_resets == 0


# --------------------------------------------------------------------------- consistency


def test_free_nees_consistent(throw):
    """NEES in the 10-D tangent space (pinv of the rank-10 P): not overconfident.

    The synthetic truth has no process noise while Q > 0 (it covers the SITL's
    unmodelled effects), so the filter is pessimistic by design (mean NEES ~4
    of 10 here); it must never be overconfident (> 1.5 x dof, successive errors
    being correlated) nor uselessly pessimistic (< 0.2 x dof).
    """
    r = run(throw, mocap_frames(throw, seed=18))
    nees = []
    for now, p in zip(r.now, r.pole, strict=True):
        i = idx(throw, now)
        if throw.attached[i] or now < throw.release_time + 0.05:
            continue
        e = p.s_p - throw.s_p[i]
        nees.append(float(e @ np.linalg.pinv(p.cov, rcond=1e-9, hermitian=True) @ e))
        assert np.linalg.matrix_rank(p.cov, tol=1e-14) == 10
    assert 2.0 <= np.mean(nees) <= 15.0, np.mean(nees)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_unit_norm_projection(seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=12)
    A = rng.normal(size=(12, 12))
    P = A @ A.T
    x1, P1 = project_unit_axis(x, P)
    n, om = x1[6:9], x1[9:12]
    assert abs(np.linalg.norm(n) - 1) < 1e-12 and abs(n @ om) < 1e-9
    assert np.linalg.norm(P1[6:9, 6:9] @ n) < 1e-9 * np.linalg.norm(P1)  # no radial variance
    assert np.min(np.linalg.eigvalsh(P1)) > -1e-9 * np.linalg.norm(P1)
    x2, P2 = project_unit_axis(x1, P1)  # a projection: twice is once
    np.testing.assert_allclose(x2, x1, atol=1e-12)
    np.testing.assert_allclose(P2, P1, atol=1e-9 * np.linalg.norm(P1))


def test_unit_norm_kept_in_flight(throw):
    r = run(throw, mocap_frames(throw, seed=19))
    free = [p for p in r.pole if p.mode == FREE]
    assert len(free) > 50
    for p in free:
        assert abs(np.linalg.norm(p.n) - 1) < 1e-9 and abs(p.n @ p.omega) < 1e-9


# --------------------------------------------------------------------------- gating, reset


def _shifted(frames, t0: float, t1: float, offset: float, body: str = "pole"):
    out = []
    for t_del, f in frames:
        if t0 <= f.t_capture < t1:
            pb = f.bodies[body]
            bodies = dict(f.bodies)
            bodies[body] = replace(pb, p=pb.p + np.array([offset, 0, 0]))
            f = MocapFrame(f.frame_number, f.t_capture, f.t_receive, bodies)
        out.append((t_del, f))
    return out


def test_single_outlier_rejected(balance):
    frames = mocap_frames(balance, seed=20)
    t_out = float(frames[200][1].t_capture)
    r = run(balance, _shifted(frames, t_out, t_out + 1e-4, 0.2))
    hit = [x for x in r.nis if abs(x[0] - t_out) < 1e-9]
    assert hit and hit[0][3] and hit[0][2] > chi2.ppf(0.9999, 5)
    assert attached_errors(balance, r) <= 0.5
    assert not r.est.diverged and r.est.pole_resets == 0


def test_reset_after_n_rejections_flags_divergence(balance):
    frames = mocap_frames(balance, seed=21)
    # release_gap out of reach: a 0.3 m shift would otherwise read as "pole left"
    cfg = EstimatorConfig(reset_after=6, release_gap=1.0)
    t0 = 1.0
    flags = []

    def hook(est, now):
        flags.append((now, bool(est.diverged), est.diverged.reason))

    r = run(balance, _shifted(frames, t0, 10.0, 0.3), cfg, hook=hook)
    assert r.est.pole_resets >= 1
    # rejected for exactly reset_after frames, then restarted from the measurement
    rej = [x for x in r.nis if x[0] >= t0][: cfg.reset_after]
    assert all(x[3] for x in rej)
    diverged = [f for f in flags if f[1]]
    assert diverged and "reset" in diverged[0][2]
    assert diverged[0][0] - t0 < 0.03 + cfg.reset_after * 0.005 + 0.02
    events = [e.message for e in r.est.pop_events()]
    assert any("reset" in m for m in events)


def test_vehicle_reset_reason_and_log_name_the_rejected_frames(balance):
    """A vehicle body that jumps 0.3 m is rejected ``reset_after`` times, then the
    filter restarts; the divergence reason gives those frames' NIS range against the
    gate, and the logged estimate counts the rejections (read offline after an abort)."""
    frames = mocap_frames(balance, seed=23)
    cfg = EstimatorConfig(reset_after=5, release_gap=1.0)
    t0 = 1.0
    flags, gate = [], []

    def hook(est, now):
        flags.append(est.diverged.reason)
        gate.append((est.vehicle.nis, est.vehicle.frames_rejected))

    r = run(balance, _shifted(frames, t0, 10.0, 0.3, body="vehicle"), cfg, hook=hook)
    logged = [v.message(*g).to_dict() for v, g in zip(r.veh, gate, strict=True)]
    vf = r.est.vehicle
    assert vf.resets >= 1 and vf.frames_rejected >= cfg.reset_after
    lo, hi = vf.last_reset_nis
    assert vf.gate < lo <= hi  # every frame of the run was beyond the gate
    reason = next(f for f in flags if f.startswith("vehicle"))
    assert f"NIS {lo:.1f}-{hi:.1f}, gate {vf.gate:.1f}" in reason
    jsonschema.validate(logged[-1], VehicleEstimateMsg.json_schema())
    counts = [d["frames_rejected"] for d in logged]
    assert counts[0] == 0 and counts[-1] == vf.frames_rejected
    assert all(b >= a for a, b in zip(counts, counts[1:], strict=False))
    assert max(d["nis"] or 0.0 for d in logged) > vf.gate


# --------------------------------------------------------------------------- messages, config


def test_messages_match_schema(throw):
    r = run(throw, mocap_frames(throw, seed=22))
    for p in (r.pole[50], next(p for p in r.pole if p.mode == FREE)):
        d = p.message().to_dict()
        assert list(d) == ["t", "mode", "p", "v", "n", "omega", "a", "b", "a_dot", "b_dot",
                           "cov_diag", "nis", "rejected"]  # fmt: skip
        jsonschema.validate(d, PoleEstimateMsg.json_schema())
        assert d["mode"] in ("attached", "free")
    d = r.veh[50].message().to_dict()
    jsonschema.validate(d, VehicleEstimateMsg.json_schema())
    assert len(d["q"]) == 4 and abs(np.linalg.norm(d["q"]) - 1) < 1e-9


def test_missing_bodies_and_out_of_order(balance):
    frames = mocap_frames(balance, seed=23)
    est = PoleVehicleEstimator(VEH, POLE, EstimatorConfig())
    bad = RigidBodyPose(2, "pole", np.zeros(3), np.array([1.0, 0, 0, 0]), False, 0.0)
    for k, (_t, f) in enumerate(frames[:100]):
        if k % 3 == 0:
            f = MocapFrame(f.frame_number, f.t_capture, f.t_receive, {**f.bodies, "pole": bad})
        est.update_mocap(f)
    est.update_mocap(frames[50][1])  # old frame
    assert est.frames_out_of_order == 1 and est.frames_without_pole == 34
    v, p = est.estimate(frames[99][1].t_capture + 0.03)
    assert p.valid and v.valid and np.all(np.isfinite(p.s_p))


def test_config_errors_name_the_field(tmp_path):
    f = tmp_path / "est.toml"
    f.write_text("gate_probability = 1.5\n")
    with pytest.raises(ConfigError, match="gate_probability"):
        load_spec(EstimatorConfig, f)
    f.write_text('pole_body = "vehicle"\n')
    with pytest.raises(ConfigError, match="pole_body"):
        load_spec(EstimatorConfig, f)


# --------------------------------------------------------------------------- ground


def _static_frames(p_pole, n_pole, p_veh, duration: float, seed: int, flat: bool = False):
    """Frames of a vehicle at rest and a pole that falls from its pose at t = 0 onto
    the ground (free flight (16), (22), (25) until its lowest point reaches z = 0)
    and then rests there; ``flat``: it then lies flat, axis reversed, as the SITL's
    pole does (sitl/world.py)."""
    rng = np.random.default_rng(seed)
    s0 = np.concatenate([p_pole, np.zeros(3), n_pole / np.linalg.norm(n_pole), np.zeros(3)])

    def f(_t, s):
        return models.pole_free_flight(s, POLE.L, POLE.mass, POLE.c_z, POLE.c_xy, POLE.c_rot)

    def ground(_t, s):
        return s[2] - POLE.L * abs(s[8])

    ground.terminal = True
    sol = solve_ivp(f, (0, duration), s0, events=ground, dense_output=True, rtol=1e-9)
    t_land = float(sol.t_events[0][0]) if sol.t_events[0].size else 0.0
    s_land = sol.sol(t_land) if t_land > 0 else s0
    if flat:
        n_flat = -np.array([s_land[6], s_land[7], 0.0])
        s_land = np.concatenate(
            [[s_land[0], s_land[1], 0.0], np.zeros(3), n_flat / np.linalg.norm(n_flat), np.zeros(3)]
        )
    out = []
    q_veh = np.array([1.0, 0, 0, 0])
    for k in range(int(duration * 200)):
        t = k / 200
        s = sol.sol(t) if t < t_land else s_land
        bodies = {
            "vehicle": RigidBodyPose(1, "vehicle", p_veh + rng.normal(0, 1e-3, 3), q_veh, True, 0),
            "pole": RigidBodyPose(
                2, "pole", s[0:3] + rng.normal(0, 1e-3, 3), pole_quat(s[6:9], rng), True, 0
            ),
        }
        out.append(MocapFrame(k, t, t + 0.03, bodies))
    return out, t_land


def test_pole_lying_on_the_ground_is_free_at_rest():
    """start = ground: the pole lies beside the vehicle; no attached mode, no resets."""
    frames, _ = _static_frames(np.array([0.5, 0.3, 0.0]), np.array([1.0, 0.2, 0.0]),
                               np.array([0.0, 0.0, 0.0]), 1.5, seed=30)  # fmt: skip
    est = PoleVehicleEstimator(VEH, POLE, EstimatorConfig())
    for f in frames:
        est.update_mocap(f)
        assert not est.diverged, est.diverged.reason
    _v, p = est.estimate(frames[-1].t_capture + 0.03)
    assert p.mode == FREE and est.free.resting and est.pole_resets == 0
    assert np.linalg.norm(p.p - [0.5, 0.3, 0.0]) < 0.003
    assert np.allclose(p.v, 0) and np.allclose(p.omega, 0)


@pytest.mark.parametrize("flat", [False, True])
def test_pole_falling_to_the_ground_comes_to_rest(flat):
    frames, t_land = _static_frames(np.array([0.0, 0.0, 1.2]), np.array([0.3, 0.0, 1.0]),
                                    np.array([2.0, 0.0, 0.0]), 2.0, seed=31, flat=flat)  # fmt: skip
    assert 0.2 < t_land < 0.6
    est = PoleVehicleEstimator(VEH, POLE, EstimatorConfig())
    rest_at = None
    for f in frames:
        est.update_mocap(f)
        if rest_at is None and est.free.resting:
            rest_at = f.t_capture
    assert est.mode == FREE and rest_at is not None
    assert abs(rest_at - t_land) < 0.03
    assert est.pole_resets == 0 and not est.diverged
    assert any("rest" in e.message for e in est.pop_events())
    _v, p = est.estimate(frames[-1].t_capture + 0.03)
    last = frames[-1].bodies["pole"]
    assert np.linalg.norm(p.p - last.p) < 0.005 and p.n @ axis_of(last.q) > 0.999


@pytest.mark.parametrize("mismatch", [0.95, 1.1])
def test_thrust_mismatch_estimated_and_release_detected(mismatch):
    """The vehicle really makes ``mismatch`` x the commanded thrust (the SITL's
    thrust_mismatch): the thrust scale k absorbs it, release and accuracy hold."""
    truth = simulate(VEH, POLE, 3.3, throw_at=THROW_AT, seed=4, thrust_mismatch=mismatch)
    r = run(truth, mocap_frames(truth, seed=24))
    assert abs(r.est.vehicle.kf.x[6] - mismatch) < 0.01
    assert 0.0 <= r.est.release_time - truth.release_time <= 0.02
    pos, vel, axis = free_errors(truth, r)
    assert pos <= 0.005 and vel <= 0.05 and axis <= 1.0, (pos, vel, axis)
    assert attached_errors(truth, r) <= 0.5


def test_stale_estimate_counts_as_diverged(balance):
    frames = mocap_frames(balance, seed=25)
    est = PoleVehicleEstimator(VEH, POLE, EstimatorConfig(max_extrapolation=0.1))
    for _t, f in frames[:100]:
        est.update_mocap(f)
    t_last = frames[99][1].t_capture
    est.estimate(t_last + 0.05)
    assert not est.diverged
    est.estimate(t_last + 0.15)  # no frame for 0.15 s
    assert est.diverged and "no accepted pole frame" in est.diverged.reason


def test_vehicle_standing_on_the_ground():
    """start = ground: disarmed, idle thrust commanded; the ground holds the vehicle."""
    frames, _ = _static_frames(np.array([0.5, 0.3, 0.0]), np.array([1.0, 0.2, 0.0]),
                               np.array([0.0, 0.0, 0.03]), 1.0, seed=32)  # fmt: skip
    est = PoleVehicleEstimator(VEH, POLE, EstimatorConfig())
    for k, f in enumerate(frames):
        if k % 2 == 0:
            est.set_inputs(f.t_capture, 0.5, np.zeros(3))
        est.update_mocap(f)
    v, _p = est.estimate(frames[-1].t_capture + 0.03)
    assert est.vehicle.frames_rejected == 0 and est.vehicle.resets == 0 and not est.diverged
    assert np.linalg.norm(v.p - [0.0, 0.0, 0.03]) < 0.002 and np.linalg.norm(v.v) < 0.01
    assert abs(v.thrust_scale - 1.0) < 1e-3  # nothing to learn on the ground


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.floats(-10, 10), min_size=6, max_size=6),
    st.floats(0.0005, 0.05),
    st.floats(0.0005, 0.05),
)
def test_rate_loop_model(ws, h1, h2):
    """lag_rate: approaches the command without overshoot, acceleration-limited,
    and splitting a step changes nothing (it is the exact solution)."""
    w, w_cmd = np.array(ws[:3]), np.array(ws[3:])
    tau, amax = VEH.rate_tau, VEH.ang_accel_max
    w1 = lag_rate(w, w_cmd, h1, tau, amax)
    assert np.all(np.abs(w1 - w) <= amax * h1 + 1e-9)
    assert np.all((w1 - w) * (w_cmd - w) >= -1e-12)  # toward the command
    assert np.all(np.abs(w_cmd - w1) <= np.abs(w_cmd - w) + 1e-12)  # no overshoot
    two = lag_rate(w1, w_cmd, h2, tau, amax)
    np.testing.assert_allclose(two, lag_rate(w, w_cmd, h1 + h2, tau, amax), atol=1e-9)


def test_telemetry_rate_resets_the_rate_loop(balance):
    frames = mocap_frames(balance, seed=26)
    est = PoleVehicleEstimator(VEH, POLE, EstimatorConfig())
    for _t, f in frames[:40]:
        est.update_mocap(f)
    t = frames[39][1].t_capture
    est.set_inputs(t, G_ACC, np.zeros(3))
    # within RATE_MISMATCH of the loop's state: the commands stay in force
    est.set_angular_rate(t + 0.01, [0.2, -0.1, 0.05])
    v, _p = est.estimate(t + 0.01)
    np.testing.assert_allclose(v.omega, [0.2, -0.1, 0.05])
    v2, _p = est.estimate(t + 0.03)  # decays toward the zero command through the loop
    assert np.all(np.abs(v2.omega) < np.abs([0.2, -0.1, 0.05]))
    assert np.all(v2.omega * np.array([0.2, -0.1, 0.05]) > 0)


def test_rate_held_while_telemetry_disowns_the_commands(balance):
    """The autopilot flies its own mode (commands ignored): the telemetry rate holds."""
    frames = mocap_frames(balance, seed=27)
    est = PoleVehicleEstimator(VEH, POLE, EstimatorConfig())
    w_tel = np.array([0.0, 1.0, 0.0])
    for k, (_t, f) in enumerate(frames[:60]):
        t = f.t_capture
        if k % 2 == 0:
            est.set_inputs(t, G_ACC, np.zeros(3))
        if k % 4 == 0:
            est.set_angular_rate(t, w_tel)
        est.update_mocap(f)
    v, _p = est.estimate(frames[59][1].t_capture + 0.015)
    np.testing.assert_allclose(v.omega, w_tel, atol=1e-9)


def test_prediction_recomputed_at_50_hz_in_free_flight(throw):
    times = []

    def hook(est, now):
        if est.prediction is not None and (not times or times[-1] != est.prediction.t):
            times.append(est.prediction.t)

    run(throw, mocap_frames(throw, seed=28), hook=hook)
    assert len(times) > 20
    assert np.max(np.diff(times)) <= 1 / 50 + 1e-9


def test_false_release_is_undone(balance):
    """A force trigger set above hover (F_N / m_p ~ g while balancing) fires while
    the pole sits in its cup: the likelihood test must give the release back."""
    r = run(balance, mocap_frames(balance, seed=29), EstimatorConfig(release_force=9.9))
    events = [e.message for e in r.est.pop_events()]
    assert any(m.startswith("pole released") for m in events)
    assert any(m.startswith("release undone") for m in events)
    assert r.est.pole_resets == 0
    assert attached_errors(balance, r) <= 0.5  # the attached filter ran on throughout


def test_outlier_in_the_first_frame_does_not_free_the_pole(balance):
    frames = mocap_frames(balance, seed=33)
    r = run(balance, _shifted(frames, 0.0, 1e-4, 0.2))  # the very first frame is an outlier
    assert all(m == "attached" for m in r.modes)
    assert attached_errors(balance, r) <= 0.5


GAP = 0.6  # s without frames (the throw truth ends 0.8 s after the release)


def test_long_gap_after_release_stays_finite(throw):
    """Regression: the frames stop right after a force-triggered release (an abort's
    blocking land command, link loss) while the commands swing hard; the first
    frame ``GAP`` s later must not carry the dropped attached hypothesis through that
    gap into the model's singularity (NaN, filter error)."""
    frames = mocap_frames(throw, seed=41)
    est = PoleVehicleEstimator(VEH, POLE, EstimatorConfig())
    t_gap = None
    fi = 0
    for k, (_tc, a_q, omega) in enumerate(throw.commands):
        now = k * 0.01
        while fi < len(frames) and frames[fi][0] <= now + 1e-9:
            tc = frames[fi][1].t_capture
            if t_gap is None or not t_gap < tc < t_gap + GAP:
                est.update_mocap(frames[fi][1])
            fi += 1
        if t_gap is None and est.mode == FREE:
            t_gap = est.t_frame
            assert est._validating  # the attached hypothesis is still being scored
        if t_gap is not None and t_gap < now < t_gap + GAP:
            a_q, omega = 2.0 * G_ACC, np.array([10.0, -10.0, 0.0])  # the autopilot's own
        else:
            veh, pole = est.estimate(now)
            if pole.valid:
                assert np.all(np.isfinite(pole.s_p)) and np.all(np.isfinite(veh.p))
            assert np.all(np.isfinite(est.attached.x)) and np.all(np.isfinite(est.attached.P))
        est.set_inputs(now, a_q, omega)
    assert t_gap is not None and est.t_frame > t_gap + GAP
    assert est.mode == FREE


def test_attached_prediction_through_a_long_silence_stays_finite(balance):
    """Frames stop while attached and the commands swing hard: estimate(now) carries
    the attached model on and on; it must stay in its domain (|(a, b)| < L), finite."""
    frames = [f for f in mocap_frames(balance, seed=43) if f[1].t_capture < 1.0]
    est = PoleVehicleEstimator(VEH, POLE, EstimatorConfig())
    fi = 0
    for k, (_tc, a_q, omega) in enumerate(balance.commands):
        now = k * 0.01
        while fi < len(frames) and frames[fi][0] <= now + 1e-9:
            est.update_mocap(frames[fi][1])
            fi += 1
        veh, pole = est.estimate(now)
        if pole.valid:
            assert np.all(np.isfinite(pole.s_p)) and np.all(np.isfinite(pole.cov))
            assert pole.mode == "attached" and np.hypot(*pole.ab[0:2]) < POLE.L
        if now > 1.05:
            a_q, omega = 2.0 * G_ACC, np.array([10.0, -10.0, 0.0])
        est.set_inputs(now, a_q, omega)
    assert pole.valid and est.t_frame < 1.0


def test_compiled_steps_cached_and_equal_to_the_vm(tmp_path, monkeypatch):
    """The compiled step is CasADi's own function (same outputs as its VM), built once
    into the cache and loaded from there; a damaged cache file is rebuilt."""
    import casadi as ca

    from flightstack.estimation import pole_ekf

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    x = ca.SX.sym("x", 4)
    out = [ca.sin(x) * x[0], ca.jacobian(ca.exp(x) * x[1], x)]
    vm = ca.Function("cache_probe", [x], out)
    arg = np.array([0.3, -0.2, 1.1, 0.05])
    want = [np.asarray(v) for v in vm(arg)]
    for _ in range(2):
        fn = pole_ekf._function("cache_probe", [x], out, jit=True)
        for got, w in zip(fn(arg), want, strict=True):
            np.testing.assert_allclose(np.asarray(got), w, rtol=1e-14, atol=1e-15)
    cache = tmp_path / "pole-acrobatics" / "casadi"
    assert len(list(cache.glob("cache_probe-*.so"))) == 1 and not list(cache.glob("*.c"))
    # a damaged file where another function's library goes: compiled again, not used
    out2 = [ca.cos(x) * x[2]]
    lib = pole_ekf._CACHE.library_path(ca.Function("cache_probe2", [x], out2))[1]
    lib.write_bytes(b"not a shared library")
    fn = pole_ekf._function("cache_probe2", [x], out2, jit=True)
    np.testing.assert_allclose(np.asarray(fn(arg)).ravel(), np.cos(arg) * arg[2], rtol=1e-14)
    assert lib.stat().st_size > 100


def test_compiled_free_covariance_step_equals_the_numpy_one():
    """The free EKF's compiled predict step (state, Phi P Phi^T + Q) is the numpy one."""
    from flightstack.estimation.pole_ekf import FreePoleEKF

    f = FreePoleEKF(POLE, EstimatorConfig())
    assert f._predict is not None
    rng = np.random.default_rng(7)
    for _ in range(20):
        n = rng.normal(size=3)
        x = np.concatenate([rng.normal(size=3), rng.normal(0, 3, 3), n / np.linalg.norm(n)])
        x = np.concatenate([x, rng.normal(0, 5, 3)])
        M = rng.normal(size=(12, 12))
        P = M @ M.T * 1e-3
        h = float(rng.uniform(1e-4, 0.01))
        x1, P1 = f.step(x, P, h)
        compiled, f._predict = f._predict, None
        x2, P2 = f.step(x, P, h)
        f._predict = compiled
        np.testing.assert_allclose(x1, x2, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(P1, P2, rtol=1e-10, atol=1e-14)
        assert abs(np.linalg.norm(x1[6:9]) - 1.0) < 1e-12 and abs(x1[6:9] @ x1[9:12]) < 1e-12


def test_first_compile_notice_is_about_the_estimator(tmp_path, monkeypatch):
    """`fly` warns of the first compilation until the estimator's steps are cached;
    the SITL's steps (``demo`` starts the SITL first) do not count."""
    from flightstack.commands.fly import _first_compile

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    cache = tmp_path / "pole-acrobatics" / "casadi"
    assert _first_compile()
    cache.mkdir(parents=True, exist_ok=True)
    (cache / "sitl_vehicle_step-0123456789abcdef.so").write_bytes(b"x")
    assert _first_compile()
    (cache / "frame_attached-0123456789abcdef.so").write_bytes(b"x")
    assert not _first_compile()


# --------------------------------------------------------------------------- catching


def _caught_frames(dx: float, duration: float = 0.5, seed: int = 40):
    """A vehicle hovering still at 1.5 m and a pole falling onto it from 0.3 m above
    its cup, tilted a little: ``dx`` = 0 it comes down into the cup and sits there
    (the SITL's catch: it moves with the vehicle), else it falls past."""
    rng = np.random.default_rng(seed)
    p_veh = np.array([0.0, 0.0, 1.5])
    n0 = np.array([0.05, 0.0, 1.0]) / np.linalg.norm([0.05, 0.0, 1.0])
    s0 = np.concatenate([p_veh + [dx, 0.0, 0.3] + POLE.L * n0, np.zeros(3), n0, np.zeros(3)])

    def f(_t, s):
        return models.pole_free_flight(s, POLE.L, POLE.mass, POLE.c_z, POLE.c_xy, POLE.c_rot)

    def into_cup(_t, s):
        return s[2] - POLE.L * abs(s[8]) - p_veh[2]

    into_cup.terminal = True
    sol = solve_ivp(f, (0, duration), s0, events=into_cup, dense_output=True, rtol=1e-9)
    t_catch = float(sol.t_events[0][0]) if dx == 0.0 else math.inf
    out = []
    for k in range(int(duration * 200)):
        t = k / 200
        if t < min(t_catch, sol.t[-1]):
            s = sol.sol(t)
            p, n = s[0:3], s[6:9]
        elif dx == 0.0:
            p, n = p_veh + POLE.L * n0, n0  # in the cup, still
        else:  # past the cup: the rest of the fall (0.5 s: above the ground still)
            p = s0[0:3] - [0.0, 0.0, 0.5 * G_ACC * t * t]
            n = n0
        bodies = {
            "vehicle": RigidBodyPose(1, "vehicle", p_veh + rng.normal(0, 1e-3, 3),
                                     np.array([1.0, 0, 0, 0]), True, 0),
            "pole": RigidBodyPose(2, "pole", p + rng.normal(0, 1e-3, 3), pole_quat(n, rng),
                                  True, 0),
        }  # fmt: skip
        out.append(MocapFrame(k, t, t + 0.03, bodies))
    return out, t_catch


@pytest.mark.parametrize("dx", [0.0, 0.1])
def test_a_free_pole_that_comes_down_into_our_cup_is_attached_again(dx):
    """Free from its first frames (clear of the cup), the pole comes down into it: the
    estimator switches to attached a few frames later, with the deflection it sees;
    one that falls 10 cm beside the cup stays free."""
    frames, t_catch = _caught_frames(dx)
    est = PoleVehicleEstimator(VEH, POLE, EstimatorConfig())
    modes = []
    for f in frames:
        est.update_mocap(f)
        modes.append((f.t_capture, est.mode))
    assert modes[10][1] == FREE  # it started free, above the cup
    if dx:
        assert all(m == FREE for _, m in modes[10:]) and est.pole_resets == 0
        return
    t_att = next(t for t, m in modes if m == "attached" and t > 0.05)
    # release_gap_frames frames at 200 Hz with the end within release_gap: from a few
    # ms before the contact (the last 4 cm of a 2.4 m/s fall) to a few after it
    assert t_catch - 0.02 <= t_att <= t_catch + 0.03
    assert all(m == "attached" for t, m in modes if t >= t_att)
    assert any("pole caught" in e.message for e in est.pop_events())
    _v, p = est.estimate(frames[-1].t_capture + 0.03)
    assert p.mode == "attached" and est.pole_resets == 0
    np.testing.assert_allclose(p.ab[0:2], POLE.L * np.array([0.05, 0.0]) / np.hypot(0.05, 1.0),
                               atol=0.004)  # fmt: skip
