"""Frame conversions: the one place where our frames meet MAVLink's and Motive's.

Ours (the seed's): inertial ``I`` x forward, y left, z up; body FLU.
MAVLink: NED for positions and velocities, FRD for the body:
``x_ned = x, y_ned = -y, z_ned = -z`` and ``(p, q, r)_frd = (p, -q, -r)_flu``.
Both flips are a rotation by pi about x (F = diag(1, -1, -1)), so an attitude
R (FLU body to our I) becomes F R F (FRD body to NED), i.e. the quaternion
(w, x, y, z) becomes (w, x, -y, -z).
Motive streams Z-up in our frame by default; its own default is Y-up, which is
our frame rotated by -90 deg about x.

Quaternions are (w, x, y, z), Hamilton convention, rotating body to world.
"""

from __future__ import annotations

import math

import numpy as np

_FLIP = np.array([1.0, -1.0, -1.0])


# --------------------------------------------------------------------------- MAVLink


def vec_to_ned(v) -> np.ndarray:
    """Position or velocity from our frame to NED."""
    return np.asarray(v, dtype=float) * _FLIP


def vec_from_ned(v) -> np.ndarray:
    """Position or velocity from NED to our frame."""
    return np.asarray(v, dtype=float) * _FLIP


def rates_flu_to_frd(w) -> np.ndarray:
    """Body rates FLU -> FRD: (p, q, r) -> (p, -q, -r)."""
    return np.asarray(w, dtype=float) * _FLIP


def rates_frd_to_flu(w) -> np.ndarray:
    """Body rates FRD -> FLU."""
    return np.asarray(w, dtype=float) * _FLIP


def quat_to_ned_frd(q) -> np.ndarray:
    """Attitude (FLU body in our frame) to MAVLink's (FRD body in NED)."""
    w, x, y, z = q
    return np.array([w, x, -y, -z], dtype=float)


def quat_from_ned_frd(q) -> np.ndarray:
    """MAVLink attitude (FRD body in NED) to ours (FLU body in our frame)."""
    w, x, y, z = q
    return np.array([w, x, -y, -z], dtype=float)


# --------------------------------------------------------------------------- Motive


def vec_from_motive_yup(v) -> np.ndarray:
    """Motive Y-up (x, y up, z) to ours: (x, -z, y)."""
    x, y, z = v
    return np.array([x, -z, y], dtype=float)


def vec_to_motive_yup(v) -> np.ndarray:
    """Ours to Motive Y-up: (x, z, -y)."""
    x, y, z = v
    return np.array([x, z, -y], dtype=float)


_Q_YUP_TO_OURS = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0])


def quat_from_motive_yup(q) -> np.ndarray:
    """A rigid body's attitude from Motive Y-up to ours (both frames rotated)."""
    return quat_multiply(quat_multiply(_Q_YUP_TO_OURS, q), quat_conjugate(_Q_YUP_TO_OURS))


def quat_to_motive_yup(q) -> np.ndarray:
    """A rigid body's attitude from ours to Motive Y-up."""
    return quat_multiply(quat_multiply(quat_conjugate(_Q_YUP_TO_OURS), q), _Q_YUP_TO_OURS)


# --------------------------------------------------------------------------- quaternions


def yaw_rotation(yaw: float) -> np.ndarray:
    """R_z(yaw): a turn by ``yaw`` (rad) about z, from +x toward +y."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quat_multiply(q1, q2) -> np.ndarray:
    """Hamilton product q1 * q2."""
    w1, x1, y1, z1 = q1
    w2, x2, y2, z2 = q2
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def quat_conjugate(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([w, -x, -y, -z], dtype=float)


def quat_to_rotmat(q) -> np.ndarray:
    """Rotation matrix (body to world) of a unit quaternion."""
    # in Python floats: numpy's scalars, norm and array ops cost ~3x as much for a 4-vector
    # (this runs in every control tick and every ODOMETRY message)
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else map(float, q)
    n = math.sqrt(w * w + x * x + y * y + z * z) or math.nan  # a zero q: NaNs, as numpy's
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_axis_z(q) -> tuple[float, float, float]:
    """The body z axis in the world frame (:func:`quat_to_rotmat`'s third column), as
    floats: a pole body's axis, per mocap frame, without a 3x3 matrix."""
    w, x, y, z = (float(c) for c in q)
    s = 1.0 / (w * w + x * x + y * y + z * z) if (w or x or y or z) else math.nan
    return 2 * (x * z + w * y) * s, 2 * (y * z - w * x) * s, 1 - 2 * (x * x + y * y) * s


def flip_yz(v) -> tuple[float, float, float]:
    """(a, -b, -c) as floats: :func:`vec_to_ned` and :func:`rates_flu_to_frd` (and their
    inverses) of one vector without an array, for messages made at tens of Hz."""
    a, b, c = v
    return float(a), -float(b), -float(c)


def euler_zyx_from_quat(q) -> tuple[float, float, float]:
    """:func:`euler_zyx_from_rotmat` of :func:`quat_to_rotmat` (q), from the matrix
    entries it needs only, as floats."""
    w, x, y, z = (float(c) for c in q)
    s = 2.0 / (w * w + x * x + y * y + z * z)
    pitch = -math.asin(max(-1.0, min(1.0, s * (x * z - w * y))))
    roll = math.atan2(s * (y * z + w * x), 1.0 - s * (x * x + y * y))
    yaw = math.atan2(s * (x * y + w * z), 1.0 - s * (y * y + z * z))
    return roll, pitch, yaw


def vec_to_body(q, v) -> tuple[float, float, float]:
    """R(q)^T v (world to body, :func:`quat_to_rotmat`'s transpose) as floats."""
    w, x, y, z = (float(c) for c in q)
    a, b, c = (float(e) for e in v)
    s = 2.0 / (w * w + x * x + y * y + z * z)
    return (
        (1.0 - s * (y * y + z * z)) * a + s * (x * y + w * z) * b + s * (x * z - w * y) * c,
        s * (x * y - w * z) * a + (1.0 - s * (x * x + z * z)) * b + s * (y * z + w * x) * c,
        s * (x * z + w * y) * a + s * (y * z - w * x) * b + (1.0 - s * (x * x + y * y)) * c,
    )


def rotmat_to_quat(R) -> np.ndarray:
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_from_axis_angle(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def euler_zyx_from_rotmat(R) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of R = Rz(yaw) Ry(pitch) Rx(roll), as MAVLink's ATTITUDE."""
    R = np.asarray(R, dtype=float)
    pitch = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def rotmat_from_euler_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll), math.sin(roll), math.cos(pitch),
        math.sin(pitch), math.cos(yaw), math.sin(yaw),
    )  # fmt: skip
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def attitude_ned_frd_euler(q) -> tuple[float, float, float]:
    """MAVLink ATTITUDE (roll, pitch, yaw in NED/FRD) of our FLU attitude q."""
    return euler_zyx_from_rotmat(quat_to_rotmat(quat_to_ned_frd(q)))
