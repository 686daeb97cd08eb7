"""Synthetic truth and mocap frames for the estimator tests, from the planner's models.

The vehicle follows the seed's vehicle dynamics with first-order thrust and
rate lags (as the SITL emulates them), the pole (47)-(48) while attached and
(16), (22), (25) with drag after it leaves (when the 3D normal force (63) turns
negative), integrated by scipy's DOP853 between the 100 Hz commands. Mocap
frames at 200 Hz with the SITL's noise model (1 mm per axis, a 0.5 deg
rotation vector per body axis), delivered 30 ms late; optional drops and
outliers (a 0.2 m jump).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp
from scipy.linalg import solve_continuous_are

from flightstack.mocap import MocapFrame, RigidBodyPose
from planner import frames, models
from planner.config import PoleConfig, VehicleConfig

G = models.G


@dataclass
class Truth:
    t: np.ndarray  # (N,)
    p_q: np.ndarray  # (N, 3)
    v_q: np.ndarray
    q_q: np.ndarray  # (N, 4)
    s_p: np.ndarray  # (N, 12) pole (p, v, n, Omega)
    ab: np.ndarray  # (N, 4), NaN after release
    attached: np.ndarray  # (N,) bool
    release_time: float | None
    commands: list  # (t, a_q, omega)


def _rot_vec(R):
    q = frames.rotmat_to_quat(R)
    return 2 * q[1:] * np.sign(q[0])


def _lqr_gain(L):
    A, B = models.hover_linearization(L)
    Q = np.diag([4, 4, 4, 1, 1, 1, 1, 1, 1, 20, 20, 1, 1])
    Rw = np.diag([1, 1, 1, 1])
    P = solve_continuous_are(A, B, Q, Rw)
    return np.linalg.solve(Rw, B.T @ P)


def simulate(
    vehicle: VehicleConfig,
    pole: PoleConfig,
    duration: float,
    throw_at: float | None = None,
    seed: int = 0,
    thrust_mismatch: float = 1.0,
) -> Truth:
    """Balance (LQR on the hover linearisation, a gentle position excitation), then,
    from ``throw_at``, an open-loop swing that makes F_N < 0 and releases the pole."""
    rng = np.random.default_rng(seed)
    L = pole.L
    K = _lqr_gain(L)
    tau_a, tau_w = vehicle.thrust_tau, vehicle.rate_tau
    y = np.concatenate(
        [[0, 0, 1.5], np.zeros(3), np.eye(3).ravel(), [0.02, -0.01, 0, 0], [G], np.zeros(3)]
    )
    phase_amp = rng.uniform(0.1, 0.2, 2)
    released = False
    s_free = None  # dense solution of the free flight, after the release
    dt_cmd = 0.01
    out_t, out_pq, out_vq, out_qq, out_sp, out_ab, out_att = [], [], [], [], [], [], []
    commands = []
    release_time = None

    def f_att(_t, y, u):
        R = y[6:15].reshape(3, 3)
        a_act, w_act = y[19], y[20:23]
        acc = models.vehicle_acceleration(R, thrust_mismatch * a_act)
        Rd = models.rotation_rate(R, w_act)
        if released:
            pole_d = np.zeros(4)
        else:
            add, bdd = models.pole_attached_accel(y[15], y[16], y[17], y[18], acc, L)
            pole_d = np.array([y[17], y[18], add, bdd])
        lag_a = (u[0] - a_act) / tau_a
        lag_w = (u[1:4] - w_act) / tau_w
        return np.concatenate([y[3:6], acc, Rd.ravel(), pole_d, [lag_a], lag_w])

    def fn_event(_t, y, u):
        s_qp = y[:19]
        return models.normal_force_3d(s_qp, [thrust_mismatch * y[19], *y[20:23]], L, 1.0)

    fn_event.terminal = True
    fn_event.direction = -1

    def record(t, y, s_p):
        R = y[6:15].reshape(3, 3)
        out_t.append(t)
        out_pq.append(y[0:3].copy())
        out_vq.append(y[3:6].copy())
        out_qq.append(frames.rotmat_to_quat(R))
        if released:
            out_sp.append(s_p.copy())
            out_ab.append(np.full(4, np.nan))
        else:
            out_sp.append(models.attached_to_free(y[0:3], y[3:6], *y[15:19], L))
            out_ab.append(y[15:19].copy())
        out_att.append(not released)

    def pole_free(_t, s):
        return models.pole_free_flight(s, L, pole.mass, pole.c_z, pole.c_xy, pole.c_rot)

    t = 0.0
    n_steps = int(round(duration / dt_cmd))
    for k in range(n_steps):
        t = k * dt_cmd
        R = y[6:15].reshape(3, 3)
        if throw_at is None or t < throw_at:
            ref = np.array(
                [phase_amp[0] * np.sin(2.0 * t), phase_amp[1] * np.sin(1.3 * t + 1), 1.5]
            )
            x = np.concatenate([y[0:3] - ref, y[3:6], _rot_vec(R), y[15:19]])
            u = np.array([G, 0, 0, 0]) - K @ x
            u[0] /= R[2, 2]
        elif t < throw_at + 0.5:  # swing the pole forward (cf. the seed's Fig. 5)
            u = np.array([14.0, 0.0, -1.0, 0.0])
        else:  # thrust cut: F_N < 0, the pole leaves
            u = np.array([3.0, 0.0, 0.0, 0.0])
        u[0] = np.clip(u[0], vehicle.a_q_min, vehicle.a_q_max)
        u[1:] = np.clip(u[1:], -vehicle.omega_max, vehicle.omega_max)
        commands.append((t, float(u[0]), u[1:4].copy()))
        t_end = t + dt_cmd
        ts = np.arange(t, t_end - 1e-9, 0.001)
        seg_start = t
        while True:
            sol = solve_ivp(
                f_att, (seg_start, t_end), y, method="DOP853", args=(u,), rtol=1e-10,
                atol=1e-12, dense_output=True, events=None if released else fn_event,
            )  # fmt: skip
            if released or sol.status == 0:
                for tt in ts[ts >= seg_start - 1e-12]:
                    yy = sol.sol(tt)
                    sp = s_free.sol(tt) if released else None
                    record(tt, yy, sp)
                y = sol.y[:, -1]
                break
            # release inside this interval
            te = float(sol.t_events[0][0])
            ye = sol.y_events[0][0]
            for tt in ts[(ts >= seg_start - 1e-12) & (ts < te)]:
                record(tt, sol.sol(tt), None)
            released = True
            release_time = te
            sp0 = models.attached_to_free(ye[0:3], ye[3:6], *ye[15:19], L)
            s_free = solve_ivp(
                pole_free, (te, duration + 0.1), sp0, method="DOP853", rtol=1e-10, atol=1e-12,
                dense_output=True,
            )  # fmt: skip
            y = ye
            seg_start = te
    return Truth(
        np.array(out_t), np.array(out_pq), np.array(out_vq), np.array(out_qq),
        np.array(out_sp), np.array(out_ab), np.array(out_att), release_time, commands,
    )  # fmt: skip


def _quat_exp(phi):
    th = np.linalg.norm(phi)
    if th < 1e-12:
        return np.array([1.0, *(0.5 * phi)])
    return np.concatenate([[np.cos(th / 2)], np.sin(th / 2) * phi / th])


def pole_quat(n, rng):
    """A pole attitude whose z axis is n (with a random spin about it)."""
    R = models.rotation_from_vector(np.zeros(3))
    z = n / np.linalg.norm(n)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(z, x), z])
    return frames.rotmat_to_quat(R)


def mocap_frames(
    truth: Truth,
    rate: float = 200.0,
    latency: float = 0.03,
    noise_pos: float = 0.001,
    noise_ang: float = 0.0087,
    drop: float = 0.0,
    outliers: float = 0.0,
    seed: int = 1,
) -> list[tuple[float, MocapFrame]]:
    """(delivery time, frame) pairs, in delivery order."""
    rng = np.random.default_rng(seed)
    out = []
    step = int(round(1000 / rate))
    for k, i in enumerate(range(0, len(truth.t), step)):
        t = float(truth.t[i])
        bodies = {}
        for name, bid, p, q in (
            ("vehicle", 1, truth.p_q[i], truth.q_q[i]),
            ("pole", 2, truth.s_p[i, 0:3], pole_quat(truth.s_p[i, 6:9], rng)),
        ):
            dp = rng.normal(0, 1, 3) * noise_pos
            dth = rng.normal(0, 1, 3) * noise_ang
            if rng.random() < outliers:
                d = rng.normal(0, 1, 3)
                dp = dp + 0.2 * d / np.linalg.norm(d)
            qm = frames.quat_multiply(q, _quat_exp(dth))
            bodies[name] = RigidBodyPose(bid, name, p + dp, qm / np.linalg.norm(qm), True, 0.001)
        if rng.random() < drop:
            continue
        out.append((t + latency, MocapFrame(k, t, t + latency, bodies)))
    return out
