"""Faults over the simulated MAVLink link and the SITL's fault injection (issue 4)."""

from __future__ import annotations

import json

import pytest

from flightstack.analysis.report import wilson_interval
from sitl.config import find_sitl_config, load_sitl_config
from tests.e2e.conftest import config_dir, run_demo

pytestmark = pytest.mark.slow


def _aborted_and_landed(run, *monitors: str) -> None:
    """ABORT with a one-line reason naming the monitor, logged, vehicle down and disarmed."""
    assert run.returncode == 3, run.stderr[-400:]
    lines = [ln for ln in run.stderr.strip().splitlines() if ln.startswith("flightstack demo:")]
    assert len(lines) == 1 and "ABORT" in lines[0], run.stderr[-400:]
    monitor = next((m for m in monitors if m in lines[0]), None)
    assert monitor is not None, (monitors, lines[0])
    t_abort = run.event_time(f"abort: {monitor}")
    assert t_abort is not None, run.events()
    assert run.topics()["/experiment/result"][-1][1]["outcome"] == "abort"
    # landed: the SITL disarmed the vehicle after the abort, on the ground
    sitl = run.events("sitl.mcap")
    assert any(t >= t_abort and "disarm" in text for t, text in sitl), sitl[-5:]
    assert run.topics("sitl.mcap")["/truth/vehicle"][-1][1]["p"][2] < 0.2
    # (these runs are flown --no-analysis: the logs, no report, the throw not judged)
    assert not (run.dir / "report").exists() and "the throw not judged" in run.stdout


def test_lossy_delayed_link_still_succeeds(tmp_path):
    """2 % loss and 10 +- 5 ms delay, both directions (the SITL's link faults), for two
    seeds: a campaign (``demo --runs 2``), one plan, a run directory per seed, a table."""
    run = run_demo(
        tmp_path / "camp",
        "--runs", "2", "--seed", "7",
        "--sitl-arg=--link-loss=0.02",
        "--sitl-arg=--link-delay=0.01",
        "--sitl-arg=--link-jitter=0.005",
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-400:]
    table = json.loads((run.dir / "report" / "runs.json").read_text())
    assert [(r["run"], r["seed"], r["success"]) for r in table["runs"]] == [
        ("seed-007", 7, True), ("seed-008", 8, True),
    ]  # fmt: skip
    assert table["stats"]["successes"] == 2
    assert all(0.0 < r["catch_0.2s_m"] < 0.05 for r in table["runs"])
    # the pole filter stays consistent on the lossy link (its mean NIS per mode within 2x of 5)
    assert all(2.5 < r[m] < 10.0 for r in table["runs"] for m in ("nis_attached", "nis_free"))
    plans = {(run.dir / r["run"] / "plan.json").read_bytes() for r in table["runs"]}
    assert len(plans) == 1  # planned once
    truths = {(run.dir / r["run"] / "sitl.mcap").stat().st_size for r in table["runs"]}
    assert len(truths) == 2  # the seeds made different flights
    lines = run.stdout.splitlines()
    assert lines[0].startswith("run 1 of 2 (seed-007): ") and "landed and disarmed" in lines[0]
    lo, hi = wilson_interval(2, 2)
    assert f"2 of 2 throws succeeded (95 % interval {100 * lo:.0f}-{100 * hi:.0f} %)" in run.stdout


def test_total_link_loss_during_throw_hands_over_to_the_failsafe(tmp_path):
    com_of_loss_t = load_sitl_config(find_sitl_config(None)).autopilot.com_of_loss_t
    # T counts from the first OFFBOARD entry; the throw starts about 2 s later.
    run = run_demo(tmp_path / "run", "--sitl-arg=--inject=link_loss@2.8:2.0", analysis=False)
    sitl = run.events("sitl.mcap")
    t_loss = next(t for t, text in sitl if text.startswith("injection link_loss"))
    t_throw = run.event_time("phase throw")
    assert t_throw is not None and t_throw < t_loss  # the loss hit the THROW phase
    t_fs = next(t for t, text in sitl if t > t_loss and "failsafe" in text)
    assert t_fs - t_loss <= com_of_loss_t + 0.2
    # Our side aborts too: on the silent link after 1 s, or earlier when the
    # failsafe's hold (not our throw) tips the pole off its cup.
    _aborted_and_landed(run, "link loss", "pole lost")


def test_mavsdk_backend_flies_the_demo(tmp_path):
    run = run_demo(tmp_path / "run", "--backend", "mavsdk")
    assert run.returncode == 0, run.stderr[-400:]
    assert run.summary()["success"] is True
    assert run.topics()["/setpoint"]


SAFETY = {
    # the monitor in flight: the pre-check (which would abort before the balance,
    # test_a_throw_that_leaves_the_geofence_is_not_flown) off
    "geofence": ("[safety]\nfence_max = [8.0, 5.0, 3.5]\nfence_precheck = false\n", []),
    "tilt": ("[safety]\ntilt_max = 0.3\n", []),
    # the plan tilts the pole to 0.1 rad 1 s into the throw: a narrower "cup" trips
    # the monitor (an injected push makes the estimator reset first, see below)
    "pole lost": ("[safety]\npole_tilt_max = 0.06\n", []),
    "estimator divergence": (None, ["--sitl-arg=--inject=mocap_offset@1.0:1.0:0.03"]),
    "estimator divergence (push)": (None, ["--sitl-arg=--inject=pole_push@1.0:0:2.5"]),
    "mocap silence": (None, ["--sitl-arg=--inject=mocap_silence@1.0:0.3"]),
    # In BALANCE a dead link leaves the vehicle on its last setpoint and the pole
    # falls before any 1 s timeout ("pole lost", the throw test above); near the
    # top of the recovery (~5 s after OFFBOARD) the link-loss monitor itself trips.
    "link loss": (None, ["--sitl-arg=--inject=link_loss@6.3:3.0"]),
    "saturation": (None, ["--sitl-arg=--inject=thrust_loss@1.0:3.0:0.4"]),
}


def test_a_throw_that_leaves_the_geofence_is_not_flown(tmp_path):
    """A 3.5 m ceiling: the throw's recovery would climb to about 6 m. At the balance's
    start the run aborts, saying by how much, and lands: no throw with the pole in the
    air to be cut short by the geofence monitor."""
    cfg = config_dir(tmp_path, "[safety]\nfence_max = [8.0, 5.0, 3.5]\n")
    run = run_demo(tmp_path / "run", "--config", str(cfg), analysis=False)
    _aborted_and_landed(run, "balance: the throw from")
    (line,) = [ln for ln in run.stderr.splitlines() if ln.startswith("flightstack demo:")]
    assert "ABORT in balance" in line and "does not fit the geofence" in line, line
    assert "the vehicle reaches z = " in line, line
    assert "beyond fence_max 3.50 m" in line, line
    assert run.event_time("phase throw") is None  # never thrown
    # the pole would fly out of the box too: a warning beside the abort
    assert any("the pole reaches z = " in text for _, text in run.events())


@pytest.mark.parametrize("monitor", list(SAFETY))
def test_safety_monitor_aborts_and_lands(tmp_path, monitor):
    toml, extra = SAFETY[monitor]
    args = list(extra)
    if toml is not None:
        args += ["--config", str(config_dir(tmp_path, toml))]
    run = run_demo(tmp_path / "run", *args, analysis=False)
    _aborted_and_landed(run, monitor.split(" (")[0])


def _mode_requests(run, after: float) -> list[str]:
    """Mode changes our side asked the SITL for after sim time ``after``."""
    return [text for t, text in run.events("sitl.mcap") if t > after and "(requested)" in text]


def test_a_pilot_who_takes_over_in_the_throw_is_left_alone(tmp_path):
    """The safety pilot flips the RC switch to POSCTL mid-throw, holds, then lands: the
    flight stack notices at once, commands nothing more (no AUTO.LAND over the pilot,
    no disarm) and logs until the vehicle is down."""
    run = run_demo(tmp_path / "run", "--sitl-arg=--inject=pilot_takeover@2.8:2.0", analysis=False)
    t_switch = next(t for t, x in run.events("sitl.mcap") if "(pilot's RC switch)" in x)
    t_throw = run.event_time("phase throw")
    assert t_throw is not None and t_throw < t_switch  # it hit the throw
    t_abort = run.event_time("abort: mode: a pilot took over (OFFBOARD -> POSCTL)")
    assert t_abort is not None and t_abort - t_switch <= 0.05
    assert _mode_requests(run, t_switch) == []
    assert not any("disarmed (" in x for t, x in run.events("sitl.mcap") if t > t_switch)
    assert run.returncode == 3
    (line,) = [ln for ln in run.stderr.splitlines() if ln.startswith("flightstack demo:")]
    assert line.startswith("flightstack demo: ABORT in throw: mode: a pilot took over"), line
    # logged until the pilot's landing ended in the autopilot's own disarm
    t_down = run.event_time("abort: the vehicle is down and disarmed")
    t_disarm = next(t for t, x in run.events("sitl.mcap") if "auto-disarm" in x)
    assert t_down is not None and 0.0 <= t_down - t_disarm <= 0.1
    assert run.topics()["/experiment/result"][-1][1]["outcome"] == "abort"


def test_a_pilot_who_takes_over_our_landing_is_left_alone(tmp_path):
    """After an abort (mocap silence) our AUTO.LAND is under way when the pilot takes
    the vehicle: no more land commands; and a pilot who lands it after the throw leaves
    a run that ended well."""
    run = run_demo(
        tmp_path / "abort",
        "--sitl-arg=--inject=mocap_silence@1.0:0.3",
        "--sitl-arg=--inject=pilot_takeover@2.5:1.0",
        analysis=False,
    )
    _aborted_and_landed(run, "mocap silence")
    t_switch = next(t for t, x in run.events("sitl.mcap") if "(pilot's RC switch)" in x)
    assert run.event_time("abort: mode: a pilot took over (AUTO.LAND -> POSCTL)") is not None
    assert _mode_requests(run, t_switch) == []
    assert [x for x in _mode_requests(run, 0.0) if "AUTO.LAND" in x]  # ours, before

    # LAND starts ~9.8 s after OFFBOARD and touches down ~2.2 s later
    run = run_demo(tmp_path / "land", "--sitl-arg=--inject=pilot_takeover@10.5:0.5", analysis=False)
    t_switch = next(t for t, x in run.events("sitl.mcap") if "(pilot's RC switch)" in x)
    t_land = run.event_time("phase land")
    assert t_land is not None and t_land < t_switch
    assert run.returncode == 0, run.stderr[-400:]
    assert run.event_time("land: POSCTL: the pilot lands it") is not None
    assert _mode_requests(run, t_switch) == []
    assert run.topics()["/experiment/result"][-1][1]["outcome"] == "success"
    # --no-analysis on a run that ended well: exit 0, no report, the throw not judged
    assert "landed and disarmed" in run.stdout and "the throw not judged" in run.stdout
    assert not (run.dir / "report").exists()


def test_a_battery_that_runs_low_stops_the_run_before_the_throw(tmp_path):
    """A pack at 40 % that empties in 30 s of hover: past OFFBOARD (~35 %), below
    [safety] battery_min_pct (30 %) by the balance's end: no throw, the vehicle lands.
    (The vehicle has no RC receiver either: a warning, not an abort.)"""
    cfg = config_dir(tmp_path, "")
    (cfg / "sitl.toml").write_text(
        "[autopilot]\nbattery_start_pct = 40.0\nbattery_hover_min = 0.5\nrc_receiver = false\n"
    )
    run = run_demo(tmp_path / "run", "--config", str(cfg), analysis=False)
    _aborted_and_landed(run, "throw: battery")
    assert run.event_time("phase throw") is None  # never thrown
    (line,) = [ln for ln in run.stderr.splitlines() if ln.startswith("flightstack demo:")]
    assert "below [safety] battery_min_pct = 30 %" in line, line
    before = [x for _, x in run.events() if x.startswith("battery ") and "before offboard" in x]
    assert before and 30 <= int(before[0].split()[1]) < 40, before  # drained, still enough
    # and no safety pilot's RC on this vehicle: said before OFFBOARD, as a warning
    assert any(x.startswith("no safety pilot RC") for _, x in run.events()), run.events()


def test_a_refused_command_says_what_the_vehicle_said(tmp_path):
    """The vehicle wants 3 s of setpoints before OFFBOARD, we stream 1.5 s: its DENIED
    comes with a STATUSTEXT, which the abort quotes; the vehicle's messages are events."""
    cfg = config_dir(tmp_path, "")
    (cfg / "sitl.toml").write_text("[autopilot]\noffboard_min_stream_s = 3.0\n")
    run = run_demo(tmp_path / "run", "--config", str(cfg), analysis=False)
    assert run.returncode == 3, run.stderr[-400:]
    (line,) = [ln for ln in run.stderr.splitlines() if ln.startswith("flightstack demo:")]
    assert line.startswith("flightstack demo: ABORT in offboard: offboard: set_mode OFFBOARD: "
                           "DENIED"), line  # fmt: skip
    assert line.endswith("(the vehicle: 'OFFBOARD refused: no setpoint stream')"), line
    # never flown: stood down (the SITL's hover start holds it up: handed AUTO.LAND)
    assert any("AUTO.LAND (requested)" in x for _, x in run.events("sitl.mcap"))
    said = [x for _, x in run.events() if x.startswith("vehicle: ")]
    assert "vehicle: armed" in said and "vehicle: OFFBOARD refused: no setpoint stream" in said


def test_a_ground_stations_hold_in_the_throw_is_an_abort_that_lands(tmp_path):
    """Not a pilot: a ground station (or PX4's own failsafe) switches to AUTO.LOITER in
    the throw. The flight stack aborts, names the mode, and lands the vehicle itself."""
    run = run_demo(tmp_path / "run", "--sitl-arg=--inject=gcs_hold@2.8", analysis=False)
    _aborted_and_landed(run, "mode: the vehicle left OFFBOARD for AUTO.LOITER")
    t_hold = next(t for t, x in run.events("sitl.mcap") if "-> AUTO.LOITER (requested)" in x)
    assert run.event_time("phase throw") < t_hold
    assert [x for x in _mode_requests(run, t_hold) if "AUTO.LAND" in x]  # ours, after

    # the same in our own landing (LAND starts ~9.8 s after OFFBOARD, down ~2.2 s later):
    # the throw is done, yet a hold is no pilot's: abort, and land again
    run = run_demo(tmp_path / "land", "--sitl-arg=--inject=gcs_hold@10.5", analysis=False)
    _aborted_and_landed(run, "mode: the vehicle left AUTO.LAND for AUTO.LOITER")
    t_hold = next(t for t, x in run.events("sitl.mcap") if "-> AUTO.LOITER (requested)" in x)
    assert run.event_time("phase land") < t_hold <= run.event_time("abort: mode:") <= t_hold + 0.05
    assert [x for x in _mode_requests(run, t_hold) if "AUTO.LAND" in x]  # ours, after


def test_the_kill_switch_in_the_balance_ends_the_run_hands_off(tmp_path):
    """The pilot kills the motors while the vehicle balances: it falls. The flight stack
    sees the disarm at once, sends no command (no land, no arm), logs the fall until the
    vehicle is down, and exits with the reason."""
    run = run_demo(tmp_path / "run", "--sitl-arg=--inject=kill@1.0", analysis=False)
    assert run.returncode == 3, run.stderr[-400:]
    (line,) = [ln for ln in run.stderr.splitlines() if ln.startswith("flightstack demo:")]
    assert "ABORT in balance: mode: the vehicle was disarmed in flight" in line, line
    t_kill = next(t for t, x in run.events("sitl.mcap") if "disarmed by the kill switch" in x)
    assert run.event_time("abort: mode: the vehicle was disarmed") - t_kill <= 0.05
    assert _mode_requests(run, t_kill) == []
    assert not [x for t, x in run.events("sitl.mcap") if t > t_kill and x.endswith(": armed")]
    t_ground = next(t for t, x in run.events("sitl.mcap") if "touchdown" in x)
    t_down = run.event_time("abort: the vehicle is down and disarmed")
    assert t_down is not None and t_ground <= t_down + 0.05  # logged through the fall
