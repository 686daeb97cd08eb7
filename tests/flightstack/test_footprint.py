"""The throw's footprint (flightstack/control/footprint.py): what the throw sweeps,
placed at an origin, against the geofence."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.config import RecoverConfig
from flightstack.control.footprint import fence_problems, throw_footprint, throw_sweep
from flightstack.control.recover import plan_recovery
from planner.config import PoleConfig, ThrowConfig, VehicleConfig
from planner.flight import plan_release_state, predict_flight

VEHICLE, POLE, RECOVER = VehicleConfig(), PoleConfig(), RecoverConfig()


@pytest.fixture(scope="module")
def plan():
    from planner.throw import plan_throw

    return plan_throw(VEHICLE, POLE, ThrowConfig())


@pytest.fixture(scope="module")
def sweep(plan):
    return throw_sweep(plan, VEHICLE, POLE, RECOVER, height=2.0)


@settings(max_examples=30, deadline=None)
@given(st.floats(-20, 20), st.floats(-20, 20), st.floats(0.0, 30.0))
def test_footprint_moves_with_the_origin_sideways(sweep, ox, oy, ground):
    """Translation invariance: moving the origin (and ground) moves every box by as
    much, and the pole's landing with it."""
    base = sweep.footprint([0.0, 0.0, 2.0], 0.0)
    fp = sweep.footprint([ox, oy, 2.0 + ground], ground)
    d = np.array([ox, oy, ground])
    for a, b in ((fp.vehicle_lo, base.vehicle_lo), (fp.vehicle_hi, base.vehicle_hi),
                 (fp.pole_lo, base.pole_lo), (fp.pole_hi, base.pole_hi),
                 (fp.pole_landing, base.pole_landing)):  # fmt: skip
        np.testing.assert_allclose(a, b + d, atol=1e-9)


def test_footprint_holds_the_plan_the_recovery_and_the_pole_flight(plan, sweep):
    """Against the pieces computed directly at the origin: the plan's path, the recovery
    reference planned at the release (thrust cut), the pole's flight to the ground."""
    o = np.array([1.0, -0.5, 2.0])
    fp = sweep.footprint(o, 0.0)
    X = plan.state
    path = o + np.column_stack([X[:, 0], np.zeros(len(X)), X[:, 1]])
    assert np.all(path >= fp.vehicle_lo - 1e-12) and np.all(path <= fp.vehicle_hi + 1e-12)
    x, z, vx, vz, theta = X[-1, :5]
    s_p = plan_release_state(plan).copy()
    s_p[0:3] += o
    a0 = VEHICLE.a_q_min * np.array([np.sin(theta), 0.0, np.cos(theta)]) - [0.0, 0.0, 9.81]
    traj, _ = plan_recovery(o + [x, 0, z], np.array([vx, 0, vz]), a0, s_p, RECOVER, POLE)
    assert np.all(traj.p1 >= fp.vehicle_lo - 1e-9) and np.all(traj.p1 <= fp.vehicle_hi + 1e-9)
    # the recovery climbs above the release (it cannot stop at once)
    assert fp.vehicle_hi[2] > path[:, 2].max() + 0.5
    flight = predict_flight(s_p, POLE, ground=0.0)
    np.testing.assert_allclose(fp.pole_landing, flight.states[-1, 0:3], atol=0.05)
    apex = flight.states[:, 2].max()
    assert fp.pole_hi[2] >= apex  # the upper tip is above the centre's apex
    # one-off and placed sweep agree
    one = throw_footprint(plan, o, VEHICLE, POLE, RECOVER, ground=0.0)
    np.testing.assert_allclose(one.vehicle_hi, fp.vehicle_hi, atol=1e-9)
    np.testing.assert_allclose(one.pole_hi, fp.pole_hi, atol=1e-9)


def test_a_higher_origin_lands_the_pole_further(sweep):
    near = sweep.footprint([0.0, 0.0, 1.5], 0.0).pole_landing[0]
    far = sweep.footprint([0.0, 0.0, 4.0], 0.0).pole_landing[0]
    assert far > near + 0.3


def test_fence_problems_name_the_face_and_the_excess(sweep):
    fp = sweep.footprint([0.0, 0.0, 2.0], 0.0)
    lo = np.minimum(fp.vehicle_lo, fp.pole_lo) - 0.01
    hi = np.maximum(fp.vehicle_hi, fp.pole_hi) + 0.01
    lo[2] = 0.0  # the ground: the pole ends on it, that is no crossing
    assert fence_problems(fp, lo, hi) == ([], [])
    ceiling = min(fp.vehicle_hi[2], fp.pole_hi[2]) - 0.3  # below both
    vehicle, pole = fence_problems(fp, lo, [hi[0], hi[1], ceiling])
    excess = fp.vehicle_hi[2] - ceiling
    assert vehicle == [
        f"the vehicle reaches z = {fp.vehicle_hi[2]:.2f} m, {excess:.2f} m beyond fence_max "
        f"{ceiling:.2f} m"
    ]
    assert pole == [
        f"the pole reaches z = {fp.pole_hi[2]:.2f} m, {fp.pole_hi[2] - ceiling:.2f} m beyond "
        f"fence_max {ceiling:.2f} m"
    ]
    # a wall the pole flies through but the vehicle never reaches: only the pole's line
    wall = fp.vehicle_hi[0] + 0.5
    vehicle, pole = fence_problems(fp, lo, [wall, hi[1], hi[2]])
    assert vehicle == [] and len(pole) == 1 and "x = " in pole[0] and "fence_max" in pole[0]


def test_a_throw_along_y_sweeps_the_room_along_y(plan, sweep):
    """[throw] heading_deg = 90: the sweep is the +x one turned a quarter about z: its
    x extent is the +x sweep's y extent and its y extent the +x sweep's x extent."""
    turned = throw_sweep(plan, VEHICLE, POLE, RECOVER, height=2.0, heading=np.pi / 2)
    o = np.array([1.0, -0.5, 2.0])
    a, b = sweep.footprint(o, 0.0), turned.footprint(o, 0.0)
    for lo, hi, lo_t, hi_t in ((a.vehicle_lo, a.vehicle_hi, b.vehicle_lo, b.vehicle_hi),
                               (a.pole_lo, a.pole_hi, b.pole_lo, b.pole_hi)):  # fmt: skip
        # (x, y) -> (-y, x) about the origin
        np.testing.assert_allclose(hi_t[1] - o[1], hi[0] - o[0], atol=1e-9)
        np.testing.assert_allclose(lo_t[1] - o[1], lo[0] - o[0], atol=1e-9)
        np.testing.assert_allclose(hi_t[0] - o[0], -(lo[1] - o[1]), atol=1e-9)
        np.testing.assert_allclose(lo_t[2], lo[2], atol=1e-9)
        np.testing.assert_allclose(hi_t[2], hi[2], atol=1e-9)
    land, land_t = a.pole_landing - o, b.pole_landing - o
    np.testing.assert_allclose(land_t, [-land[1], land[0], land[2]], atol=1e-9)
    assert land_t[1] > 3.0  # the pole comes down metres along +y
