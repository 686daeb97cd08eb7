"""The lockstep demo: a successful throw, flown and logged as issue 4 asks."""

from __future__ import annotations

import re

import numpy as np
import pytest

from planner.plan import load_plan
from tests.e2e.conftest import run_demo

pytestmark = pytest.mark.slow

PHASES = ["connect", "arm", "stream", "offboard", "balance", "throw", "recover", "land",
          "disarm", "done"]  # fmt: skip


def test_demo_writes_the_run_directory(demo_run):
    d = demo_run.dir
    for name in ("plan.json", "run.mcap", "sitl.mcap", "report/summary.json"):
        assert (d / name).is_file(), name
    assert len(list((d / "report").glob("*.png"))) >= 6
    assert "throw SUCCESS" in demo_run.stdout
    assert f"run directory: {d.relative_to(d.parent.parent)}" in demo_run.stdout
    # how early the catch point was known, 0.1 s ahead in cm, against the truth
    m = re.search(r"catch point predicted \(lead: error\): .*0\.1 s: ([\d.]+) cm", demo_run.stdout)
    assert m is not None and float(m[1]) < 2.0, demo_run.stdout
    assert "(truth)" in m.string[m.end() :].splitlines()[0]


def test_demo_reports_the_flights_own_real_time_factor(demo_run):
    """The summary's speed line: the flight's wall time and its real-time factor, apart
    from its set-up and from the whole run with planning and SITL start-up."""
    m = re.search(
        r"([\d.]+) s simulated: the flight took ([\d.]+) s wall, ([\d.]+)x real time "
        r"\(set-up before it ([\d.]+) s; ([\d.]+) s in all with planning and the SITL's "
        r"start-up\)",
        demo_run.stdout,
    )
    assert m is not None, demo_run.stdout
    sim_s, flight_s, rtf, setup_s, total_s = map(float, m.groups())
    plan = load_plan(demo_run.dir / "plan.json")
    assert sim_s > plan.T  # arming, balance, throw, recovery and landing
    assert flight_s + setup_s <= total_s + 0.06  # each rounded to what it prints
    assert rtf == pytest.approx(sim_s / flight_s, rel=0.1)


def test_the_vehicle_as_flown_is_the_sitls(demo_run):
    """The analysis fits the rate lag from setpoints and telemetry: the SITL's inner loop
    is vehicle.toml's (first order, rate_tau, plus an acceleration limit the fit does not
    model), and its thrust curve is the configured one (k = 1)."""
    v = demo_run.summary()["vehicle"]
    lag, k = v["rate_lag"], v["thrust_scale"]
    assert lag["available"] and lag["configured_tau_s"] > 0
    assert lag["tau_s"] == pytest.approx(lag["configured_tau_s"], rel=0.1), lag
    assert lag["delay_s"] < 0.003 and lag["rmse_rad_s"] < 0.1 * lag["rate_rms_rad_s"]
    assert k["available"] and abs(k["k_median"] - 1.0) < 0.02, k


def test_demo_throw_meets_the_success_criterion(demo_run):
    s = demo_run.summary()
    assert s["success"] is True, s.get("success_reasons")
    rel = s["release"]
    assert abs(rel["after_throw_start_s"] - rel["plan_T"]) <= 0.1
    assert abs(rel["delta"]["x_q"]) <= 0.05 and abs(rel["delta"]["z_q"]) <= 0.05
    assert rel["delta"]["v"] <= 0.15


def test_release_time_from_truth_matches_the_plan(demo_run):
    """Independent of the analysis code: the SITL's contact log against the plan's T."""
    plan = load_plan(demo_run.dir / "plan.json")
    t_throw = demo_run.event_time("phase throw")
    contact = demo_run.topics("sitl.mcap")["/truth/contact"]
    t_rel = next(t for t, m in contact if t > t_throw and not m["attached"])
    assert abs(t_rel - t_throw - plan.T) <= 0.1


def test_every_phase_in_order_and_every_setpoint_tagged(demo_run):
    phases = [
        text.split()[1].rstrip(":") for _, text in demo_run.events() if text.startswith("phase ")
    ]
    assert phases == PHASES
    sp = demo_run.topics()["/setpoint"]
    tagged = {m["phase"] for _, m in sp}
    assert {"balance", "throw", "recover"} <= tagged
    # one setpoint per lockstep tick, every one within the vehicle's bounds
    t = np.array([m["t"] for _, m in sp])
    assert np.all(np.diff(t) > 0)
    from planner.config import VehicleConfig

    v = VehicleConfig()
    for _, m in sp:
        assert v.a_q_min - 1e-9 <= m["a_q_sent"] <= v.a_q_max + 1e-9
        assert max(abs(w) for w in m["omega_sent"]) <= v.omega_max + 1e-9


def test_release_detected_from_estimates_after_the_truth_release(demo_run):
    """The flight stack saw the release itself (estimator), shortly after it happened."""
    t_detect = demo_run.event_time("release detected")
    t_throw = demo_run.event_time("phase throw")
    contact = demo_run.topics("sitl.mcap")["/truth/contact"]
    t_true = next(t for t, m in contact if t > t_throw and not m["attached"])
    assert t_detect is not None
    assert t_true - 0.01 <= t_detect <= t_true + 0.1


def test_recovery_keeps_clear_of_the_pole(demo_run):
    """From SITL truth: after the release the vehicle separates from the free pole
    without a dip until [recover] clearance_m, and never comes back within it."""
    from flightstack.config import RecoverConfig

    clearance = RecoverConfig().clearance_m
    tr = demo_run.topics("sitl.mcap")
    t_throw = demo_run.event_time("phase throw")
    pole = {round(t, 3): m for t, m in tr["/truth/pole"]}
    t_free = next(t for t, m in tr["/truth/contact"] if t > t_throw and not m["attached"])
    d = []
    for t, m in tr["/truth/vehicle"]:
        p = pole.get(round(t, 3))
        if p is None or t < t_free or p["p"][2] < 0.2:  # until the pole is down
            continue
        c, n = np.array(p["p"]), np.array(p["n"])
        x = np.array(m["p"])
        s = np.clip(np.dot(x - c, n), -0.62, 0.62)
        d.append(float(np.linalg.norm(x - (c + s * n))))
    first = next(i for i, di in enumerate(d) if di >= clearance)
    assert np.all(np.diff(d[: first + 1]) > -1e-4)
    assert min(d[first:]) >= clearance


def test_the_vehicle_estimate_follows_the_flight_down_to_the_ground(demo_run):
    """The vehicle filter to the end: once AUTO.LAND flies (the loop's hold setpoints
    released), its thrust scale stays near the vehicle's 1 (it takes up the autopilot's
    own thrust changes; commands not in force pulled it to its bound, 0.5), and the
    touchdown costs no rejected frame (it was ten and a reset); the estimate ends at
    rest on the ground."""
    est = demo_run.topics()["/estimate/vehicle"]
    assert est[-1][1]["frames_rejected"] <= 2  # chance at the 0.9999 gate: ~0.3 a flight
    t_land = demo_run.event_time("phase land")
    k = [m["thrust_scale"] for t, m in est if t >= t_land]
    assert k and max(abs(x - 1.0) for x in k) < 0.1, (min(k), max(k))
    assert abs(est[-1][1]["p"][2]) < 0.005 and abs(est[-1][1]["v"][2]) < 0.1


def test_run_log_topics_and_odometry(demo_run):
    topics = demo_run.topics()
    for name in ("/setpoint", "/mocap/vehicle", "/mocap/pole", "/estimate/pole",
                 "/estimate/vehicle", "/telemetry/HEARTBEAT", "/telemetry/ATTITUDE",
                 "/telemetry/LOCAL_POSITION_NED", "/events", "/tf", "/scene", "/timing/loop",
                 "/control/throw", "/experiment/result"):  # fmt: skip
        assert topics.get(name), name
    assert topics["/experiment/result"][-1][1]["outcome"] == "success"
    sitl_events = [text for _, text in demo_run.events("sitl.mcap")]
    assert any("receiving ODOMETRY" in e for e in sitl_events)


# what a lockstep flight is made of: the same seed and configs give these exactly
FLIGHT_TOPICS = (
    "/setpoint", "/estimate/vehicle", "/estimate/pole", "/mocap/vehicle", "/mocap/pole",
    "/control/throw", "/control/recover", "/scene", "/events",
)  # fmt: skip
TRUTH_TOPICS = ("/truth/vehicle", "/truth/pole", "/truth/contact", "/events")


def test_frames_sent_ahead_change_nothing_in_the_flight(demo_run, tmp_path):
    """The lockstep SITL sends each tick's mocap frames right after the marker before
    it, and the loop takes them into its estimator while it waits for that marker
    (``[clock] lockstep_frames_ahead``, on by default): a speed-up only. The same
    flight with the frames sent with their marker logs the very same frames, estimates,
    setpoints and truth (wall-clock records apart: compute times, the waiting SITL's
    wall-second heartbeats)."""
    from mcap.reader import make_reader

    cfg = tmp_path / "config"
    cfg.mkdir()
    (cfg / "sitl.toml").write_text("[clock]\nlockstep_frames_ahead = false\n")
    plain = run_demo(tmp_path / "run", "--config", str(cfg), analysis=False)
    assert plain.returncode == 0, plain.stderr[-400:]

    def mocap_stats(run) -> dict:
        with open(run.dir / "run.mcap", "rb") as f:
            meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
        return {k: int(v) for k, v in meta["mocap_stats"].items()}  # MCAP: strings

    # taken while the loop waited for their marker (both ways: without frames ahead
    # they come just before it), and never before their tick's marker without
    for stats in (mocap_stats(demo_run), mocap_stats(plain)):
        assert stats["ahead"] > 0.9 * stats["frames"]
    assert mocap_stats(plain)["held"] == 0
    for log, topics in (("run.mcap", FLIGHT_TOPICS), ("sitl.mcap", TRUTH_TOPICS)):
        for topic in topics:
            got, want = demo_run.topics(log).get(topic), plain.topics(log).get(topic)
            assert got and got == want, f"{log} {topic}"


def test_a_flight_logged_by_writer_processes_logs_the_same(demo_run, tmp_path):
    """``[log] writer = "process"`` for run.mcap and sitl.mcap: the same records as the
    writer threads' flight, and both files finished (summary, footer)."""
    import runlog

    cfg = tmp_path / "config"
    cfg.mkdir()
    for name in ("experiment.toml", "sitl.toml"):
        (cfg / name).write_text('[log]\nwriter = "process"\n')
    run = run_demo(tmp_path / "run", "--config", str(cfg), analysis=False)
    assert run.returncode == 0, run.stderr[-400:]
    for log, topics in (("run.mcap", FLIGHT_TOPICS), ("sitl.mcap", TRUTH_TOPICS)):
        reader = runlog.LogReader(run.dir / log)
        assert sum(1 for _ in reader) > 1000 and reader.complete, log
        assert runlog.decode_metadata(reader.metadata["runlog_stats"])["errors"] == 0
        for topic in topics:
            got, want = run.topics(log).get(topic), demo_run.topics(log).get(topic)
            assert got and got == want, f"{log} {topic}"
