"""The throw OCP (65): Fig. 5 reproduced, the design condition, infeasible requests,
the re-integration check, warm starts and the `flightstack plan` command."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flightstack.cli import main
from planner.config import load_planner_configs
from planner.errors import DesignConditionError, InfeasibleProblemError, VerificationError
from planner.models import G, normal_force_2d, throw_dynamics_2d
from planner.plan import save_plan
from planner.throw import (
    ThrowTranscription,
    build_plan,
    check_design_condition,
    plan_throw,
    transcription,
    verification_report,
)


@pytest.fixture(scope="module")
def cfg():
    return load_planner_configs()


@pytest.fixture(scope="module")
def plan(cfg):
    return plan_throw(cfg.vehicle, cfg.pole, cfg.throw)


def test_fig5_final_state_and_input_are_met(plan, cfg):
    assert plan.solver["status"] == "Solve_Succeeded"
    np.testing.assert_allclose(plan.state[-1], cfg.throw.s_T, atol=1e-6)
    np.testing.assert_allclose(plan.input[-1], cfg.throw.u_T, atol=1e-6)
    np.testing.assert_allclose(plan.state[0], 0.0, atol=1e-12)  # hover at the origin
    np.testing.assert_allclose(plan.input[0], [G, 0.0], atol=1e-12)
    assert plan.T == pytest.approx(2.5) and len(plan.t) == cfg.throw.nodes + 1


def test_fig5_normal_force_and_bounds(plan, cfg):
    fn = plan.F_N_per_mass
    assert fn.min() >= -1e-6  # the pole stays on the vehicle ...
    assert abs(fn[-1]) < cfg.throw.F_N_tol  # ... until T, where it is released
    v = cfg.vehicle
    assert plan.input[:, 0].min() >= v.a_q_min - 1e-7 and plan.input[:, 0].max() <= v.a_q_max + 1e-7
    assert np.abs(plan.input[:, 1]).max() <= v.omega_max + 1e-7
    # F_N in the file is (64) of the file's states and inputs.
    for k in (0, 37, 99):
        assert fn[k] == pytest.approx(normal_force_2d(plan.state[k], plan.input[k], plan.L))
    # The seed's Fig. 5 shape: the vehicle dips first, then climbs to the release.
    assert plan.state[:, 1].min() < -0.5 and plan.state[:, 3].max() > 5.0


def test_fig5_reintegration_error_below_one_centimetre(plan, cfg):
    """Independently of planner.throw: integrate Plan.input_at over [0, T] in one call."""
    sol = solve_ivp(
        lambda t, s: throw_dynamics_2d(s, plan.input_at(t), plan.L),
        (0.0, plan.T), np.zeros(7), method="DOP853", rtol=1e-10, atol=1e-12,
    )  # fmt: skip
    e = sol.y[:, -1] - plan.state[-1]
    assert np.hypot(e[0], e[1]) < 0.01
    assert max(abs(e[4]), abs(e[5])) < 0.01
    v = plan.verification
    assert v["final_error_pos_m"] < 0.01 and v["final_error_ang_rad"] < 0.01
    assert v["final_error_pos_m"] == pytest.approx(np.hypot(e[0], e[1]), rel=0.05, abs=1e-7)


def test_cost_is_the_integral_of_65_along_the_trajectory(plan, cfg):
    w = cfg.throw.weights

    def rhs(t, s):
        u = plan.input_at(t)
        cost = w.alpha * s[5] ** 2 + w.a_q * (u[0] - G) ** 2 + w.omega_y * u[1] ** 2
        return np.r_[throw_dynamics_2d(s[:7], u, plan.L), cost]

    sol = solve_ivp(rhs, (0, plan.T), np.zeros(8), method="DOP853", rtol=1e-10, atol=1e-12)
    assert plan.solver["cost"] == pytest.approx(sol.y[7, -1], rel=1e-4)


def test_design_condition_error_names_the_half_length_that_satisfies_it(cfg):
    throw = dataclasses.replace(cfg.throw, u_T=(5.0, 2.5))
    with pytest.raises(DesignConditionError) as exc:
        plan_throw(cfg.vehicle, cfg.pole, throw)
    msg = str(exc.value)
    assert "\n" not in msg
    L_fix = float(re.search(r"half-length L = ([0-9.]+) m", msg).group(1))
    a_fix = float(re.search(r"a_T = u_T\[0\] = ([0-9.]+)", msg).group(1))
    assert normal_force_2d(np.array(throw.s_T), np.array(throw.u_T), L_fix) == pytest.approx(
        0.0, abs=1e-3
    )
    assert normal_force_2d(
        np.array(throw.s_T), np.array([a_fix, 2.5]), cfg.pole.L
    ) == pytest.approx(0.0, abs=1e-3)
    # The shipped configs satisfy it.
    assert abs(check_design_condition(cfg.pole, cfg.throw)) < cfg.throw.F_N_tol


def test_final_input_outside_bounds_is_refused_before_solving(cfg):
    throw = dataclasses.replace(cfg.throw, u_T=(4.48, 12.0))
    with pytest.raises(InfeasibleProblemError, match="omega_y = 12 rad/s exceeds"):
        transcription(100).solve(cfg.vehicle, cfg.pole, throw)


def test_infeasible_T_exits_nonzero_with_ipopts_status_in_one_line(tmp_path, capsys):
    out = tmp_path / "plan.json"
    rc = main(["plan", "--T", "0.4", "--nodes", "20", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc != 0 and not out.exists()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    assert re.search(r"Ipopt could not solve .*: (Infeasible|Restoration|Maximum|Local)", lines[0])


def test_bad_config_flag_exits_nonzero_in_one_line(tmp_path, capsys):
    rc = main(["plan", "--nodes", "3", "--out", str(tmp_path / "p.json")])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "'nodes' = 3 is outside the allowed range [10, 2000]" in err


def test_coarse_plan_fails_verification_and_is_not_written(cfg, tmp_path):
    """10 intervals, 1 RK4 step each: the shooting error exceeds 1 cm / 0.01 rad."""
    throw = dataclasses.replace(cfg.throw, nodes=10, substeps=1)
    with pytest.raises(VerificationError, match="plan not written"):
        plan_throw(cfg.vehicle, cfg.pole, throw, ThrowTranscription(10, 1, throw.input_lag))


def test_corrupted_input_is_refused_by_save_plan(plan, cfg, tmp_path):
    bad = dataclasses.replace(plan, input=plan.input.copy())
    bad.input[40, 0] += 0.5  # half a m/s^2 at one node
    bad.verification = verification_report(bad.t, bad.state, bad.input, bad.L, cfg.throw)
    assert bad.verification["final_error_pos_m"] > 0.01
    out = tmp_path / "bad.json"
    with pytest.raises(VerificationError):
        save_plan(bad, out)
    assert not out.exists()
    good = tmp_path / "good.json"
    save_plan(plan, good)
    assert good.exists()


def test_warm_start_reaches_the_cold_solution_in_fewer_iterations(cfg):
    trans = transcription(cfg.throw.nodes, lag=cfg.throw.input_lag)
    base = trans.solve(cfg.vehicle, cfg.pole, cfg.throw)
    s_T = np.array(cfg.throw.s_T) + [0.03, -0.04, 0.0, 0.0, 0.02, -0.02, 0.0]
    throw = dataclasses.replace(cfg.throw, s_T=tuple(s_T))
    warm = trans.solve(cfg.vehicle, cfg.pole, throw, warm=base)
    cold = trans.solve(cfg.vehicle, cfg.pole, throw)
    assert warm.success and cold.success
    np.testing.assert_allclose(warm.X, cold.X, atol=1e-5)
    np.testing.assert_allclose(warm.U, cold.U, atol=1e-4)
    assert warm.cost == pytest.approx(cold.cost, rel=1e-7)
    assert warm.iterations < cold.iterations
    np.testing.assert_allclose(warm.X[-1], s_T, atol=1e-7)
    plan = build_plan(warm, cfg.vehicle, cfg.pole, throw)
    assert plan.verification["final_error_pos_m"] < 0.01


@pytest.mark.slow
def test_flightstack_plan_command_writes_plan_and_figure(tmp_path):
    out, png = tmp_path / "plan.json", tmp_path / "plan.png"
    proc = subprocess.run(
        [sys.executable, "-m", "flightstack.cli", "plan", "--out", str(out), "--plot", str(png),
         "--catch-height", "1.5"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["format"] == "pole-throw-plan/1"
    assert png.stat().st_size > 20_000 and png.read_bytes()[:4] == b"\x89PNG"
    text = proc.stdout
    assert "Solve_Succeeded" in text and "re-integration at T" in text
    assert "apex z =" in text and "lands" in text and "lower tip through z = 1.5 m" in text
    m = re.search(r"lower tip through z = 1.5 m at .* (\d+) deg from vertical \(a cup", text)
    assert m is not None and 70 < int(m[1]) < 90, text  # Fig. 5's pole comes down near flat


@pytest.mark.parametrize("lag", [False, True], ids=["seed", "input lag"])
def test_hand_assembled_derivatives_equal_casadi_ad(lag):
    """grad_f, jac_g and the Lagrangian Hessian given to Ipopt equal CasADi's own AD of the
    NLP (the scatter of overlapping interval blocks is where a bug would hide)."""
    import casadi as ca

    tr = ThrowTranscription(6, 2, lag)
    nlp = tr._nlp
    x, p = nlp["x"], nlp["p"]
    lam_f, lam_g = ca.MX.sym("lf"), ca.MX.sym("lg", tr.n_g)
    lag = lam_f * nlp["f"] + ca.dot(lam_g, nlp["g"])
    ref = ca.Function(
        "ref", [x, p, lam_f, lam_g],
        [ca.gradient(nlp["f"], x), ca.jacobian(nlp["g"], x), ca.triu(ca.hessian(lag, x)[0])],
    )  # fmt: skip
    rng = np.random.default_rng(3)
    for _ in range(3):
        xv = rng.normal(size=tr.n_w)
        pv = [2.5, 0.62, 1.5, 1.0, 8.0, 0.03, 0.05]
        lf, lg = rng.normal(), rng.normal(size=tr.n_g)
        g_ref, J_ref, H_ref = (np.asarray(ca.densify(v)) for v in ref(xv, pv, lf, lg))
        _, grad = tr._derivs["grad_f"](xv, pv)
        _, jac = tr._derivs["jac_g"](xv, pv)
        hess = tr._derivs["hess_lag"](xv, pv, lf, lg)
        np.testing.assert_allclose(np.asarray(grad).ravel(), g_ref.ravel(), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(np.asarray(ca.densify(jac)), J_ref, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(np.asarray(ca.densify(hess)), H_ref, rtol=1e-9, atol=1e-9)
