"""planner/frames.py: sign pins and round trips of every conversion."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner import frames as fr
from planner.models import rotation_rate, skew

finite = st.floats(-100.0, 100.0, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
quats = st.tuples(*(st.floats(-1, 1),) * 4).map(np.array).filter(lambda q: np.linalg.norm(q) > 0.1)


def assert_same_quat(a, b, atol=1e-9):
    """Equal up to sign (q and -q are one rotation)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    s = 1.0 if np.dot(a, b) >= 0 else -1.0
    np.testing.assert_allclose(s * a, b, atol=atol)


def unit_q(q):
    q = np.asarray(q, float) / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def test_positive_seed_pitch_rate_tilts_thrust_toward_plus_x():
    """Omega_y > 0 (FLU) for a short time, integrated once in our frame and once in
    MAVLink's NED/FRD frames from the converted rates: thrust leans toward +x in both."""
    dt, omega_flu = 0.01, np.array([0.0, 1.0, 0.0])
    R = np.eye(3)
    for _ in range(10):
        R = R + dt * rotation_rate(R, omega_flu)
    thrust_ours = R[:, 2]
    assert thrust_ours[0] > 0.09 and abs(thrust_ours[1]) < 1e-12

    omega_frd = fr.rates_flu_to_frd(omega_flu)
    assert omega_frd[1] < 0  # MAVLink pitch rate q is negative: nose down
    R_ned = np.eye(3)  # FRD body in NED, level
    for _ in range(10):
        R_ned = R_ned + dt * R_ned @ skew(omega_frd)
    thrust_ned = R_ned @ np.array([0.0, 0.0, -1.0])  # thrust along -z_FRD
    np.testing.assert_allclose(fr.vec_from_ned(thrust_ned), thrust_ours, atol=1e-12)


def test_pitch_forward_attitude_reports_negative_mavlink_pitch():
    q = fr.quat_from_axis_angle([0, 1, 0], 0.3)  # thrust tilted toward +x
    assert fr.quat_to_rotmat(q)[0, 2] > 0
    roll, pitch, yaw = fr.attitude_ned_frd_euler(q)
    assert pitch == pytest.approx(-0.3) and roll == pytest.approx(0.0, abs=1e-12)
    assert yaw == pytest.approx(0.0, abs=1e-12)
    q_yaw = fr.quat_from_axis_angle([0, 0, 1], 0.5)  # yaw left in ours = negative in NED
    assert fr.attitude_ned_frd_euler(q_yaw)[2] == pytest.approx(-0.5)


def test_ned_axes():
    np.testing.assert_allclose(fr.vec_to_ned([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_allclose(fr.rates_flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])


@settings(max_examples=50)
@given(vec3)
def test_ned_frd_round_trips(v):
    np.testing.assert_allclose(fr.vec_from_ned(fr.vec_to_ned(v)), v)
    np.testing.assert_allclose(fr.rates_frd_to_flu(fr.rates_flu_to_frd(v)), v)


@settings(max_examples=50)
@given(quats, vec3)
def test_quaternion_conversions_agree_with_vector_conversions(q, v):
    """Rotating a body vector then converting = converting the body vector (FLU->FRD is
    the same flip) and rotating with the converted attitude."""
    q = unit_q(q)
    q_ned = fr.quat_to_ned_frd(q)
    lhs = fr.vec_to_ned(fr.quat_to_rotmat(q) @ v)
    rhs = fr.quat_to_rotmat(q_ned) @ fr.rates_flu_to_frd(v)
    np.testing.assert_allclose(lhs, rhs, atol=1e-9)
    assert_same_quat(fr.quat_from_ned_frd(q_ned), q, atol=1e-12)


@settings(max_examples=50)
@given(quats)
def test_rotmat_quaternion_round_trip(q):
    q = unit_q(q)
    assert_same_quat(fr.rotmat_to_quat(fr.quat_to_rotmat(q)), q)
    R = fr.quat_to_rotmat(q)
    r, p, y = fr.euler_zyx_from_rotmat(R)
    if abs(abs(p) - np.pi / 2) > 1e-3:
        np.testing.assert_allclose(fr.rotmat_from_euler_zyx(r, p, y), R, atol=1e-9)


@settings(max_examples=50)
@given(vec3, quats, vec3)
def test_motive_y_up_round_trips_and_consistency(v, q, b):
    q = unit_q(q)
    np.testing.assert_allclose(fr.vec_from_motive_yup(fr.vec_to_motive_yup(v)), v, atol=1e-12)
    assert_same_quat(fr.quat_from_motive_yup(fr.quat_to_motive_yup(q)), q, atol=1e-12)
    # A body point: Motive's pose applied in Motive coordinates, converted, equals our pose.
    q_m = fr.quat_to_motive_yup(q)
    b_m = fr.vec_to_motive_yup(b)
    p_m = fr.quat_to_rotmat(q_m) @ b_m
    np.testing.assert_allclose(fr.vec_from_motive_yup(p_m), fr.quat_to_rotmat(q) @ b, atol=1e-9)


def test_motive_y_up_is_up():
    np.testing.assert_allclose(fr.vec_from_motive_yup([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0])
    assert np.linalg.det(
        np.column_stack([fr.vec_from_motive_yup(e) for e in np.eye(3)])
    ) == pytest.approx(1.0)  # a rotation, not a reflection


@given(quats, st.floats(0.2, 5.0))
@settings(max_examples=300, deadline=None)
def test_quat_axis_z_is_the_rotation_matrix_third_column(q, scale):
    """Also for a quaternion that is not of unit norm (quat_to_rotmat normalises)."""
    np.testing.assert_allclose(
        fr.quat_axis_z(q * scale), fr.quat_to_rotmat(q)[:, 2], rtol=0, atol=1e-12
    )


@given(quats, st.floats(0.2, 5.0), vec3)
@settings(max_examples=300, deadline=None)
def test_float_conversions_agree_with_the_matrix_ones(q, scale, v):
    """The SITL's per-message float helpers (no arrays) against the array functions:
    flip_yz is vec_to_ned / rates_flu_to_frd, vec_to_body is R^T v, and
    euler_zyx_from_quat is the matrix's Euler angles (away from pitch +-90 deg, where
    roll and yaw are not defined and both may pick any split)."""
    R = fr.quat_to_rotmat(q)
    np.testing.assert_allclose(fr.flip_yz(v), fr.vec_to_ned(v), rtol=0, atol=0)
    np.testing.assert_allclose(fr.flip_yz(v), fr.rates_flu_to_frd(v), rtol=0, atol=0)
    np.testing.assert_allclose(fr.vec_to_body(q * scale, v), R.T @ v, rtol=0, atol=1e-9)
    if abs(R[2, 0]) < 0.999:
        d = np.subtract(fr.euler_zyx_from_quat(q * scale), fr.euler_zyx_from_rotmat(R))
        np.testing.assert_allclose(np.angle(np.exp(1j * d)), 0.0, rtol=0, atol=1e-9)  # mod 2 pi


@settings(max_examples=200, deadline=None)
@given(q=st.lists(st.floats(-2.0, 2.0), min_size=4, max_size=4).filter(
    lambda q: sum(c * c for c in q) > 1e-6
))  # fmt: skip
def test_rotmat_of_any_quaternion_is_a_rotation_and_the_normalised_ones(q):
    """quat_to_rotmat normalises (in floats): any nonzero q, as a list or an array,
    gives the rotation of q / |q|, orthonormal with determinant 1; a zero q gives NaNs."""
    R = fr.quat_to_rotmat(q)
    np.testing.assert_array_equal(R, fr.quat_to_rotmat(np.array(q)))
    np.testing.assert_allclose(R, fr.quat_to_rotmat(np.array(q) / np.linalg.norm(q)), atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    assert np.all(np.isnan(fr.quat_to_rotmat([0.0, 0.0, 0.0, 0.0])))
