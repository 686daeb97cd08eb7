"""Where the pole goes after release: free flight (23)-(25) with drag (10)-(15).

:func:`predict_flight` integrates ``pole_free_flight`` from any pole state
``s_p = (p, v, n, Omega)`` (e.g. :func:`release_state` of a plan's end) and
reports the apex of the centre of mass, the time and place where a tip crosses
a given height (the catch) and where the pole lands.

Speed: the estimator calls this at 50 Hz, so the integration is a fixed-step
RK4 compiled once into a CasADi function (``mapaccum`` over a chunk of steps,
one call per chunk) and the events are located inside their step by
regula falsi on the same RK4 step with a shorter dt, so event times carry the
integrator's accuracy rather than the step's. One prediction of the seed's
throw takes about 2 ms (bench/README.md).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from planner.config import PoleConfig
from planner.errors import PlannerError
from planner.frames import yaw_rotation
from planner.models import attached_to_free, pole_free_flight

#: Fixed RK4 step, s. The pole turns at a few rad/s; RK4's error over a 1.5 s
#: flight at 10 ms is below 1e-6 m (tests/planner/test_flight.py).
DT = 0.01
_CHUNK = 40  # RK4 steps per CasADi call
TIPS = ("lower", "release", "far")


@functools.lru_cache(maxsize=1)
def _functions() -> tuple[ca.Function, ca.Function]:
    x = ca.SX.sym("s_p", 12)
    prm = ca.SX.sym("pole", 5)  # L, mass, c_z, c_xy, c_rot
    dt = ca.SX.sym("dt")

    def f(s):
        return pole_free_flight(s, prm[0], prm[1], prm[2], prm[3], prm[4])

    k1 = f(x)
    k2 = f(x + dt / 2 * k1)
    k3 = f(x + dt / 2 * k2)
    k4 = f(x + dt * k3)
    step = ca.Function("rk4", [x, prm, dt], [x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    return step, step.mapaccum("rk4_chunk", _CHUNK)


@dataclass(frozen=True)
class FlightPrediction:
    """Events of one free flight; times in s after the given state, positions in ``I``.

    ``tip_*`` are None without a ``tip_height`` or if the tip never descends
    through it before landing; ``landing_*`` is None if the pole is still in the
    air at ``max_time``.
    """

    apex_time: float
    apex_position: np.ndarray  # centre of mass at its highest point
    tip_height: float | None
    tip_time: float | None
    tip_position: np.ndarray | None  # the tip's point where it crosses tip_height
    tip_state: np.ndarray | None  # s_p at the crossing
    ground: float
    landing_time: float | None
    landing_position: np.ndarray | None  # the lowest point of the pole as it touches ground
    landing_state: np.ndarray | None
    t: np.ndarray  # samples of the trajectory (every DT, up to landing)
    states: np.ndarray  # (len(t), 12)


def release_state(x_q: float, z_q: float, vx_q: float, vz_q: float, alpha: float,
                  alpha_dot: float, L: float) -> np.ndarray:  # fmt: skip
    """s_p of the pole leaving the vehicle of the 2D model in the xz-plane (y = 0).

    ``attached_to_free`` with a = L sin(alpha) (51), b = 0, a' = L cos(alpha) alpha'.
    """
    a = L * math.sin(alpha)
    return attached_to_free(
        np.array([x_q, 0.0, z_q]),
        np.array([vx_q, 0.0, vz_q]),
        a, 0.0, L * math.cos(alpha) * alpha_dot, 0.0, L,
    )  # fmt: skip


def plan_release_state(plan, origin=None, heading: float = 0.0) -> np.ndarray:
    """s_p at the end of a :class:`planner.plan.Plan` (the release): relative to the
    throw's start in the xz-plane, or, with ``origin`` (where the throw starts, I) and
    ``heading`` (rad about z, the throw's plane), in the room."""
    x, z, vx, vz, _theta, alpha, alpha_dot = (float(v) for v in plan.state[-1])
    s = release_state(x, z, vx, vz, alpha, alpha_dot, plan.L)
    if origin is None and heading == 0.0:
        return s
    rot = yaw_rotation(heading)
    p0 = np.zeros(3) if origin is None else np.asarray(origin, dtype=float)
    return np.concatenate([rot @ s[0:3] + p0, rot @ s[3:6], rot @ s[6:9], rot @ s[9:12]])


def tip_point(s_p: np.ndarray, L: float, tip: str = "lower") -> np.ndarray:
    """A tip of the pole: ``"release"`` p - L n (the end that sat on the vehicle),
    ``"far"`` p + L n, ``"lower"`` whichever is lower now."""
    p, n = s_p[0:3], s_p[6:9]
    if tip == "release" or (tip == "lower" and n[2] >= 0):
        return p - L * n
    return p + L * n


def _tip_z(s_p: np.ndarray, L: float, tip: str):
    if tip == "release":
        return s_p[..., 2] - L * s_p[..., 8]
    if tip == "far":
        return s_p[..., 2] + L * s_p[..., 8]
    return s_p[..., 2] - L * np.abs(s_p[..., 8])


def _refine(step, prm, x0: np.ndarray, g0: float, g1: float, dt: float, event) -> tuple:
    """Regula falsi (Illinois) for the time in (0, dt] where event(step(x0, tau)) = 0."""
    lo, hi, glo, ghi = 0.0, dt, g0, g1
    x = np.asarray(step(x0, prm, dt)).ravel()
    tau, side = dt, 0
    for _ in range(30):
        new = hi - ghi * (hi - lo) / (ghi - glo)
        done = abs(new - tau) < 1e-11
        tau = new
        x = np.asarray(step(x0, prm, tau)).ravel()
        g = event(x)
        if done or g == 0.0:
            break
        if (g > 0) == (glo > 0):
            lo, glo = tau, g
            if side == -1:
                ghi *= 0.5  # the same end kept twice: Illinois step
            side = -1
        else:
            hi, ghi = tau, g
            if side == 1:
                glo *= 0.5
            side = 1
    return tau, x


def predict_flight(
    s_p,
    pole: PoleConfig,
    tip_height: float | None = None,
    ground: float = 0.0,
    tip: str = "lower",
    max_time: float = 10.0,
    drag: bool = True,
    stop_at_tip: bool = False,
) -> FlightPrediction:
    """Predict the pole's free flight from ``s_p = (p, v, n, Omega)`` (24).

    Apex of the centre of mass (v_z = 0; time 0 if already descending), the
    first downward crossing of ``tip_height`` by ``tip`` (see :func:`tip_point`;
    the seed's throw turns the pole by ~1.6 rad in flight, so the end that was
    on the vehicle ends on top and ``"lower"`` is the catch end), and landing
    (the lowest point of the pole reaches ``ground``). ``drag=False`` uses
    c = 0 (ballistic). ``stop_at_tip``: integrate no further than the tip's crossing
    (the landing is then not predicted, unless it came first).
    """
    if tip not in TIPS:
        raise PlannerError(f"tip = {tip!r}: expected one of {', '.join(TIPS)}")
    x = np.asarray(s_p, dtype=float).ravel()
    if x.shape != (12,) or not np.all(np.isfinite(x)):
        raise PlannerError("s_p must be 12 finite values (p, v, n, Omega)")
    nn = np.linalg.norm(x[6:9])
    if not 0.5 < nn < 1.5:
        raise PlannerError(f"s_p: |n| = {nn:.3g}, expected a unit vector")
    x[6:9] /= nn
    c = (pole.c_z, pole.c_xy, pole.c_rot) if drag else (0.0, 0.0, 0.0)
    prm = np.array([pole.L, pole.mass, *c])
    L = pole.L
    step, chunk = _functions()

    # Event functions take one state (12,) or a chunk of states (K, 12).
    def z_low(s):
        return s[..., 2] - L * np.abs(s[..., 8]) - ground

    events = {"apex": lambda s: s[..., 5]}
    if tip_height is not None:
        events["tip"] = lambda s: _tip_z(s, L, tip) - tip_height
    events["land"] = z_low
    found: dict[str, tuple[float, np.ndarray]] = {}
    if x[5] <= 0:
        found["apex"] = (0.0, x.copy())
    if z_low(x) <= 0:
        found["land"] = (0.0, x.copy())
    # The tip's crossing counts from the apex of the centre on (the pole coming
    # down, where it is caught): a spinning pole's lower end can dip through the
    # height on the way up, and one that starts below it (a catch above the
    # release height) rises through it first.

    pieces = [x[None, :]]
    t = 0.0
    n_keep = 1
    while "land" not in found and t < max_time and not (stop_at_tip and "tip" in found):
        traj = np.vstack([x[None, :], np.asarray(chunk(x, prm, DT)).T])  # (_CHUNK + 1, 12)
        n_keep = _CHUNK
        for name, ev in events.items():
            if name in found or (name == "tip" and "apex" not in found):
                continue
            g = ev(traj)
            hits = np.flatnonzero((g[:-1] > 0) & (g[1:] <= 0))
            if not hits.size:
                continue
            j = int(hits[0])
            t_j, x_j, g_j, dt = t + j * DT, traj[j], g[j], DT
            if name == "tip" and found["apex"][0] > t:
                # the apex is in this chunk: only crossings after it count
                t_a, x_a = found["apex"]
                k = min(int((t_a - t) / DT), _CHUNK - 1)
                hits = hits[hits >= k]
                if hits.size and hits[0] == k and ev(x_a) <= 0:
                    hits = hits[1:]  # the crossing of the apex's interval came before it
                if not hits.size:
                    continue
                j = int(hits[0])
                t_j, x_j, g_j, dt = t + j * DT, traj[j], g[j], DT
                if j == k:  # from the apex to the interval's end
                    t_j, x_j, g_j, dt = t_a, x_a, ev(x_a), t + (k + 1) * DT - t_a
            tau, xe = _refine(step, prm, x_j, g_j, g[j + 1], dt, ev)
            found[name] = (t_j + tau, xe)
            if name == "land":
                n_keep = j + 1
        pieces.append(traj[1 : n_keep + 1])
        t += _CHUNK * DT
        x = traj[-1]
    xs = np.vstack(pieces)
    ts = DT * np.arange(len(xs))
    tip_found = found.get("tip")
    land = found.get("land")
    apex = found.get("apex", (float(ts[-1]), xs[-1]))
    return FlightPrediction(
        apex_time=apex[0],
        apex_position=apex[1][0:3].copy(),
        tip_height=tip_height,
        tip_time=None if tip_found is None else tip_found[0],
        tip_position=None if tip_found is None else tip_point(tip_found[1], L, tip),
        tip_state=None if tip_found is None else tip_found[1],
        ground=ground,
        landing_time=None if land is None else land[0],
        landing_position=None if land is None else tip_point(land[1], L, "lower"),
        landing_state=None if land is None else land[1],
        t=ts,
        states=xs,
    )
