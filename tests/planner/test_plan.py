"""The plan file: exact format, round trip, validation, interpolation."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from planner.config import load_planner_configs
from planner.errors import PlanFileError
from planner.models import throw_dynamics_2d
from planner.plan import INPUT_NAMES, STATE_NAMES, load_plan, save_plan
from planner.throw import plan_throw


@pytest.fixture(scope="module")
def plan():
    c = load_planner_configs()
    return plan_throw(c.vehicle, c.pole, c.throw)


@pytest.fixture()
def plan_file(plan, tmp_path):
    return save_plan(plan, tmp_path / "plan.json")


def test_file_has_exactly_the_design_format(plan_file):
    data = json.loads(plan_file.read_text())
    assert set(data) == {"format", "t", "state", "input", "F_N_per_mass", "params", "solver",
                         "verification"}  # fmt: skip
    assert data["format"] == "pole-throw-plan/1"
    assert list(data["state"]) == list(STATE_NAMES)
    assert list(data["input"]) == ["a_q", "omega_y"] == list(INPUT_NAMES)
    assert set(data["solver"]) == {"status", "iterations", "solve_time_s", "cost"}
    p = data["params"]
    assert p["L"] == 0.62 and p["m_p"] == 0.02 and p["g"] == 9.81 and p["T"] == 2.5
    assert set(p["bounds"]) == {"a_q_min", "a_q_max", "omega_max"}
    assert p["input_lag"] == {"thrust_tau": 0.02, "rate_tau": 0.02, "ang_accel_max": 200.0}
    assert set(p["weights"]) == {"alpha", "a_q", "omega_y"}
    assert data["t"][0] == 0.0 and data["t"][-1] == 2.5
    assert len(data["F_N_per_mass"]) == len(data["t"]) == len(data["state"]["theta"])
    assert data["verification"]["final_error_pos_m"] < 0.01


def test_round_trip(plan, plan_file):
    back = load_plan(plan_file)
    np.testing.assert_array_equal(back.t, plan.t)
    np.testing.assert_array_equal(back.state, plan.state)
    np.testing.assert_array_equal(back.input, plan.input)
    np.testing.assert_array_equal(back.F_N_per_mass, plan.F_N_per_mass)
    assert back.solver == plan.solver and back.params["L"] == plan.L


def _mutate(plan_file, fn):
    data = json.loads(plan_file.read_text())
    fn(data)
    plan_file.write_text(json.dumps(data))
    return plan_file


@pytest.mark.parametrize(
    ("mutation", "pattern"),
    [
        (lambda d: d.update(format="pole-throw-plan/2"), r"field 'format' = 'pole-throw-plan/2'"),
        (lambda d: d["state"].pop("alpha"), r"field 'state\.'alpha' is missing"),
        (lambda d: d["input"]["a_q"].pop(), r"'input\.'a_q' has 100 values, expected 101"),
        (lambda d: d["state"]["theta"].__setitem__(3, "x"), r"'state\.'theta'\[3\] = 'x' is not"),
        (lambda d: d["t"].__setitem__(5, 0.0), r"field 't' must start at 0 and increase"),
        (lambda d: d["params"].pop("L"), r"field 'params\.L' = None must be a positive number"),
        (lambda d: d["solver"].pop("cost"), r"field 'solver' must be an object with"),
        (lambda d: d["state"].update(beta=[0.0]), r"field 'state' has unknown entries \['beta'\]"),
        (lambda d: d["params"].update(T=3.0), r"'params\.T' = 3\.0 differs from the last t"),
    ],
)
def test_validation_names_file_and_field(plan_file, mutation, pattern):
    _mutate(plan_file, mutation)
    with pytest.raises(PlanFileError, match=pattern) as exc:
        load_plan(plan_file)
    assert str(plan_file) in str(exc.value) and "\n" not in str(exc.value)


def test_nan_and_broken_files_are_rejected(plan_file, tmp_path):
    text = plan_file.read_text().replace('"F_N_per_mass": [', '"F_N_per_mass": [NaN, ', 1)
    bad = tmp_path / "nan.json"
    bad.write_text(text)
    with pytest.raises(PlanFileError, match=r"'F_N_per_mass'"):
        load_plan(bad)
    bad.write_text("{not json")
    with pytest.raises(PlanFileError, match="not valid JSON"):
        load_plan(bad)
    with pytest.raises(PlanFileError, match="no such plan file"):
        load_plan(tmp_path / "missing.json")
    bad.write_text("[1, 2]")
    with pytest.raises(PlanFileError, match="not a JSON object"):
        load_plan(bad)


def test_input_at_is_linear_between_nodes_and_held_outside(plan):
    k = 17
    tm = 0.5 * (plan.t[k] + plan.t[k + 1])
    np.testing.assert_allclose(plan.input_at(tm), 0.5 * (plan.input[k] + plan.input[k + 1]))
    np.testing.assert_allclose(plan.input_at(plan.t[k]), plan.input[k])
    np.testing.assert_allclose(plan.input_at(-1.0), plan.input[0])
    np.testing.assert_allclose(plan.input_at(plan.T + 1.0), plan.input[-1])


def test_state_at_matches_nodes_and_the_model_between_them(plan):
    for k in (0, 10, 99, 100):
        np.testing.assert_allclose(plan.state_at(plan.t[k]), plan.state[k], atol=1e-12)
    k = 60
    t0, t1 = plan.t[k], plan.t[k + 1]
    sol = solve_ivp(
        lambda t, s: throw_dynamics_2d(s, plan.input_at(t), plan.L),
        (t0, t1), plan.state[k], method="DOP853", rtol=1e-11, atol=1e-12, dense_output=True,
    )  # fmt: skip
    for s in (0.25, 0.5, 0.8):
        t = t0 + s * (t1 - t0)
        np.testing.assert_allclose(plan.state_at(t), sol.sol(t), atol=1e-5)
    np.testing.assert_allclose(plan.state_at(plan.T + 5), plan.state[-1])


@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(ts=st.lists(st.floats(-1.0, 4.0), min_size=1, max_size=40))
def test_states_and_inputs_at_many_times_are_those_at_each(plan, ts):
    # the throw controller's reference on its tick grid, in one pass; the Hermite
    # interpolation written out here for each time, the slopes the model's
    states, inputs = plan.states_at(ts), plan.inputs_at(ts)
    assert states.shape == (len(ts), 7) and inputs.shape == (len(ts), 2)
    for t, s, u in zip(ts, states, inputs, strict=True):
        tc = min(max(t, 0.0), plan.T)
        k = min(int(np.searchsorted(plan.t, tc, side="right")) - 1, len(plan.t) - 2)
        h = plan.t[k + 1] - plan.t[k]
        r = (tc - plan.t[k]) / h
        d0 = throw_dynamics_2d(plan.state[k], plan.input[k], plan.L)
        d1 = throw_dynamics_2d(plan.state[k + 1], plan.input[k + 1], plan.L)
        want = (
            (2 * r**3 - 3 * r**2 + 1) * plan.state[k]
            + (r**3 - 2 * r**2 + r) * h * d0
            + (-2 * r**3 + 3 * r**2) * plan.state[k + 1]
            + (r**3 - r**2) * h * d1
        )
        np.testing.assert_allclose(s, want, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(plan.state_at(t), s, rtol=1e-13, atol=1e-13)
        np.testing.assert_array_equal(u, plan.input_at(t))


def test_states_at_the_nodes_are_the_nodes(plan):
    np.testing.assert_allclose(plan.states_at(plan.t), plan.state, rtol=1e-13, atol=1e-13)


def test_a_plan_says_which_inner_loop_it_was_made_for(plan):
    from planner.config import VehicleConfig

    vehicle = VehicleConfig()  # the shipped defaults, which the fixture's plan was made for
    assert plan.inner_loop_mismatch(vehicle) is None
    slow = dataclasses.replace(vehicle, rate_tau=0.06, ang_accel_max=150.0)
    text = plan.inner_loop_mismatch(slow)
    assert "rate_tau 20 ms (vehicle.toml 60)" in text and "ang_accel_max 200" in text
    assert "thrust_tau" not in text
    seed = dataclasses.replace(plan, params={**plan.params, "input_lag": None})
    assert "without the vehicle's inner-loop lag" in seed.inner_loop_mismatch(vehicle)
