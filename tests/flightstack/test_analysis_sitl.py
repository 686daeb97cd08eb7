"""`flightstack analyze` on a real lockstep SITL run (`flightstack demo`): every logged
message validates against its channel's schema, the release found by the analysis is
the one in the raw truth log, every plot is drawn, and a cut run log still analyzes."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest

import runlog
from flightstack.analysis import analyze_run
from runlog.message import viewer_problems


@pytest.fixture(scope="module")
def demo_dir(demo_run) -> Path:
    """The session's one plain ``flightstack demo`` (``tests/conftest.py``)."""
    out = demo_run.dir
    if not (out / "run.mcap").is_file() or not (out / "sitl.mcap").is_file():
        pytest.fail(f"demo wrote no logs (exit {demo_run.returncode}): {demo_run.stderr[-2000:]}")
    return out


@pytest.mark.slow
def _shape(obj):
    """The types of a message, recursively (a float that becomes None shows here)."""
    if isinstance(obj, dict):
        return tuple((k, _shape(v)) for k, v in obj.items())
    if isinstance(obj, list):
        return ("list", tuple(sorted({_shape(v) for v in obj}, key=repr)))
    return type(obj).__name__


def test_real_logs_validate_against_their_schemas(demo_dir: Path) -> None:
    """Every message of a new shape (its values' types, nested) is validated, and every
    20th of the rest: jsonschema on all ~40,000 took 13 s; a value that turns None or
    a field that appears is a new shape."""
    for name in ("run.mcap", "sitl.mcap"):
        reader = runlog.LogReader(demo_dir / name)
        validators: dict[str, jsonschema.protocols.Validator] = {}
        shapes: set = set()
        count = validated = 0
        for rec in reader:
            v = validators.get(rec.topic)
            if v is None:
                schema = reader.schemas[rec.topic][1]
                cls = jsonschema.validators.validator_for(schema)
                cls.check_schema(schema)
                assert viewer_problems(schema) == [], (name, rec.topic, viewer_problems(schema))
                v = validators[rec.topic] = cls(schema)
            shape = (rec.topic, _shape(rec.data))
            if shape not in shapes or count % 20 == 0:
                shapes.add(shape)
                v.validate(rec.data)
                validated += 1
            count += 1
        assert reader.complete and count > 1000 and validated >= count // 20, name
        assert reader.schemas["/events"][0] == "foxglove.Log"
    reader = runlog.LogReader(demo_dir / "run.mcap")
    for _ in reader.records(topics=["/setpoint"]):
        pass
    run_topics = set(reader.schemas)
    assert {"/setpoint", "/events", "/tf", "/scene", "/estimate/pole"} <= run_topics


@pytest.mark.slow
def test_analysis_release_matches_raw_truth(demo_dir: Path, tmp_path: Path) -> None:
    s = analyze_run(demo_dir, out=tmp_path / "report")
    t_throw = next(
        t
        for topic, t, d in runlog.read(demo_dir / "run.mcap", ["/events"])
        if d["message"].startswith("phase throw")
    )
    t_release = next(
        t
        for _, t, d in runlog.read(demo_dir / "sitl.mcap", ["/truth/contact"])
        if t >= t_throw and not d["attached"]
    )
    rel = s["release"]
    assert rel["t_release"] == pytest.approx(t_release * 1e-9, abs=1e-9)
    # the SITL's release instant (substep resolution), not the next 200 Hz sample:
    # the SITL logs a truth sample of its own there
    t_event = next(
        t
        for _, t, d in runlog.read(demo_dir / "sitl.mcap", ["/events"])
        if t >= t_throw and d["message"].startswith("vehicle 1: release: ")
    )
    assert t_release == t_event
    assert rel["t_release"] == t_event * 1e-9
    assert rel["source"] == "SITL release event, truth sample at it"
    assert rel["after_throw_start_s"] == pytest.approx((t_release - t_throw) * 1e-9, abs=1e-9)
    x_release = [
        d["p"][0]
        for _, t, d in runlog.read(demo_dir / "sitl.mcap", ["/truth/vehicle"])
        if t == t_release
    ]
    assert rel["flown"]["x_q"] + rel["origin_xz"][0] == pytest.approx(x_release[0], abs=1e-9)
    assert isinstance(s["success"], bool)
    assert s["setpoints"]["rate_hz"] == pytest.approx(100.0, rel=1e-3)
    assert s["mavlink"]["packet_loss"]["lost"] >= 0
    for name, info in s["plots"].items():
        assert info["status"] == "ok", name
        assert (tmp_path / "report" / name).stat().st_size > 5000
    assert json.loads((tmp_path / "report" / "summary.json").read_text())["release"]
    # The catch point, predicted from the flight stack's own free-flight estimates,
    # against the crossing in the truth: known to ~2 cm 0.1 s ahead, better as the
    # flight goes on, and better than the plan's open-loop prediction by the end.
    pred = s["prediction"]
    assert pred["available"] and pred["reference"] == "truth"
    assert 0.5 < pred["crossing"]["after_release_s"] < 2.0
    near = pred["at_lead"]["0.1"]
    assert near["position_error_m"] < 0.02 and abs(near["time_error_ms"]) < 10.0
    err = np.asarray(pred["predictions"]["position_error_m"])
    assert len(err) >= 30 and np.median(err[-10:]) < np.median(err[:10])
    assert pred["plan"] is not None and np.median(err[-10:]) < pred["plan"]["position_error_m"]


@pytest.mark.slow
def test_cut_real_log_still_analyzes(demo_dir: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "cut"
    run_dir.mkdir()
    data = (demo_dir / "run.mcap").read_bytes()
    (run_dir / "run.mcap").write_bytes(data[: len(data) // 2])  # killed mid-flight
    (run_dir / "sitl.mcap").write_bytes((demo_dir / "sitl.mcap").read_bytes())
    s = analyze_run(run_dir, plan=demo_dir / "plan.json", plots=False)
    assert s["logs"]["run"]["complete"] is False
    assert s["setpoints"]["count"] > 100
