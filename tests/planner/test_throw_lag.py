"""The throw planned within the vehicle's inner loop (``ThrowConfig.input_lag``).

The vehicle's thrust and body rates follow their commands with first-order lags; they
fly the plan's piecewise-linear input u exactly when the command is c = u + tau du/dt.
A lag-aware plan keeps those commands within the input bounds and its angular
acceleration within ang_accel_max, so a lagged inner loop fed them, clipped to what the
vehicle can do, arrives at s_T; the seed's plan (65) alone asks for more at its end.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from planner.config import load_planner_configs
from planner.models import throw_dynamics_2d
from planner.throw import plan_throw


@pytest.fixture(scope="module")
def cfg():
    return load_planner_configs(None)


def _commands(plan, taus):
    """Per interval the commands at its two ends, c = u + tau du/dt, and the slopes."""
    t, U = np.asarray(plan.t), np.asarray(plan.input)
    slope = np.diff(U, axis=0) / np.diff(t)[:, None]
    return U[:-1] + taus * slope, U[1:] + taus * slope, slope


def _fly_lagged(plan, vehicle, L):
    """The 2D model driven by the lagged inputs w' = (c - w) / tau, c clipped to the
    vehicle's bounds: the state at T."""
    taus = np.array([vehicle.thrust_tau, vehicle.rate_tau])
    lo = np.array([vehicle.a_q_min, -vehicle.omega_max])
    hi = np.array([vehicle.a_q_max, vehicle.omega_max])
    t, U = np.asarray(plan.t), np.asarray(plan.input)
    y = np.r_[np.zeros(7), U[0]]  # hover, the lag settled on the first input
    for k in range(len(t) - 1):
        t0, t1, u0, u1 = t[k], t[k + 1], U[k], U[k + 1]
        slope = (u1 - u0) / (t1 - t0)

        def rhs(tt, yy, t0=t0, u0=u0, slope=slope):
            c = np.clip(u0 + slope * (tt - t0) + taus * slope, lo, hi)
            w = yy[7:]
            return np.r_[throw_dynamics_2d(yy[:7], w, L), (c - w) / taus]

        y = solve_ivp(rhs, (t0, t1), y, method="DOP853", rtol=1e-9, atol=1e-11).y[:, -1]
    return y[:7]


@settings(max_examples=3, deadline=None)
@given(tau_a=st.floats(0.01, 0.1), tau_w=st.floats(0.01, 0.1))
def test_the_lag_aware_plan_asks_only_what_the_vehicle_can_do(cfg, tau_a, tau_w):
    vehicle = dataclasses.replace(cfg.vehicle, thrust_tau=tau_a, rate_tau=tau_w)
    plan = plan_throw(vehicle, cfg.pole, cfg.throw)
    c0, c1, slope = _commands(plan, np.array([tau_a, tau_w]))
    c = np.r_[c0, c1]
    tol = 1e-7  # relative: Ipopt's constraint tolerance
    assert c[:, 0].min() >= vehicle.a_q_min * (1 - tol)
    assert c[:, 0].max() <= vehicle.a_q_max * (1 + tol)
    assert np.abs(c[:, 1]).max() <= vehicle.omega_max * (1 + tol)
    assert np.abs(slope[:, 1]).max() <= vehicle.ang_accel_max * (1 + tol)
    np.testing.assert_allclose(plan.state[-1], cfg.throw.s_T, atol=1e-6)
    # The lagged inner loop fed those commands flies the plan to its release.
    x_T = _fly_lagged(plan, vehicle, cfg.pole.L)
    assert np.hypot(*(x_T[:2] - plan.state[-1][:2])) < 0.005
    assert np.abs(x_T[4:6] - plan.state[-1][4:6]).max() < 0.005


def test_the_seeds_plan_asks_a_slow_inner_loop_for_more_than_it_has(cfg):
    """60 ms lags: (65) alone needs commands beyond the bounds and misses s_T when the
    vehicle clips them; the lag-aware plan of the same request does not."""
    vehicle = dataclasses.replace(cfg.vehicle, thrust_tau=0.06, rate_tau=0.06)
    seed = plan_throw(vehicle, cfg.pole, dataclasses.replace(cfg.throw, input_lag=False))
    aware = plan_throw(vehicle, cfg.pole, cfg.throw)
    c0, _, slope = _commands(seed, np.array([0.06, 0.06]))
    assert c0[:, 0].min() < vehicle.a_q_min - 5.0  # m/s^2 below what the rotors make
    assert np.abs(slope[:, 1]).max() > vehicle.ang_accel_max
    miss = {}
    for name, plan in (("seed", seed), ("aware", aware)):
        x_T = _fly_lagged(plan, vehicle, cfg.pole.L)
        miss[name] = max(np.hypot(*(x_T[:2] - plan.state[-1][:2])), abs(x_T[4] - plan.state[-1][4]))
    assert miss["seed"] > 0.02 and miss["aware"] < 0.005, miss
    # The price: a little more of the cost (65) for the same release.
    assert seed.solver["cost"] < aware.solver["cost"] < 1.1 * seed.solver["cost"]


def test_the_figure_draws_the_commands_the_plan_was_checked_with(cfg):
    from planner.plot import _lag_commands

    plan = plan_throw(cfg.vehicle, cfg.pole, cfg.throw)
    taus = np.array([cfg.vehicle.thrust_tau, cfg.vehicle.rate_tau])
    tt, c = _lag_commands(np.asarray(plan.t), np.asarray(plan.input), taus)
    c0, c1, _ = _commands(plan, taus)
    np.testing.assert_array_equal(c[0::3], c0)
    np.testing.assert_array_equal(c[1::3], c1)
    assert np.isnan(c[2::3]).all() and np.isnan(tt[2::3]).all()
    np.testing.assert_array_equal(tt[0::3], plan.t[:-1])
