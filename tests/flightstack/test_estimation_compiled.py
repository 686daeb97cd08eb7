"""The estimator's compiled path (``[estimator] jit``) against its Python/numpy path.

Both run the same synthetic flight (balance, throw, release, free flight and the
pole's landing; 200 Hz mocap with drops and outliers, telemetry body rates, the
autopilot disowning the commands for a while): every estimate, every NIS and every
event must agree to rounding, so the compiled functions are the methods they
replace, not an approximation of them.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_estimation_sim import mocap_frames, simulate

from flightstack.estimation import EstimatorConfig, PoleVehicleEstimator
from flightstack.mocap import MocapFrame
from planner.config import PoleConfig, VehicleConfig

VEH, POLE = VehicleConfig(), PoleConfig()


def _fly(truth, frames, cfg: EstimatorConfig):
    est = PoleVehicleEstimator(VEH, POLE, cfg)
    out = []
    fi = 0
    for k, (_tc, a_q, omega) in enumerate(truth.commands):
        now = k * 0.01
        while fi < len(frames) and frames[fi][0] <= now + 1e-9:
            est.update_mocap(frames[fi][1])
            fi += 1
            f = est.free if est.mode == "free" else est.attached
            out.append(("nis", est.mode, f.nis, f.rejected, est.vehicle.nis))
        if k % 3 == 0:  # telemetry: the command, a little off (resets the rate loop)
            w = np.asarray(omega) + 0.05 * np.sin(k)
            if 80 <= k < 100:  # the autopilot flies its own rates: commands disowned
                w = w + 1.0
            est.set_angular_rate(now - 0.004, w)
        v, p = est.estimate(now)
        out.append(("est", v, p))
        est.set_inputs(now, a_q, omega)
    return est, out


@pytest.fixture(scope="module")
def flights():
    truth = simulate(VEH, POLE, 3.3, throw_at=2.0, seed=4)
    frames = mocap_frames(truth, drop=0.05, outliers=0.01, seed=51)
    ref = _fly(truth, frames, EstimatorConfig(jit=False))
    fast = _fly(truth, frames, EstimatorConfig(jit=True))
    return ref, fast


def test_compiled_path_is_the_python_path(flights):
    (est_ref, ref), (est_fast, fast) = flights
    assert est_fast.vehicle._fast and not est_ref.vehicle._fast
    assert len(ref) == len(fast)
    modes = set()
    for a, b in zip(ref, fast, strict=True):
        assert a[0] == b[0]
        if a[0] == "nis":
            assert a[1:2] == b[1:2] and a[3] == b[3]
            for x, y in ((a[2], b[2]), (a[4], b[4])):
                assert (x is None) == (y is None)
                if x is not None:
                    assert abs(x - y) <= 1e-7 * max(1.0, abs(x))
            continue
        (va, pa), (vb, pb) = a[1:], b[1:]
        assert va.valid == vb.valid and pa.valid == pb.valid and pa.mode == pb.mode
        if not va.valid:
            continue
        for f in ("p", "v", "q", "omega", "acc"):
            np.testing.assert_allclose(getattr(vb, f), getattr(va, f), rtol=0, atol=1e-9)
        np.testing.assert_allclose(vb.cov, va.cov, rtol=1e-7, atol=1e-15)
        assert abs(vb.thrust_scale - va.thrust_scale) < 1e-9
        if pa.valid:
            modes.add(pa.mode)
            np.testing.assert_allclose(pb.s_p, pa.s_p, rtol=0, atol=1e-9)
            np.testing.assert_allclose(pb.cov, pa.cov, rtol=1e-6, atol=1e-15)
            assert (pa.ab is None) == (pb.ab is None)
    assert modes == {"attached", "free"}
    assert est_ref.release_time == est_fast.release_time is not None
    assert [e.message for e in est_ref.pop_events()] == [e.message for e in est_fast.pop_events()]
    assert est_ref.vehicle.frames_rejected == est_fast.vehicle.frames_rejected > 0
    assert est_ref.free.resting == est_fast.free.resting


@pytest.mark.parametrize("flat", [False, True])
def test_compiled_path_is_the_python_path_through_landing_and_rest(flat):
    """A pole thrown from a hovering vehicle falls, lands (and is laid flat), rests."""
    from test_estimation import _static_frames

    p0, v0 = np.array([0.0, 0.0, 1.2]), np.array([0.3, 0.0, 1.0])
    frames, _t_land = _static_frames(p0, v0, np.array([2.0, 0.0, 0.0]), 2.0, seed=31, flat=flat)
    runs = []
    for jit in (False, True):
        est = PoleVehicleEstimator(VEH, POLE, EstimatorConfig(jit=jit))
        out = []
        for f in frames:
            est.update_mocap(f)
            _v, p = est.estimate(f.t_capture + 0.035)
            out.append((p.valid, p.mode, est.free.resting, est.free.nis, p.s_p, p.cov))
        runs.append((est, out))
    (ref, a), (fast, b) = runs
    assert fast.free._fast and not ref.free._fast
    for ra, rb in zip(a, b, strict=True):
        assert ra[0:3] == rb[0:3]
        assert (ra[3] is None) == (rb[3] is None)
        if ra[3] is not None:
            assert abs(ra[3] - rb[3]) <= 1e-7 * max(1.0, ra[3])
        if not ra[0]:
            continue
        # This pole starts from a reset (Omega = 0 exactly, a spin-free throw), where
        # the drag's Jacobian is not smooth: rounding in the state (1e-15) moves the
        # covariance by ~1e-5 of its norm and the (zero) spin by ~1e-8 rad/s.
        np.testing.assert_allclose(rb[4], ra[4], rtol=0, atol=1e-6)
        assert np.linalg.norm(rb[5] - ra[5]) <= 1e-4 * np.linalg.norm(ra[5])
    assert fast.free.resting and [e.message for e in ref.pop_events()] == [
        e.message for e in fast.pop_events()
    ]


def _jump(frames, body: str, t0: float, offset: float):
    """``body`` moved by ``offset`` m in x from capture time ``t0`` on (a reset)."""
    out = []
    for t_del, f in frames:
        if f.t_capture >= t0:
            b = f.bodies[body]
            bodies = dict(f.bodies)
            bodies[body] = replace(b, p=b.p + np.array([offset, 0.0, 0.0]))
            f = MocapFrame(f.frame_number, f.t_capture, f.t_receive, bodies)
        out.append((t_del, f))
    return out


def test_compiled_path_is_the_python_path_through_resets():
    """The vehicle body jumps (vehicle reset: in that frame the attached update uses
    the restarted vehicle), later the pole body (pole reset): same as the Python path."""
    truth = simulate(VEH, POLE, 2.0, seed=3)
    frames = _jump(_jump(mocap_frames(truth, seed=52), "vehicle", 0.8, 0.05), "pole", 1.4, 0.3)
    cfg = dict(reset_after=6, release_gap=1.0)  # a 0.3 m jump must not read as "pole left"
    (ref, a), (fast, b) = (
        _fly(truth, frames, EstimatorConfig(jit=jit, **cfg)) for jit in (False, True)
    )
    assert fast.vehicle.resets == ref.vehicle.resets >= 1
    assert fast.pole_resets == ref.pole_resets >= 1
    for x, y in zip(a, b, strict=True):
        if x[0] == "est" and x[1].valid and x[2].valid:
            np.testing.assert_allclose(y[1].p, x[1].p, rtol=0, atol=1e-9)
            np.testing.assert_allclose(y[2].s_p, x[2].s_p, rtol=0, atol=1e-9)
            np.testing.assert_allclose(y[2].cov, x[2].cov, rtol=1e-6, atol=1e-15)
    assert [e.message for e in ref.pop_events()] == [e.message for e in fast.pop_events()]


def _landing_frames(seed: int, v_sink: float = 0.67, z0: float = 0.4, duration: float = 1.2):
    """A level vehicle sinking at ``v_sink`` (its autopilot lands it at hover thrust)
    onto z = 0 and standing there; a pole at rest on the ground beside it."""
    from test_estimation_sim import pole_quat

    from flightstack.mocap import RigidBodyPose

    rng = np.random.default_rng(seed)
    t_touch = z0 / v_sink
    out = []
    for k in range(int(duration * 200)):
        t = k / 200
        p = np.array([0.1, -0.2, max(0.0, z0 - v_sink * t)])
        n = np.array([1.0, 0.2, 0.0]) / np.linalg.norm([1.0, 0.2, 0.0])
        bodies = {
            "vehicle": RigidBodyPose(
                1, "vehicle", p + rng.normal(0, 1e-3, 3), np.array([1.0, 0, 0, 0]), True, 0
            ),
            "pole": RigidBodyPose(
                2, "pole", np.array([0.8, 0.3, 0.0]) + rng.normal(0, 1e-3, 3), pole_quat(n, rng),
                True, 0,
            ),
        }  # fmt: skip
        out.append(MocapFrame(k, t, t + 0.03, bodies))
    return out, t_touch


def test_touchdown_in_the_autopilots_own_mode_is_followed_not_rejected():
    """AUTO.LAND flies the last of the descent (the loop's commands released from
    t = 0.1 s): the touchdown stops the vehicle within a frame, which the held-thrust
    model cannot predict. The filter follows it with no frame rejected (with the usual
    acceleration noise every frame after it was, then a reset) and comes to rest at
    the ground; compiled and Python paths alike."""
    frames, t_touch = _landing_frames(seed=61)
    runs = []
    for jit in (False, True):
        est = PoleVehicleEstimator(VEH, POLE, EstimatorConfig(jit=jit))
        est.set_inputs(-0.1, 9.81, np.zeros(3))  # hover, then its own mode
        est.release_inputs(0.1)
        out = []
        for f in frames:
            est.update_mocap(f)
            v, _p = est.estimate(f.t_capture + 0.01)
            out.append((f.t_capture, v.p.copy(), v.v.copy(), est.vehicle.rejected))
        runs.append((est, out))
    (ref, a), (fast, b) = runs
    assert fast.vehicle._fast and not ref.vehicle._fast
    for ra, rb in zip(a, b, strict=True):
        np.testing.assert_allclose(rb[1], ra[1], rtol=0, atol=1e-9)
        np.testing.assert_allclose(rb[2], ra[2], rtol=0, atol=1e-9)
    for est, out in runs:
        assert est.vehicle.resets == 0
        assert not any(r[3] for r in out if t_touch - 0.05 < r[0] < t_touch + 0.2)
        assert est.vehicle.inputs.command_at(0.5) is None  # released: no command in force
    # above GROUND_MARGIN (5 cm, from t = 0.52 s) the usual noise: a smooth descent
    sinking = [r for r in a if 0.2 < r[0] < 0.5]
    assert all(abs(r[2][2] + 0.67) < 0.1 for r in sinking)
    resting = [r for r in a if r[0] > t_touch + 0.15]
    assert resting and all(abs(r[2][2]) < 0.1 and abs(r[1][2]) < 0.003 for r in resting)
