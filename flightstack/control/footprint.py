"""Where a throw takes the vehicle and the pole, worked out before it is flown.

From a throw's origin (where the throw begins): the vehicle along the plan, then
its recovery (the reference :func:`recover.plan_recovery` would plan at the
planned release, with the thrust cut to ``a_q_min`` as the throw controller cuts
it), and the pole's free flight from the planned release state with drag until it
lands. Against the geofence this says before the balance, in metres, whether the
room is big enough: the geofence monitor would otherwise abort in the middle of
the throw, with the pole in the air.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightstack.config import RecoverConfig
from flightstack.control.recover import plan_recovery
from planner.config import PoleConfig, VehicleConfig
from planner.flight import plan_release_state, predict_flight
from planner.frames import yaw_rotation
from planner.models import G

AXES = "xyz"


@dataclass(frozen=True)
class Footprint:
    """Bounding boxes (world frame, m) of what the throw sweeps."""

    vehicle_lo: np.ndarray  # the vehicle's position: throw, then recovery to rest
    vehicle_hi: np.ndarray
    pole_lo: np.ndarray  # both tips of the pole in free flight, until it lands
    pole_hi: np.ndarray
    pole_landing: np.ndarray  # the pole's centre when its lowest point reaches the ground


@dataclass(frozen=True)
class ThrowSweep:
    """The throw's paths relative to its origin, worked out once (~20 ms: before the
    loop, not in a tick); :meth:`footprint` places them at an origin in O(samples)."""

    vehicle: np.ndarray  # (M, 3) vehicle positions, throw then recovery
    pole_p: np.ndarray  # (K, 3) pole centre in free flight, down to far below the origin
    pole_n: np.ndarray  # (K, 3) its axis
    L: float

    def footprint(self, origin, ground: float = 0.0) -> Footprint:
        o = np.asarray(origin, dtype=float).reshape(3)
        veh = self.vehicle + o
        p = self.pole_p + o
        n = self.pole_n
        low = p[:, 2] - self.L * np.abs(n[:, 2])  # the pole's lowest point
        hit = np.flatnonzero(low <= ground)
        k = int(hit[0]) + 1 if hit.size else len(p)
        p, n = p[:k], n[:k]
        tips = np.vstack([p + self.L * n, p - self.L * n])
        return Footprint(
            veh.min(axis=0), veh.max(axis=0), tips.min(axis=0), tips.max(axis=0), p[-1].copy()
        )


def throw_sweep(
    plan,
    vehicle: VehicleConfig,
    pole: PoleConfig,
    recover: RecoverConfig,
    height: float = 2.0,
    depth: float = 12.0,
    heading: float = 0.0,
) -> ThrowSweep:
    """The paths of the throw of ``plan`` relative to its origin, in the vertical plane
    along ``heading`` (rad, from +x toward +y; the xz-plane at 0).

    The recovery is planned as from an origin ``height`` above the ground (its pole
    prediction stops at the ground; the sides and the top of its path do not depend
    on it otherwise); the pole's flight is followed ``depth`` below the origin, so
    :meth:`ThrowSweep.footprint` can stop it at any ground under an origin.
    """
    o = np.array([0.0, 0.0, height])
    X = np.asarray(plan.state, dtype=float)
    path = np.column_stack([X[:, 0], np.zeros(len(X)), X[:, 1]])
    x, z, vx, vz, theta = (float(v) for v in X[-1, :5])
    p_rel = o + np.array([x, 0.0, z])
    v_rel = np.array([vx, 0.0, vz])
    a_rel = vehicle.a_q_min * np.array([math.sin(theta), 0.0, math.cos(theta)])
    a_rel[2] -= G
    s_p = plan_release_state(plan).copy()
    s_p[0:3] += o
    traj, _ = plan_recovery(p_rel, v_rel, a_rel, s_p, recover, pole)
    rec = np.array([traj.at(t)[0] for t in np.linspace(0.0, traj.T, 60)]) - o
    flight = predict_flight(s_p, pole, ground=height - depth, max_time=10.0)
    Rz = yaw_rotation(heading)
    return ThrowSweep(
        np.vstack([path, rec]) @ Rz.T,
        (flight.states[:, 0:3] - o) @ Rz.T,
        flight.states[:, 6:9] @ Rz.T,
        float(pole.L),
    )


def throw_footprint(
    plan,
    origin,
    vehicle: VehicleConfig,
    pole: PoleConfig,
    recover: RecoverConfig,
    ground: float = 0.0,
    heading: float = 0.0,
) -> Footprint:
    """What the throw of ``plan`` from ``origin`` sweeps (one-off: the sweep, placed)."""
    o = np.asarray(origin, dtype=float).reshape(3)
    sweep = throw_sweep(
        plan, vehicle, pole, recover, height=max(o[2] - ground, 0.0), heading=heading
    )
    return sweep.footprint(o, ground)


def throw_origin(p, z_low: float, balance) -> np.ndarray:
    """Where the balance takes the vehicle from ``p`` before the throw: as high as the
    plan's dip ``z_low`` (its lowest z relative to the origin) needs ``[balance]
    ground_clearance_m`` above ``ground_z``."""
    o = np.array(p, dtype=float).reshape(3)
    o[2] = max(o[2], balance.ground_z + balance.ground_clearance_m - z_low)
    return o


def outside(lo, hi, fence_min, fence_max, what: str) -> list[str]:
    """One line per fence face that the box ``lo .. hi`` crosses."""
    out = []
    for i, axis in enumerate(AXES):
        if lo[i] < fence_min[i]:
            out.append(
                f"{what} reaches {axis} = {lo[i]:.2f} m, "
                f"{fence_min[i] - lo[i]:.2f} m beyond fence_min {fence_min[i]:.2f} m"
            )
        if hi[i] > fence_max[i]:
            out.append(
                f"{what} reaches {axis} = {hi[i]:.2f} m, "
                f"{hi[i] - fence_max[i]:.2f} m beyond fence_max {fence_max[i]:.2f} m"
            )
    return out


def fence_problems(fp: Footprint, fence_min, fence_max) -> tuple[list[str], list[str]]:
    """(vehicle lines, pole lines): where the vehicle (the geofence monitor would abort
    the throw) and the pole (it flies out of the flight area) cross the fence."""
    lo, hi = np.asarray(fence_min, dtype=float), np.asarray(fence_max, dtype=float)
    vehicle = outside(fp.vehicle_lo, fp.vehicle_hi, lo, hi, "the vehicle")
    # the pole's lowest point stops at the ground: only the sides and the ceiling count
    pole_lo = fp.pole_lo.copy()
    pole_lo[2] = max(pole_lo[2], lo[2])
    pole = outside(pole_lo, fp.pole_hi, lo, hi, "the pole")
    return vehicle, pole
