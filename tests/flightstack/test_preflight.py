"""The mocap's noise measured while the vehicle stands still (flightstack.preflight)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.mocap import MocapFrame, RigidBodyPose
from flightstack.preflight import StillNoiseMeter, noise_warning
from planner.frames import rotmat_to_quat
from planner.models import rotation_from_vector


def _frames(sigma_p, sigma_a, n=300, seed=0, drift=0.0, outliers=()):
    """Both bodies still (plus an optional slow drift), white noise of the given std
    per axis on position and on attitude (a small rotation vector)."""
    rng = np.random.default_rng(seed)
    base = {"vehicle": np.array([0.0, 0.0, 2.0]), "pole": np.array([0.02, 0.0, 2.6])}
    out = []
    for k in range(n):
        bodies = {}
        for i, (name, p0) in enumerate(base.items()):
            p = p0 + drift * k / n + rng.normal(0.0, sigma_p, 3)
            if k in outliers:
                p = p + [0.2, 0.0, 0.0]
            q = rotmat_to_quat(rotation_from_vector(rng.normal(0.0, sigma_a, 3)))
            bodies[name] = RigidBodyPose(i + 1, name, p, q, True, 0.0)
        out.append(MocapFrame(k, k * 0.005, k * 0.005, bodies))
    return out


def _measure(frames):
    m = StillNoiseMeter(("vehicle", "pole"))
    for f in frames:
        m.frame(f)
    return m.noise()


@given(st.floats(0.0003, 0.01), st.floats(0.002, 0.05), st.integers(0, 10_000))
@settings(max_examples=25, deadline=None)
def test_measures_the_noise_it_is_given(sigma_p, sigma_a, seed):
    noise = _measure(_frames(sigma_p, sigma_a, seed=seed))
    assert noise.frames == 300
    # the largest of six per-axis medians over 299 differences: within ~20 %
    assert 0.85 * sigma_p < noise.pos < 1.3 * sigma_p
    assert 0.8 * sigma_a < noise.ang < 1.25 * sigma_a


def test_a_slow_drift_and_outlier_frames_are_not_noise():
    still = _measure(_frames(0.001, 0.0087, seed=1))
    moved = _measure(_frames(0.001, 0.0087, seed=1, drift=0.05, outliers={40, 41, 200}))
    assert abs(moved.pos - still.pos) < 0.2 * still.pos
    assert abs(moved.ang - still.ang) < 0.1 * still.ang


def test_too_few_frames_give_no_verdict():
    assert _measure(_frames(0.001, 0.01, n=20)) is None


def test_the_warning_names_both_numbers_and_the_fields():
    noise = _measure(_frames(0.003, 0.026, seed=2))
    text = noise_warning(noise, 0.001, 0.0087)
    assert "noise_pos 1.0 mm" in text and "noise_ang 0.50 deg" in text
    assert f"{noise.pos * 1000:.1f} mm" in text and f"{math.degrees(noise.ang):.2f} deg" in text
    assert noise_warning(noise, 0.003, 0.026) is None  # configured as measured
    assert noise_warning(_measure(_frames(0.001, 0.0087, seed=3)), 0.001, 0.0087) is None
