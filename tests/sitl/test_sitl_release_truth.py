"""The world reports the truth at the release's own substep (for the truth log's exact
release state, issue 4's success criterion), whatever the step size."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.config import PoleConfig, VehicleConfig
from planner.models import G
from sitl.world import PhysicsConfig, World

VEH = VehicleConfig()


def pushed(n_vehicles: int = 1) -> World:
    """Hover start, let go, the pole pushed hard and the thrust low: it leaves in < 1 s."""
    w = World(VEH, PoleConfig(), PhysicsConfig(start="hover"), n_vehicles=n_vehicles)
    for i in range(n_vehicles):
        w.set_held(i, False)
        w.command(i, (0.0, 0.0, 0.0), VEH.accel_to_thrust(G / w.physics.thrust_mismatch))
    w.push_pole(3.2)
    w.command(0, (0.2, -0.4, 0.1), 0.55)
    return w


def dicts(messages) -> list[tuple[str, dict]]:
    return [(topic, msg.to_dict()) for topic, msg in messages]


@given(chunk=st.integers(2, 40), n_vehicles=st.sampled_from([1, 2]))
@settings(max_examples=8, deadline=None)
def test_release_event_carries_the_truth_at_its_substep(chunk, n_vehicles):
    big, fine = pushed(n_vehicles), pushed(n_vehicles)
    release = None
    while release is None and big.t < 1.5:
        release = next((e for e in big.step(chunk * big.h) if e.kind == "release"), None)
    assert release is not None and release.truth
    fine_release = None
    while fine_release is None and fine.t < 1.5:
        fine_release = next((e for e in fine.step(fine.h) if e.kind == "release"), None)
    assert fine_release is not None and fine.t == release.t  # stepping one substep at a time
    assert dicts(release.truth) == dicts(fine.truth_messages())
    got = dict(dicts(release.truth))
    assert got["/truth/contact"]["attached"] is False and got["/truth/contact"]["F_N"] == 0.0
    assert got["/truth/pole"]["attached"] is False
    assert all(d["t"] == release.t for d in got.values())
    # the pole's state at the release is the attached state continued (attached_to_free)
    before = pushed(n_vehicles)
    before.step(release.t - before.h)
    pole_before = dict(dicts(before.truth_messages()))["/truth/pole"]
    for key in ("p", "v"):
        assert got["/truth/pole"][key] == pytest.approx(pole_before[key], abs=0.02)


def test_other_events_carry_no_truth():
    w = pushed()
    events = []
    while w.t < 3.0:
        events += w.step(10 * w.h)
    kinds = {e.kind for e in events}
    assert "release" in kinds and len(kinds) > 1
    for e in events:
        assert bool(e.truth) == (e.kind in ("release", "fell_off")), e.kind
