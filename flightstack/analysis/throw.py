"""The throw's success criterion (issue 4, "Success of a throw"), from SITL truth.

The THROW phase starts at the run log's `/events` entry ``phase throw`` (or
``phase throw: <details>``; else
the first `/setpoint` whose phase is ``throw``). The release is the instant the
pole leaves its carrier, after that (:func:`find_release`): the SITL's ``release``
(or ``fell_off``) `/events` entry, at which the SITL logs a `/truth/*` sample
of its own (exact state); in older logs without that sample the state is
interpolated between the two 200 Hz samples around it; without the event, the
zero of F_N extrapolated from the last two attached samples, within that gap;
without F_N (estimates), the first sample no longer attached (`/truth/contact`
``attached``, else `/truth/pole` ``attached``). At the release the flown 2D state of the seed's
xz-plane model (51)-(60), ``s = (x_q, z_q, vx_q, vz_q, theta, alpha, alpha_dot)``,
is compared with the plan's ``s_T``, positions relative to where the throw began:

    |t_release - t_start - T| <= 0.1 s, |dx|, |dz| <= 5 cm, |dv| <= 0.15 m/s,
    |dtheta|, |dalpha| <= 0.05 rad, |dalpha_dot| <= 0.25 rad/s.

From truth: theta = atan2(R_13, R_33) (thrust axis (sin theta, cos theta) in xz,
(59)-(60)), alpha = atan2(n_x, n_z) ((52)-(53)), alpha_dot from n' = Omega x n (25).
The plane is the vertical one along the throw's heading (``[throw] heading_deg`` of
the run's config; the xz-plane at 0): "x" is the horizontal coordinate along it.
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from flightstack.analysis.load import RunData, TopicData, config_value
from planner.frames import quat_to_rotmat

STATE_NAMES = ("x_q", "z_q", "vx_q", "vz_q", "theta", "alpha", "alpha_dot")
THROW_PHASE = "throw"
# the SITL's /events text of the pole leaving vehicle i: "vehicle 1: release: F_N = ..."
DETACH_EVENT = re.compile(r"^(?:vehicle \d+: )?(?:release|fell_off): ")


@dataclass(frozen=True)
class ThrowCriteria:
    """Tolerances of a successful throw (issue 4)."""

    release_time_s: float = 0.1
    position_m: float = 0.05
    velocity_mps: float = 0.15
    angle_rad: float = 0.05
    rate_radps: float = 0.25

    def tolerance(self, name: str) -> float:
        return {
            "t_release": self.release_time_s,
            "x_q": self.position_m,
            "z_q": self.position_m,
            "v": self.velocity_mps,
            "theta": self.angle_rad,
            "alpha": self.angle_rad,
            "alpha_dot": self.rate_radps,
        }[name]


@dataclass
class ThrowResult:
    """Outcome of one throw; ``success`` is the issue-4 criterion."""

    success: bool
    reasons: list[str]
    t_throw_start: float | None = None
    t_release: float | None = None
    release_source: str | None = None
    release_after_start_s: float | None = None
    plan_T: float | None = None
    origin_xz: list[float] | None = None  # (along the heading, z) where the throw began
    heading_rad: float = 0.0
    flown: dict[str, float] = field(default_factory=dict)
    plan: dict[str, float] = field(default_factory=dict)
    delta: dict[str, float] = field(default_factory=dict)
    tolerance: dict[str, float] = field(default_factory=dict)
    within: dict[str, bool] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def throw_heading(run: RunData) -> float:
    """The throw's heading (rad) from the run's config (0 for logs without one)."""
    deg = config_value(run, "experiment", "throw", "heading_deg", default=0.0)
    return math.radians(float(deg)) if isinstance(deg, int | float) else 0.0


def along(v: np.ndarray, heading: float = 0.0) -> np.ndarray:
    """The horizontal component of vectors (..., 3) along ``heading`` (x at 0)."""
    v = np.asarray(v, dtype=float)
    if heading == 0.0:
        return v[..., 0]
    return math.cos(heading) * v[..., 0] + math.sin(heading) * v[..., 1]


def theta_of_quaternions(q: np.ndarray, heading: float = 0.0) -> np.ndarray:
    """Pitch angle of the 2D model: the thrust axis R e_z is (sin theta, ., cos theta)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    out = np.full(len(q), np.nan)
    for i, qi in enumerate(q):
        if np.all(np.isfinite(qi)) and np.linalg.norm(qi) > 0:
            R = quat_to_rotmat(qi)
            out[i] = math.atan2(float(along(R[:, 2], heading)), R[2, 2])
    return out


def alpha_of_axis(n: np.ndarray, heading: float = 0.0) -> np.ndarray:
    """Pole tilt alpha of (52)-(53): n = (sin alpha, ., cos alpha)."""
    n = np.atleast_2d(np.asarray(n, dtype=float))
    return np.arctan2(along(n, heading), n[:, 2])


def alpha_dot_of(n: np.ndarray, omega: np.ndarray, heading: float = 0.0) -> np.ndarray:
    """d/dt atan2(n_x, n_z) with n' = Omega x n (25)."""
    n = np.atleast_2d(np.asarray(n, dtype=float))
    n_dot = np.cross(np.atleast_2d(np.asarray(omega, dtype=float)), n)
    na, na_dot = along(n, heading), along(n_dot, heading)
    denom = na**2 + n[:, 2] ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return (n[:, 2] * na_dot - na * n_dot[:, 2]) / denom


def throw_start(run: RunData) -> float | None:
    """Log time (s) at which the THROW phase began, or None."""
    for ev in run.events:
        words = ev["message"].split(":", 1)[0].split()  # "phase throw: from ..." too
        if words == ["phase", THROW_PHASE]:
            return ev["t"]
    sp = run.get("/setpoint")
    if sp is not None and "phase" in sp:
        hits = np.flatnonzero(sp["phase"].astype(str) == THROW_PHASE)
        if hits.size:
            return float(sp.t[hits[0]])
    return None


def truth_attached(truth: RunData) -> TopicData | None:
    """The truth topic carrying ``attached`` (contact preferred)."""
    for topic in ("/truth/contact", "/truth/pole"):
        data = truth.get(topic)
        if data is not None and "attached" in data and data.n:
            return data
    return None


@dataclass(frozen=True)
class Release:
    """When the pole left its carrier (truth clock, s) and how that was found."""

    t: float
    source: str


def _detach_events(truth: RunData) -> list[float]:
    return sorted(ev["t"] for ev in truth.events if DETACH_EVENT.match(ev["message"]))


def find_release(truth: RunData, t_start: float) -> Release | None:
    """The release after ``t_start`` at the best resolution the log allows.

    Let t_b < t_a be the last attached and the first detached truth samples. A
    SITL detach event in (t_b, t_a] gives the time (with a truth sample at it in
    logs from SITLs that write one). Else F_N (63) of the last two attached
    samples, extrapolated linearly to its zero and kept inside (t_b, t_a]; else t_a.
    """
    contact = truth_attached(truth)
    if contact is None:
        return None
    attached = contact["attached"].astype(bool)
    idx = np.flatnonzero((contact.t >= t_start) & ~attached)
    if not idx.size:
        return None
    a = int(idx[0])
    t_a = float(contact.t[a])
    if a == 0 or not attached[a - 1] or contact.t[a - 1] < t_start:
        return Release(t_a, "first detached truth sample")
    t_b = float(contact.t[a - 1])
    for t_ev in _detach_events(truth):
        if t_b < t_ev <= t_a:
            if t_ev == t_a:
                return Release(t_ev, "SITL release event, truth sample at it")
            return Release(t_ev, "SITL release event, state interpolated")
    if "F_N" in contact and a >= 2 and attached[a - 2]:
        f1, f2 = float(contact["F_N"][a - 2]), float(contact["F_N"][a - 1])
        t1 = float(contact.t[a - 2])
        if math.isfinite(f1) and math.isfinite(f2) and f2 < f1:
            t_zero = t_b + f2 * (t_b - t1) / (f1 - f2)  # secant through the last two
            # kept strictly after the last attached sample
            t_rel = min(max(t_zero, math.nextafter(t_b, math.inf)), t_a)
            return Release(t_rel, "F_N zero extrapolated between truth samples")
    return Release(t_a, "first detached truth sample")


def release_time(truth: RunData, t_start: float) -> float | None:
    """Time of :func:`find_release` (truth clock, s), or None."""
    r = find_release(truth, t_start)
    return None if r is None else r.t


def throw_origin_xz(truth: RunData, t_start: float, heading: float = 0.0) -> np.ndarray:
    """(along the heading, z) of the vehicle where the throw began."""
    p = truth.topics["/truth/vehicle"].interp("p", t_start)
    return np.array([float(along(p, heading)), float(p[2])])


def flown_states(
    truth: RunData, t: np.ndarray, origin_xz: np.ndarray, heading: float = 0.0
) -> np.ndarray:
    """The 2D state (K, 7) from truth at times t, positions relative to origin_xz,
    in the vertical plane along ``heading``."""
    veh, pole = truth.topics["/truth/vehicle"], truth.topics["/truth/pole"]
    t = np.atleast_1d(np.asarray(t, dtype=float))
    p = veh.interp("p", t)
    v = veh.interp("v", t)
    theta = np.interp(t, veh.t, np.unwrap(theta_of_quaternions(veh["q"], heading)))
    alpha = np.interp(t, pole.t, np.unwrap(alpha_of_axis(pole["n"], heading)))
    alpha_dot = np.interp(t, pole.t, alpha_dot_of(pole["n"], pole["omega"], heading))
    return np.column_stack(
        [along(p, heading) - origin_xz[0], p[:, 2] - origin_xz[1], along(v, heading), v[:, 2],
         theta, alpha, alpha_dot]
    )  # fmt: skip


def evaluate_throw(
    run: RunData,
    truth: RunData | None,
    plan: Any | None,
    criteria: ThrowCriteria | None = None,
    truth_offset_s: float = 0.0,
) -> ThrowResult:
    """Apply the issue-4 criterion. ``plan`` is a ``planner.plan.Plan``.

    ``truth_offset_s`` maps run-log time to truth time: t_truth = t_run - offset.
    """
    crit = criteria or ThrowCriteria()
    reasons: list[str] = []
    if plan is None:
        reasons.append("no plan")
    if truth is None:
        reasons.append("no truth log (sitl.mcap)")
    elif "/truth/vehicle" not in truth or "/truth/pole" not in truth:
        reasons.append("truth log lacks /truth/vehicle or /truth/pole: not in log")
    t_start_run = throw_start(run)
    if t_start_run is None:
        reasons.append("no THROW phase in the run log (no 'phase throw' event)")
    if reasons:
        return ThrowResult(False, reasons, t_throw_start=t_start_run)
    assert truth is not None and t_start_run is not None
    t_start = t_start_run - truth_offset_s
    release = find_release(truth, t_start)
    result = ThrowResult(False, reasons, t_throw_start=t_start, plan_T=float(plan.T))
    if release is None:
        reasons.append("the pole was never released after the throw began")
        return result
    t_rel = release.t
    result.release_source = release.source
    heading = throw_heading(run)
    origin = throw_origin_xz(truth, t_start, heading)
    flown = flown_states(truth, np.array([t_rel]), origin, heading)[0]
    planned = np.asarray(plan.state[-1], dtype=float) - np.r_[plan.state[0][:2], np.zeros(5)]
    result.t_release = t_rel
    result.release_after_start_s = t_rel - t_start
    result.origin_xz = [float(x) for x in origin]
    result.heading_rad = heading
    result.flown = {n: float(x) for n, x in zip(STATE_NAMES, flown, strict=True)}
    result.plan = {n: float(x) for n, x in zip(STATE_NAMES, planned, strict=True)}
    delta = {n: float(flown[i] - planned[i]) for i, n in enumerate(STATE_NAMES)}
    delta["t_release"] = result.release_after_start_s - plan.T
    delta["v"] = math.hypot(delta["vx_q"], delta["vz_q"])
    checks = ("t_release", "x_q", "z_q", "v", "theta", "alpha", "alpha_dot")
    result.delta = delta
    result.tolerance = {k: crit.tolerance(k) for k in checks}
    result.within = {k: bool(abs(delta[k]) <= crit.tolerance(k)) for k in checks}
    for k in checks:
        if not result.within[k]:
            reasons.append(f"|d{k}| = {abs(delta[k]):.3g} > {crit.tolerance(k):.3g}")
    result.success = all(result.within.values())
    return result
