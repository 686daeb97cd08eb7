"""experiment.toml: every field documented, loads, and bad values fail in one line."""

from __future__ import annotations

import dataclasses
import re
import typing
from pathlib import Path

import pytest

from flightstack.config import ExperimentConfig, load_experiment_config
from planner.config import DEFAULT_CONFIG_DIR
from planner.errors import ConfigError

TOML = DEFAULT_CONFIG_DIR / "experiment.toml"


def _fields(cls, prefix=""):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            yield from _fields(hints[f.name], f"{prefix}{f.name}.")
        else:
            yield prefix + f.name, f


def test_every_field_has_unit_and_doc():
    for name, f in _fields(ExperimentConfig):
        assert f.metadata.get("doc"), name
        assert "unit" in f.metadata, name


def test_shipped_file_loads_and_sets_every_field_with_a_comment():
    cfgs = load_experiment_config()
    assert cfgs.path == TOML
    text = TOML.read_text()
    for name, _ in _fields(ExperimentConfig):
        key = name.rsplit(".", 1)[-1]
        assert re.search(rf"^{key} = .*$", text, re.M), name
    for line in text.splitlines():
        if re.match(r"^\w+ = ", line):
            assert "#" in line or "# " in text.split(line)[0].splitlines()[-1], line
    assert cfgs.experiment.link.setpoint_rate_hz == 100.0


@pytest.mark.parametrize(
    ("table", "body", "expect"),
    [
        ("safety", "tilt_max = 5.0", r"tilt_max.*outside the allowed range"),
        ("safety", "fence_min = [0.0, 0.0, 20.0]", r"fence_min .* must be below fence_max"),
        ("balance", "timeout_s = 'long'", r"timeout_s.*must be a number"),
        ("control", "model_lag = 1", r"model_lag.*true or false"),
        ("recover", "clearence_m = 1.0", r"unknown field 'clearence_m'"),
        ("link", "setpoint_rate_hz = 5000.0", r"setpoint_rate_hz.*outside"),
        ("link", "signing_key = 'abc'", r"signing_key must be 64 hex digits .* got 3 char"),
        ("safety", "battery_min_pct = 120.0", r"battery_min_pct.*outside the allowed range"),
    ],
)
def test_bad_values_fail_with_one_line_naming_file_and_field(tmp_path, table, body, expect):
    path = tmp_path / "experiment.toml"
    path.write_text(f"[{table}]\n{body}\n")
    with pytest.raises(ConfigError) as err:
        load_experiment_config(tmp_path)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg
    assert re.search(expect, msg), msg


def test_cli_reports_a_bad_config_in_one_line(tmp_path, capsys):
    from flightstack.cli import main

    (tmp_path / "experiment.toml").write_text("[safety]\ntilt_max = -1.0\n")
    code = main(["fly", "--config", str(tmp_path), "--plan", str(Path("nonexistent.json"))])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "tilt_max" in err[0]


def test_cli_refuses_an_empty_campaign_in_one_line(tmp_path, capsys):
    from flightstack.cli import main

    code = main(["demo", "--runs", "0", "--out", str(tmp_path / "camp")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == ["flightstack demo: --runs 0: expected 1 or more"]
    assert not (tmp_path / "camp").exists()  # refused before anything was made
