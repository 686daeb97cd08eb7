"""An imperfect world, as a lab has: a vehicle whose thrust curve is not the configured
one (issue 3's thrust mismatch: the estimator's thrust scale k corrects the setpoints,
``[control] thrust_scale``) and motion capture with outliers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from tests.e2e.conftest import run_demo

pytestmark = pytest.mark.slow


def _config(tmp_path, mismatch: float = 1.0, compensate: bool = True, mocap: str = ""):
    d = tmp_path / "config"
    d.mkdir()
    (d / "sitl.toml").write_text(f"[physics]\nthrust_mismatch = {mismatch}\n[mocap]\n{mocap}")
    if not compensate:
        (d / "experiment.toml").write_text("[control]\nthrust_scale = false\n")
    return d


# 15 % weak (the side where the thrust limit bites); the estimator's tests take k > 1
# too (tests/flightstack/test_estimation.py). With marker swaps in the same flight: each
# demo costs ~10 s of the suite.
def test_a_thrust_curve_that_is_off_and_outlier_frames_neither_spoil_the_throw(tmp_path):
    """The vehicle makes 15 % less thrust than vehicle.toml says: the estimator's k finds
    it and the loop divides by it. And 2 % of the bodies' positions jump 20 cm for one
    frame (a marker swap): the estimator gates them and the pole-lost monitor waits for
    ``pole_confirm_s`` of bad frames. The throw succeeds."""
    mismatch = 0.85
    mocap = "outlier_prob = 0.02\noutlier_size = 0.2\n"
    run = run_demo(tmp_path / "run", "--config", str(_config(tmp_path, mismatch, mocap=mocap)))
    assert run.returncode == 0, run.stderr[-600:]
    assert run.summary()["success"] is True, run.summary().get("success_reasons")
    sp = [m for _, m in run.topics()["/setpoint"]]
    throw = [m for m in sp if m["phase"] == "throw"]
    k = np.array([m["thrust_scale"] for m in throw])
    assert len(k) > 100 and np.all(np.abs(k - mismatch) < 0.04), (k.min(), k.max())
    # what went out, times k, is what the controller asked for (unless saturated)
    free = [m for m in throw if not m["saturated"]]
    asked = np.array([m["a_q"] for m in free])
    made = np.array([m["a_q_sent"] * m["thrust_scale"] for m in free])
    np.testing.assert_allclose(made, asked, rtol=1e-12)
    # the analysis reports the same k as the vehicle as flown
    k_fit = run.summary()["vehicle"]["thrust_scale"]
    assert abs(k_fit["k_median"] - mismatch) < 0.02, k_fit
    # held at the start k is not observable: nothing is corrected before the balance
    assert all(m["thrust_scale"] == 1.0 for m in sp if m["phase"] in ("arm", "stream"))
    # the outliers did reach the flight stack: frames far off the vehicle's track
    p = np.array([m["p"] for _, m in run.topics()["/mocap/vehicle"]])
    jumps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert np.sum(jumps > 0.1) >= 20


def test_without_the_correction_the_balance_never_settles(tmp_path):
    """Why the correction is on by default: 15 % less thrust than configured leaves the
    hover LQR (no integral action) a steady height error beyond the settle tolerance."""
    cfg = _config(tmp_path, 0.85, compensate=False)
    with (cfg / "experiment.toml").open("a") as f:  # the steady error is there within 6 s
        f.write("[balance]\ntimeout_s = 6.0\n")
    run = run_demo(tmp_path / "run", "--config", str(cfg), analysis=False)
    assert run.returncode == 3, run.stderr[-400:]
    assert "balance: not settled within 6 s" in run.stderr, run.stderr[-400:]
    sp = [m for _, m in run.topics()["/setpoint"]]
    assert all(m["thrust_scale"] == 1.0 for m in sp)


def test_noisier_mocap_is_measured_before_the_flight_and_configured_away(tmp_path):
    """3x the estimator's assumed noise: measured while the vehicle is held still and
    reported as a warning before OFFBOARD, in the log and on the console even with
    --quiet (the balance then aborts: the filter takes the balanced pole for a released
    one); with [estimator] noise set to it, the throw works."""
    mocap = "noise_pos = 0.003\nnoise_ang = 0.026\n"
    (tmp_path / "a").mkdir()
    cfg = _config(tmp_path / "a", mocap=mocap)
    (cfg / "experiment.toml").write_text("[balance]\ntimeout_s = 8.0\n")  # it never settles
    run = run_demo(tmp_path / "a" / "run", "--config", str(cfg), analysis=False)
    assert run.returncode == 3, run.stderr[-400:]
    warned = [(t, text) for t, text in run.events() if "the estimator assumes" in text]
    assert warned and "noise_pos 1.0 mm" in warned[0][1], run.events()[:12]
    assert warned[0][0] <= run.event_time("phase offboard")
    # on the console too, though --quiet: a warning is not progress chatter
    lines = [ln for ln in run.stderr.splitlines() if ln.startswith("demo: t =")]
    assert any("warning: " in ln and "the estimator assumes" in ln for ln in lines), lines
    assert all("warning: " in ln for ln in lines), lines
    (tmp_path / "b").mkdir()
    cfg = _config(tmp_path / "b", mocap=mocap)
    (cfg / "experiment.toml").write_text("[estimator]\nnoise_pos = 0.003\nnoise_ang = 0.026\n")
    run = run_demo(tmp_path / "b" / "run", "--config", str(cfg))
    assert run.returncode == 0, run.stderr[-600:]
    assert run.summary()["success"] is True
    assert not [text for _, text in run.events() if "the estimator assumes" in text]
    assert run.event_time("mocap noise while still: 3.") is not None  # measured, no warning
    # and the filter, told the mocap's noise, is consistent with it (its NIS judged per mode)
    judged = run.summary()["nis"]["consistency"]
    assert {"attached", "free"} <= set(judged), judged
    assert all(c["verdict"] == "consistent" for c in judged.values()), judged
    assert "NIS" not in run.stdout  # no warning


def test_a_slow_vehicle_set_down_facing_away_throws_along_the_rooms_y_axis(tmp_path):
    """A lab's vehicle: thrust and rate loops 3x slower than the default 20 ms
    (vehicle.toml, read by the SITL and the flight stack alike), set down by hand facing
    -60 deg, in a room long along y ([throw] heading_deg = 90).

    - The plan keeps the commands that make the slow loops follow it within the bounds
      (throw.toml input_lag): no saturated throw setpoints. The seed's plan alone asks
      such a vehicle for thrust below a_q_min and 275 rad/s^2 at its end
      (tests/planner/test_throw_lag.py) and missed the release by 7.5 cm here.
    - The balance holds the pole at -60 deg and turns the vehicle 150 deg to +y (it
      diverged at 60 deg of yaw, 25 deg still flew, while it took world errors for body
      ones).
    - The throw goes up along +y, the analysis judges it in that plane, and the pole
      comes down metres along +y, not x."""
    d = tmp_path / "config"
    d.mkdir()
    (d / "vehicle.toml").write_text("rate_tau = 0.06\nthrust_tau = 0.06\n")
    (d / "experiment.toml").write_text(
        "[throw]\nheading_deg = 90.0\n[safety]\nfence_min = [-5.0, -5.0, -0.5]\n"
        "fence_max = [5.0, 9.0, 12.0]\n"
    )
    (d / "sitl.toml").write_text("[physics]\nstart_yaw = -60.0\n")
    run = run_demo(tmp_path / "run", "--config", str(d))
    assert run.returncode == 0, run.stderr[-600:]
    summary = run.summary()
    assert summary["success"] is True, summary.get("success_reasons")
    plan = json.loads((run.dir / "plan.json").read_text())
    assert plan["params"]["input_lag"]["rate_tau"] == 0.06
    throw = [m for _, m in run.topics()["/setpoint"] if m["phase"] == "throw"]
    assert len(throw) > 200 and sum(m["saturated"] for m in throw) <= 2  # the seed's plan: 7
    assert "warning: the throw from" not in run.stderr  # the pole fits the fence along +y
    assert "the pole reaches" not in " ".join(text for _, text in run.events())
    assert summary["release"]["heading_deg"] == pytest.approx(90.0)
    truth = run.topics("sitl.mcap")

    def heading(q):
        w, x, y, z = q
        return math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))

    assert abs(heading(truth["/truth/vehicle"][0][1]["q"]) + 60.0) < 1.0
    t_throw = run.event_time("phase throw")
    veh = [m for t, m in truth["/truth/vehicle"] if t >= t_throw]
    assert abs(heading(veh[0]["q"]) - 90.0) < 2.0  # within [balance] yaw_tol, 0.03 rad
    start, pole_end = veh[0]["p"], truth["/truth/pole"][-1][1]["p"]
    assert pole_end[1] - start[1] > 4.0 and abs(pole_end[0] - start[0]) < 0.3


def test_the_catch_throw_is_flown_to_success_and_comes_down_catchable(tmp_path):
    """configs/catch: the harder throw whose pole comes back down nearly upright. The
    pitch rate still changes fast in its last 50 ms: the throw keeps tracking it through
    the release's thrust cut, so theta meets the criterion too; the pole then crosses
    its release height inside the cup's limit."""
    catch = Path(__file__).resolve().parents[2] / "configs" / "catch"
    run = run_demo(tmp_path / "run", "--config", str(catch))
    assert run.returncode == 0, run.stderr[-400:]
    s = run.summary()
    assert s["success"] is True, s["success_reasons"]
    cross = s["prediction"]["crossing"]
    assert cross["tilt_deg"] < cross["cup_tilt_limit_deg"] - 2.0, cross
