"""flightstack.analysis and `flightstack analyze` on synthetic runs written with RunLogger.

The synthetic run flies a plan exactly (truth built from the plan's own 2D states)
except for injected errors: a release-time shift and an x offset. The criterion of
issue 4 must pass or fail exactly as those errors sit inside or outside its tolerances.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from flightstack.analysis import (
    RunData,
    ThrowCriteria,
    TopicData,
    analyze_directory,
    analyze_run,
    evaluate_throw,
    load_run,
)
from flightstack.analysis.report import wilson_interval
from flightstack.cli import main as cli_main
from flightstack.estimation.pole_ekf import PoleEstimateMsg
from flightstack.estimation.vehicle import VehicleEstimateMsg
from flightstack.messages import LoopTiming, ThrowTracking
from flightstack.mocap import MocapBody
from flightstack.telemetry import Setpoint, TelemetryAttitude
from planner.models import G, throw_dynamics_2d
from planner.plan import FORMAT, INPUT_NAMES, STATE_NAMES, Plan
from runlog import RunLogger, to_ns
from sitl.truth import TruthContact, TruthPole, TruthVehicle

L = 0.62
M_P = 0.02
T = 1.0
T_BALANCE = 1.0  # throw starts at this sim time
RATE = 100.0
SIGMA = 0.0025  # logged estimate std: 2 sigma = 5 mm covers the 4 mm synthetic error


def make_plan(path: Path, nodes: int = 51) -> dict:
    """A dynamically consistent plan: RK4 of (51)-(60) under smooth inputs."""
    t = np.linspace(0.0, T, nodes)
    u = np.column_stack([G + 3.0 * t, 1.5 * np.sin(np.pi * t)])
    s = np.zeros((nodes, 7))
    for k in range(nodes - 1):
        h = t[k + 1] - t[k]
        um = 0.5 * (u[k] + u[k + 1])
        k1 = throw_dynamics_2d(s[k], u[k], L)
        k2 = throw_dynamics_2d(s[k] + h / 2 * k1, um, L)
        k3 = throw_dynamics_2d(s[k] + h / 2 * k2, um, L)
        k4 = throw_dynamics_2d(s[k] + h * k3, u[k + 1], L)
        s[k + 1] = s[k] + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    a_q, theta, alpha, ad = u[:, 0], s[:, 4], s[:, 5], s[:, 6]
    fn = a_q - 0.75 * a_q * np.sin(alpha - theta) ** 2 - L * ad**2 * np.cos(alpha - theta)
    data = {
        "format": FORMAT,
        "t": t.tolist(),
        "state": {n: s[:, i].tolist() for i, n in enumerate(STATE_NAMES)},
        "input": {n: u[:, i].tolist() for i, n in enumerate(INPUT_NAMES)},
        "F_N_per_mass": fn.tolist(),
        "params": {"L": L, "m_p": M_P, "g": G, "T": T},
        "solver": {"status": "synthetic", "iterations": 0, "solve_time_s": 0.0, "cost": 0.0},
    }
    path.write_text(json.dumps(data))
    return data


def _plan_state(plan: dict, t: float) -> np.ndarray:
    tt = np.asarray(plan["t"])
    return np.array([np.interp(t, tt, plan["state"][n]) for n in STATE_NAMES])


def make_run(
    run_dir: Path,
    dx: float = 0.0,
    dt_release: float = 0.0,
    *,
    with_truth: bool = True,
    with_estimate: bool = True,
) -> Path:
    """plan.json, run.mcap and sitl.mcap of one synthetic throw."""
    run_dir.mkdir(parents=True, exist_ok=True)
    plan = make_plan(run_dir / "plan.json")
    origin = np.array([0.3, -0.2, 1.0])
    t_release = T_BALANCE + T + dt_release
    t_end = t_release + 0.5
    run = RunLogger(run_dir / "run.mcap", clock="sim", run={"seed": 5})
    truth = RunLogger(run_dir / "sitl.mcap", clock="sim", run={"seed": 5}) if with_truth else None
    frame = 0
    seq = 0
    prev_phase = ""
    for k in range(int(round(t_end * 400)) + 1):
        t = k / 400.0
        tau = min(max(t - T_BALANCE, 0.0), T + max(dt_release, 0.0))
        s = _plan_state(plan, tau)
        if t > t_release:  # free flight: vehicle holds its last state, the pole keeps going
            s = _plan_state(plan, T)
        x, z, vx, vz, theta, alpha, alpha_dot = s
        p_q = origin + [x + dx * min(tau / T, 1.0), 0.0, z]  # the error grows over the throw
        q = [math.cos(theta / 2), 0.0, math.sin(theta / 2), 0.0]
        n = [math.sin(alpha), 0.0, math.cos(alpha)]
        attached = t < t_release
        ns = to_ns(t)
        if truth is not None and k % 2 == 0:  # 200 Hz truth
            p_p = (p_q + L * np.array(n)).tolist()
            truth.write(
                "/truth/vehicle", TruthVehicle(t, list(p_q), [vx, 0, vz], q, [0, 0, 0], False), ns
            )
            truth.write(
                "/truth/pole", TruthPole(t, p_p, [vx, 0, vz], n, [0, alpha_dot, 0], attached), ns
            )
            F_N = M_P * float(np.interp(tau, plan["t"], plan["F_N_per_mass"])) if attached else 0.0
            truth.write(
                "/truth/contact", TruthContact(t, attached, F_N, 0 if attached else -1, False), ns
            )
        if k % 2 == 0:  # 200 Hz mocap, frame 7 of every 100 lost
            frame += 1
            if frame % 100 != 7:
                run.write(
                    "/mocap/vehicle",
                    MocapBody("vehicle", 1, frame, t - 0.003, t, list(p_q), q, True, 0.0),
                    ns,
                )
        if k % 4 == 0:  # 100 Hz control tick
            phase = "balance" if t < T_BALANCE else "throw" if attached else "recover"
            if phase != prev_phase:
                detail = ": from (0.3, -0.2, 1.0) m, T = 1 s" if phase == "throw" else ""
                run.event(f"phase {phase}{detail}", ns, name="offboard")
            prev_phase = phase
            u = [float(np.interp(tau, plan["t"], plan["input"][i])) for i in INPUT_NAMES]
            run.write(
                "/setpoint",
                Setpoint(
                    t,
                    round(t * 1000),
                    [0, u[1], 0],
                    u[0],
                    [0, u[1], 0],
                    u[0],
                    0.5,
                    [0, -u[1], 0],
                    False,
                    True,
                    phase,
                ),
                ns,
            )
            if phase == "throw":
                flown = [x + dx * min(tau / T, 1.0), z, vx, vz, theta, alpha, alpha_dot]
                tracking = ThrowTracking(t, tau, list(s), flown, u, u)
                run.write("/control/throw", tracking, ns)
            run.write("/timing/loop", LoopTiming(t, k // 4, 1.0 + (k % 8) / 4, 2, None, phase), ns)
            seq += 2 if k % 400 == 200 else 1  # one telemetry packet lost per second
            run.write(
                "/telemetry/ATTITUDE",
                TelemetryAttitude(
                    t, 1, 1, seq % 256, round(t * 1000), 0, theta, 0, 0, alpha_dot, 0
                ),
                ns,
            )
            if with_estimate:
                err = 0.004 * math.sin(7 * t)
                est_p = (p_q + L * np.array(n) + [err, 0, -err]).tolist()
                ab = [L * n[0], 0.0, L * math.cos(alpha) * alpha_dot, 0.0]
                veh_msg = VehicleEstimateMsg(
                    t, list(p_q), [vx, 0, vz], q, [0, 0, 0], 1.0, [1e-6] * 7,
                    40.0 if k == 300 else 2.0 + math.cos(t), int(k >= 300),
                )  # fmt: skip
                run.write("/estimate/vehicle", veh_msg, ns)
                run.write(
                    "/estimate/pole",
                    PoleEstimateMsg(
                        t,
                        "attached" if attached else "free",
                        est_p,
                        [vx, 0, vz],
                        n,
                        [0, alpha_dot, 0],
                        *(ab if attached else [None] * 4),
                        [SIGMA**2] * (4 if attached else 12),
                        2.0 + math.sin(t) + (50.0 if k == 200 else 0.0),
                        k == 200,
                    ),
                    ns,
                )
    run.event("abort: synthetic failsafe test", to_ns(t_end), level="ERROR", name="offboard")
    run.close()
    if truth is not None:
        truth.event("mode OFFBOARD", to_ns(0.5), name="sitl")
        truth.close()
    return run_dir


@pytest.fixture(scope="module")
def good_run(tmp_path_factory) -> tuple[Path, dict]:
    run_dir = make_run(tmp_path_factory.mktemp("good") / "run")
    return run_dir, analyze_run(run_dir)


def test_load_run_arrays(good_run) -> None:
    run_dir, _ = good_run
    run = load_run(run_dir / "sitl.mcap")
    pole = run.topics["/truth/pole"]
    assert pole["p"].shape == (pole.n, 3) and pole["attached"].dtype == bool
    assert np.allclose(pole.t, pole["t"])  # log time = message time in lockstep
    assert np.all(np.diff(pole.t) > 0)
    sp = load_run(run_dir / "run.mcap").topics["/setpoint"]
    assert set(sp["phase"]) == {"balance", "throw", "recover"}
    assert run.complete and run.clock == "sim" and run.run["seed"] == 5


def test_exact_throw_succeeds_and_release_matches_plan(good_run) -> None:
    _, s = good_run
    assert s["success"], s["success_reasons"]
    rel = s["release"]
    assert abs(rel["after_throw_start_s"] - T) <= 1.0 / 200 + 1e-9  # one truth sample
    assert abs(rel["delta"]["x_q"]) < 0.01 and abs(rel["delta"]["alpha"]) < 0.02


@pytest.mark.parametrize(
    ("dx", "dt_release", "success", "failing"),
    [
        (0.03, 0.0, True, None),
        (0.08, 0.0, False, "x_q"),
        (-0.08, 0.0, False, "x_q"),
        (0.0, 0.06, True, None),
        (0.0, 0.15, False, "t_release"),
    ],
)
def test_success_flips_at_the_thresholds(
    tmp_path: Path, dx: float, dt_release: float, success: bool, failing: str | None
) -> None:
    run_dir = make_run(tmp_path / "r", dx=dx, dt_release=dt_release, with_estimate=False)
    s = analyze_run(run_dir, plots=False)
    assert s["success"] is success, s["success_reasons"]
    rel = s["release"]
    assert rel["delta"]["x_q"] == pytest.approx(dx, abs=0.01)
    if failing:
        assert rel["within"][failing] is False
        assert any(failing in r for r in s["success_reasons"])


def test_tighter_criteria_fail_the_same_run(tmp_path: Path) -> None:
    run_dir = make_run(tmp_path / "r", dx=0.03, with_estimate=False)
    assert analyze_run(run_dir, plots=False)["success"]
    s = analyze_run(run_dir, criteria=ThrowCriteria(position_m=0.02), plots=False)
    assert not s["success"] and s["release"]["within"]["x_q"] is False
    assert s["criteria"]["position_m"] == 0.02


def test_summary_sections(good_run) -> None:
    _, s = good_run
    assert s["setpoints"]["rate_hz"] == pytest.approx(RATE, rel=1e-6)
    assert s["setpoints"]["jitter_ms"]["max"] < 1e-3  # lockstep: exact periods
    body = s["mocap"]["bodies"]["vehicle"]
    frames = int(round((T_BALANCE + T + 0.5) * 400)) // 2 + 1
    assert body["dropped_frames"] == len([f for f in range(1, frames) if f % 100 == 7])
    assert body["received"] + body["dropped_frames"] == frames and body["duplicates"] == 0
    sender = s["mavlink"]["seq_gaps"]["1/1"]
    assert sender["lost_from_seq_gaps"] == 3  # at t = 0.5, 1.5, 2.5 s
    phases = s["tracking"]["phases"]
    assert set(phases) == {"balance", "throw", "recover"}
    assert phases["throw"]["duration_s"] == pytest.approx(T, abs=0.02)
    assert s["tracking"]["throw_vs_plan"]["x_q"]["max_abs"] < 0.01
    assert s["tracking"]["throw_vs_plan_estimated"]["alpha"]["max_abs"] == 0.0
    est = s["estimator"]
    assert est["all"]["p_error"]["max"] == pytest.approx(0.004 * math.sqrt(2), rel=0.05)
    assert set(est) >= {"attached", "free"}
    assert est["free"]["p_within_2sigma_fraction"] == 1.0
    assert est["attached"]["p_within_2sigma_fraction"] > 0.5
    nis = s["nis"]
    assert nis["dof"] == 5 and nis["above_gate_fraction"] == pytest.approx(1 / nis["n"])
    assert nis["rejected_fraction"] == pytest.approx(1 / nis["n"])
    # the vehicle filter's gate: one frame rejected (NIS 40), the rest within 1-3
    assert nis["vehicle"]["frames_rejected"] == 1 and nis["vehicle"]["nis"]["max"] == 40.0
    assert 1.0 <= nis["vehicle"]["nis"]["p50"] <= 3.0
    assert s["mocap"]["bodies"]["vehicle"]["capture_steps"]["count"] == 0  # 7 of 100 lost
    messages = [e["message"] for e in s["events"]]
    assert (
        messages.index("mode OFFBOARD")
        < messages.index("phase throw: from (0.3, -0.2, 1.0) m, T = 1 s")
        < messages.index("phase recover")
    )
    assert [e["message"] for e in s["aborts"]] == ["abort: synthetic failsafe test"]
    assert s["runlog"]["run"]["stats"]["dropped"] == 0
    # The synthetic estimates equal the truth, so the stack's own view agrees.
    est_rel = s["release_estimated"]
    assert est_rel["t_release"] == pytest.approx(s["release"]["t_release"], abs=0.011)
    assert s["timing"]["compute_ms"]["max"] == 2.0 and s["timing"]["frame_to_setpoint_ms"]["n"] == 0


def test_plots_are_nonempty_pngs_and_report_links_them(good_run) -> None:
    run_dir, s = good_run
    report = run_dir / "report"
    assert len(s["plots"]) >= 6
    for name, info in s["plots"].items():
        data = (report / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
        if name == "prediction.png":  # the synthetic pole stays where it was released
            assert "never came down through" in info["status"], info
            continue
        assert info["status"] == "ok", (name, info)
    md = (report / "report.md").read_text()
    assert "succeeded" in md and "(summary.json)" in md
    v = s["nis"]["vehicle"]["nis"]
    assert f"| vehicle NIS p50 / p99 / frames rejected | {v['p50']:.2f} / {v['p99']:.2f}" in md
    for name in s["plots"]:
        assert f"]({name})" in md
    assert json.loads((report / "summary.json").read_text())["success"] is True


def test_missing_topics_degrade_to_not_in_log(tmp_path: Path) -> None:
    run_dir = make_run(tmp_path / "bare", with_truth=False, with_estimate=False)
    s = analyze_run(run_dir)
    assert s["success"] is False
    assert any("truth" in r for r in s["success_reasons"])
    assert s["estimator"] == {"available": False, "note": "not in log: /estimate/pole"}
    assert "not in log" in s["nis"]["note"]
    assert s["plots"]["normal_force.png"]["status"].startswith("not in log")
    assert (run_dir / "report" / "normal_force.png").stat().st_size > 0
    assert "not in log" in (run_dir / "report" / "report.md").read_text()


def test_unfinished_run_log_is_analyzed(tmp_path: Path) -> None:
    run_dir = make_run(tmp_path / "cut")
    data = (run_dir / "run.mcap").read_bytes()
    (run_dir / "run.mcap").write_bytes(data[: len(data) * 2 // 3])
    s = analyze_run(run_dir, plots=False)
    assert s["logs"]["run"]["complete"] is False
    assert s["setpoints"]["count"] > 0


def test_directory_of_runs_gives_a_table(tmp_path: Path, capsys) -> None:
    make_run(tmp_path / "campaign" / "a", dx=0.0, with_estimate=False)
    make_run(tmp_path / "campaign" / "b", dx=0.1, with_estimate=False)
    rows = analyze_directory(tmp_path / "campaign", plots=False)
    assert [(r["run"], r["success"]) for r in rows] == [("a", True), ("b", False)]
    table = (tmp_path / "campaign" / "report" / "runs.md").read_text()
    assert "1 of 2 succeeded" in table and "[a](" in table
    table_json = json.loads((tmp_path / "campaign" / "report" / "runs.json").read_text())
    assert table_json["runs"][1]["run"] == "b"
    # no estimates in these logs: no vehicle gate; their capture times are steady
    assert "| veh_rejected | capture_steps |" in table
    assert [(r["veh_rejected"], r["capture_steps"]) for r in table_json["runs"]] == [(None, 0)] * 2
    stats = table_json["stats"]
    assert stats["successes"] == 1 and stats["success_rate"] == 0.5
    lo, hi = stats["success_rate_95ci"]
    assert 0.0 < lo < 0.5 < hi < 1.0
    assert stats["deltas"]["dx_m"]["mean"] == pytest.approx(0.05, abs=0.01)
    out = tmp_path / "table"
    assert cli_main(["analyze", str(tmp_path / "campaign"), "--out", str(out)]) == 0  # plots
    assert "1 of 2 throws succeeded" in capsys.readouterr().out
    assert (out / "runs.md").is_file() and (out / "a" / "report.md").is_file()
    args = [
        "analyze",
        str(tmp_path / "campaign"),
        "--out",
        str(out),
        "--require-success",
        "--no-plots",
    ]
    assert cli_main(args) == 1


def test_cli_analyze(tmp_path: Path, capsys) -> None:
    run_dir = make_run(tmp_path / "cli", with_estimate=False)
    out = tmp_path / "out"
    assert (
        cli_main(
            [
                "analyze",
                str(run_dir / "run.mcap"),
                "--truth",
                str(run_dir / "sitl.mcap"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "throw SUCCESS" in text and (out / "summary.json").is_file()
    assert cli_main(["analyze", str(tmp_path / "missing")]) == 2
    assert "no such" in capsys.readouterr().err
    (tmp_path / "plan.json").write_text('{"format": "pole-throw-plan/1", "t": "soon"}')
    assert cli_main(["analyze", str(run_dir), "--plan", str(tmp_path / "plan.json")]) == 2
    err = capsys.readouterr().err
    assert "plan.json" in err and "'t'" in err and len(err.strip().splitlines()) == 1
    (tmp_path / "bad.mcap").write_text("not mcap")
    assert cli_main(["analyze", str(tmp_path / "bad.mcap")]) == 2
    assert "not an MCAP" in capsys.readouterr().err


def _topic(name: str, t: list[float], **cols: list) -> TopicData:
    ns = np.array([to_ns(x) for x in t], dtype=np.int64)
    arrays = {k: np.asarray(v, dtype=bool if k == "attached" else float) for k, v in cols.items()}
    return TopicData(name, "", ns, arrays)


def _run_data(topics: dict[str, TopicData], events: list[dict]) -> RunData:
    return RunData(Path("mem"), topics, {}, {}, "sim", True, events=events)


deltas = st.tuples(
    st.floats(-0.2, 0.2),  # dt_release
    st.floats(-0.1, 0.1),  # dx
    st.floats(-0.1, 0.1),  # dz
    st.floats(-0.2, 0.2),  # dvx
    st.floats(-0.2, 0.2),  # dvz
    st.floats(-0.1, 0.1),  # dtheta
    st.floats(-0.1, 0.1),  # dalpha
    st.floats(-0.5, 0.5),  # dalpha_dot
)


@settings(max_examples=300, deadline=None)
@given(deltas)
def test_criterion_is_exactly_the_issue_4_box(d: tuple[float, ...]) -> None:
    dt, dx, dz, dvx, dvz, dth, dal, dad = d
    crit = ThrowCriteria()
    margins = [
        abs(dt) - crit.release_time_s,
        abs(dx) - crit.position_m,
        abs(dz) - crit.position_m,
        math.hypot(dvx, dvz) - crit.velocity_mps,
        abs(dth) - crit.angle_rad,
        abs(dal) - crit.angle_rad,
        abs(dad) - crit.rate_radps,
    ]
    assume(all(abs(m) > 1e-6 for m in margins))  # no coin flips on the boundary
    s_T = np.array([1.5, 2.0, 0.3, 5.5, -0.48, 0.48, 2.5])
    plan = Plan(
        t=np.array([0.0, 2.5]),
        state=np.vstack([np.zeros(7), s_T]),
        input=np.zeros((2, 2)),
        F_N_per_mass=np.zeros(2),
        params={"L": L, "m_p": M_P, "g": G, "T": 2.5},
        solver={},
    )
    t0, origin = 10.0, np.array([0.2, -0.1, 1.0])
    t_rel = t0 + 2.5 + dt
    x, z, vx, vz, th, al, ad = s_T + [dx, dz, dvx, dvz, dth, dal, dad]
    truth = _run_data(
        {
            "/truth/vehicle": _topic(
                "/truth/vehicle",
                [t0, t_rel],
                p=[origin, origin + [x, 0.0, z]],
                v=[[0, 0, 0], [vx, 0, vz]],
                q=[[1, 0, 0, 0], [math.cos(th / 2), 0, math.sin(th / 2), 0]],
            ),
            "/truth/pole": _topic(
                "/truth/pole",
                [t0, t_rel],
                n=[[0, 0, 1], [math.sin(al), 0, math.cos(al)]],
                omega=[[0, 0, 0], [0, ad, 0]],
            ),
            "/truth/contact": _topic("/truth/contact", [t0, t_rel], attached=[True, False]),
        },
        [],
    )
    run = _run_data({}, [{"t": t0, "level": 2, "name": "x", "message": "phase throw"}])
    result = evaluate_throw(run, truth, plan, crit)
    assert result.success is all(m < 0 for m in margins)
    got = [
        result.delta[k]
        for k in ("t_release", "x_q", "z_q", "vx_q", "vz_q", "theta", "alpha", "alpha_dot")
    ]
    assert np.allclose(got, d, atol=1e-6)


@given(st.integers(0, 200), st.integers(1, 200))
def test_wilson_interval_contains_the_rate(k: int, n: int) -> None:
    assume(k <= n)
    lo, hi = wilson_interval(k, n)
    assert 0.0 <= lo <= k / n <= hi <= 1.0
    assert hi - lo < 2 * 1.96 * math.sqrt(0.25 / n) + 1e-9  # never wider than the worst case


def test_wilson_interval_known_values() -> None:
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0)


# ------------------------------------------------------------------ the release instant


def _write_truth(path: Path, times: list[float], t_r: float, events: list[tuple[str, float]]):
    """A 200 Hz-like truth log whose state is linear in t and whose F_N falls linearly
    to 0 at ``t_r`` (then detached): every interpolation of it is exact."""
    p0, v = np.array([0.3, -0.2, 1.0]), np.array([1.2, 0.1, 4.5])
    th0, w_th, al0, w_al = -0.1, -0.6, 0.05, 2.5

    def state(t: float) -> tuple[list[float], list[float], float, float]:
        return list(p0 + v * t), list(v), th0 + w_th * t, al0 + w_al * t

    with RunLogger(path, clock="sim", run={"seed": 0}) as log:
        for t in times:
            ns = to_ns(t)
            p, vel, th, al = state(t)
            attached = t < t_r
            q = [math.cos(th / 2), 0.0, math.sin(th / 2), 0.0]
            n = [math.sin(al), 0.0, math.cos(al)]
            log.write("/truth/vehicle", TruthVehicle(t, p, vel, q, [0, w_th, 0], False), ns)
            log.write("/truth/pole", TruthPole(t, p, vel, n, [0, w_al, 0], attached), ns)
            F_N = 3.0 * (t_r - t) if attached else 0.0
            log.write(
                "/truth/contact", TruthContact(t, attached, F_N, 0 if attached else -1, False), ns
            )
        for text, t in events:
            log.event(text, to_ns(t), name="sitl")
    return state


@settings(max_examples=20, deadline=None)
@given(
    phase=st.floats(0.0, 0.00499),
    frac=st.floats(0.02, 0.98),
    kind=st.sampled_from(["event_and_sample", "event_only", "no_event"]),
)
def test_release_instant_from_event_sample_or_interpolation(phase, frac, kind) -> None:
    """Logs with the SITL's own sample at the release, older ones with only its event
    (state interpolated between the 200 Hz samples), and ones without the event (F_N's
    zero from the last two attached samples): all give the true release instant and state."""
    import tempfile

    from flightstack.analysis.throw import find_release, flown_states

    grid = [1.0 + phase + k / 200 for k in range(200)]
    k_r = 120
    t_r = grid[k_r - 1] + frac / 200  # strictly between two samples
    times = sorted(grid + [t_r]) if kind == "event_and_sample" else grid
    events = [("vehicle 1: hover start: vehicle released", t_r - 0.001)]  # not a release
    if kind != "no_event":
        events.append(("vehicle 1: release: F_N = -0.0001 N", t_r))
    with tempfile.TemporaryDirectory() as d:
        state = _write_truth(Path(d) / "sitl.mcap", times, t_r, events)
        truth = load_run(Path(d) / "sitl.mcap")
    rel = find_release(truth, 1.1)
    assert rel is not None
    t_b, t_a = grid[k_r - 1], grid[k_r]
    assert t_b < rel.t <= t_a + 1e-9
    if kind == "no_event":
        assert rel.source.startswith("F_N zero")
        assert rel.t == pytest.approx(t_r, abs=1e-8)  # ns-rounded sample times
    else:
        assert rel.t == to_ns(t_r) * 1e-9  # exactly the event, not a grid point
        assert ("truth sample at it" in rel.source) is (kind == "event_and_sample")
    flown = flown_states(truth, np.array([rel.t]), np.zeros(2))[0]
    p, v, th, al = state(rel.t)
    assert flown == pytest.approx([p[0], p[2], v[0], v[2], th, al, 2.5], abs=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    f=st.lists(st.floats(0.0, 5.0), min_size=1, max_size=30),
    event_at=st.one_of(st.none(), st.floats(-0.01, 0.01)),
)
def test_release_instant_stays_between_the_samples(f, event_at) -> None:
    """Whatever F_N did (noise, rising, zero) and wherever an event lies, the release is
    after the last attached sample and at or before the first detached one; an event
    outside that gap is not taken."""
    from flightstack.analysis.throw import find_release

    n = len(f)
    t = [2.0 + k / 200 for k in range(n + 3)]
    contact = _topic(
        "/truth/contact", t, attached=[True] * n + [False] * 3, F_N=list(f) + [0.0] * 3
    )
    t_b, t_a = float(contact.t[n - 1]), float(contact.t[n])  # as logged (ns)
    events = []
    if event_at is not None:
        events.append({"t": t_a + event_at, "level": 2, "name": "sitl", "message": "release: x"})
    rel = find_release(_run_data({"/truth/contact": contact}, events), 1.0)
    assert rel is not None and t_b < rel.t <= t_a
    if event_at is not None and t_b < t_a + event_at <= t_a:
        assert rel.t == t_a + event_at and rel.source.startswith("SITL release event")
    else:
        assert not rel.source.startswith("SITL")


@settings(max_examples=25, deadline=None)
@given(deltas, st.floats(-180.0, 180.0))
def test_a_throw_along_any_heading_is_judged_as_along_x(d: tuple[float, ...], deg: float):
    """Symmetry: the truth turned by [throw] heading_deg about z (the run's config says
    so) gives the deltas of the same throw along +x."""
    psi = math.radians(deg)
    c, s = math.cos(psi), math.sin(psi)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    qz = np.array([math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)])

    def qmul(a, b):
        w1, x1, y1, z1 = a
        w2, x2, y2, z2 = b
        return [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]

    dt, dx, dz, dvx, dvz, dth, dal, dad = d
    s_T = np.array([1.5, 2.0, 0.3, 5.5, -0.48, 0.48, 2.5])
    plan = Plan(
        t=np.array([0.0, 2.5]), state=np.vstack([np.zeros(7), s_T]), input=np.zeros((2, 2)),
        F_N_per_mass=np.zeros(2), params={"L": L, "m_p": M_P, "g": G, "T": 2.5}, solver={},
    )  # fmt: skip
    t0, origin = 10.0, np.array([0.2, -0.1, 1.0])
    t_rel = t0 + 2.5 + dt
    x, z, vx, vz, th, al, ad = s_T + [dx, dz, dvx, dvz, dth, dal, dad]
    q1 = [math.cos(th / 2), 0, math.sin(th / 2), 0]
    truth = _run_data(
        {
            "/truth/vehicle": _topic(
                "/truth/vehicle", [t0, t_rel],
                p=[Rz @ origin, Rz @ (origin + [x, 0.0, z])], v=[[0, 0, 0], Rz @ [vx, 0, vz]],
                q=[qz, qmul(qz, q1)],
            ),
            "/truth/pole": _topic(
                "/truth/pole", [t0, t_rel],
                n=[[0, 0, 1], Rz @ [math.sin(al), 0, math.cos(al)]],
                omega=[[0, 0, 0], Rz @ [0, ad, 0]],
            ),
            "/truth/contact": _topic("/truth/contact", [t0, t_rel], attached=[True, False]),
        },
        [],
    )  # fmt: skip
    run = RunData(
        Path("mem"), {}, {}, {"config": {"experiment": {"throw": {"heading_deg": deg}}}}, "sim",
        True, events=[{"t": t0, "level": 2, "name": "x", "message": "phase throw"}],
    )  # fmt: skip
    result = evaluate_throw(run, truth, plan, ThrowCriteria())
    assert result.heading_rad == pytest.approx(psi)
    got = [
        result.delta[k]
        for k in ("t_release", "x_q", "z_q", "vx_q", "vz_q", "theta", "alpha", "alpha_dot")
    ]
    assert np.allclose(got, d, atol=1e-6)


@pytest.mark.parametrize(
    ("scale", "verdict"), [(1.0, "consistent"), (0.8, "consistent"), (3.0, "high"), (0.3, "low")]
)
def test_nis_consistency_names_a_noise_model_off_the_mocaps(scale: float, verdict: str) -> None:
    """NIS values of a filter whose innovation covariance is ``1 / scale`` of the truth's
    (chi-square(5) times ``scale``) in the attached mode, a consistent free mode, outliers
    the gate rejected (they say nothing of the noise model) and a few frames of a reset
    (not judged); only a mode off by more than 2x either way is named, with what to do."""
    from types import SimpleNamespace

    from flightstack.analysis.report import nis_warning
    from flightstack.analysis.summary import section_nis

    rng = np.random.default_rng(7)
    n_att, n_free, n_reset = 600, 400, 5
    nis = np.concatenate([
        scale * rng.chisquare(5, n_att), rng.chisquare(5, n_free), 50.0 * rng.chisquare(5, n_reset)
    ])  # fmt: skip
    modes = np.array(["attached"] * n_att + ["free"] * n_free + ["reset"] * n_reset)
    rejected = np.zeros(len(nis), bool)
    rejected[[10, 20, 700]] = True
    nis[[10, 20, 700]] = 1e4  # the gate's outliers: in the plain mean, not in the judgement
    t = np.arange(len(nis)) * 0.005
    est = TopicData(
        "/estimate/pole", "", (t * 1e9).astype(np.int64),
        {"t": t, "nis": nis, "mode": modes, "rejected": rejected},
    )  # fmt: skip
    s = {"nis": section_nis(SimpleNamespace(run=_run_data({"/estimate/pole": est}, [])))}
    judged = s["nis"]["consistency"]
    assert set(judged) == {"attached", "free"}  # the reset's 5 frames are not judged
    assert judged["free"]["verdict"] == "consistent"
    assert judged["attached"]["verdict"] == verdict
    assert judged["attached"]["ratio"] == pytest.approx(scale, rel=0.1)
    # the plain mean holds the two outliers (2 x 1e4 over 600 frames): the judgement does not
    assert s["nis"]["mean_by_mode"]["attached"] > judged["attached"]["mean_accepted"] + 30
    warning = nis_warning(s)
    if verdict == "consistent":
        assert warning is None
    else:
        assert warning.startswith("the pole filter's NIS (attached ") and "free" not in warning
        assert ("less noise than it gets" in warning) == (verdict == "high")
        assert ("more noise than it gets" in warning) == (verdict == "low")
        assert "noise_pos / noise_ang" in warning


def test_capture_time_steps_are_found_where_every_later_frame_moves() -> None:
    """200 Hz frames with drops (a frame-number gap is not a step), the client's clock
    offset settling on the first frames (not counted), then a step of -3.2 ms and its
    return 2 s later (a real-time flight's capture times when one frame came inside a
    poll and set ClockSync's minimum): two steps, the larger named with its frame."""
    from flightstack.analysis.summary import capture_steps

    rng = np.random.default_rng(3)
    fn = np.array([k for k in range(2000) if k % 97 != 5])
    tc = fn * 0.005 + rng.normal(0.0, 2e-5, fn.size)
    tc[:3] += [0.004, 0.002, 0.001]  # the offset's first estimates
    tc[fn >= 700] -= 0.0032
    tc[fn >= 1100] += 0.0031
    got = capture_steps(fn, tc)
    assert got["count"] == 2 and got["period_ms"] == pytest.approx(5.0, abs=0.01)
    assert got["largest_ms"] == pytest.approx(-3.2, abs=0.1) and got["largest_at_frame"] == 700
    assert capture_steps(fn, fn * 0.005)["count"] == 0


@pytest.mark.parametrize("clock", ["unix", "sim"])
def test_setpoints_as_sent_add_each_ticks_time_to_the_send(clock: str) -> None:
    """Real time: a setpoint leaves its tick's compute time after the tick's start
    (``/timing/loop``), so ticks on a perfect 10 ms grid whose sends alternate 0.5 and
    1.5 ms after them reach the vehicle 9 and 11 ms apart: jitter 1 ms as sent, 0 by
    the ticks. Lockstep (sim clock) has no send times of its own."""
    from types import SimpleNamespace

    from flightstack.analysis.summary import section_setpoints

    t = 1.8e9 + np.arange(200) * 0.01
    ns = (t * 1e9).astype(np.int64)
    sp = TopicData("/setpoint", "", ns, {"t": t, "sent": np.ones(200, bool)})
    compute = np.where(np.arange(200) % 2 == 0, 0.5, 1.5)
    loop = TopicData("/timing/loop", "", ns[:-1], {"t": t[:-1], "compute_ms": compute[:-1]})
    run = RunData(Path("mem"), {"/setpoint": sp, "/timing/loop": loop}, {}, {}, clock, True)
    s = section_setpoints(SimpleNamespace(run=run))
    assert s["jitter_ms"]["p99"] == pytest.approx(0.0, abs=1e-3)
    if clock == "sim":
        assert "sent_jitter_ms" not in s
        return
    assert s["sent_jitter_ms"]["n"] == 198  # the last setpoint's tick has no record
    assert s["sent_jitter_ms"]["p50"] == pytest.approx(1.0, abs=1e-3)
    assert s["sent_period_ms"]["min"] == pytest.approx(9.0, abs=1e-3)
