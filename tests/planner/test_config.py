"""planner/config.py: specs load the shipped files and reject bad ones in one line."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given
from hypothesis import strategies as st

from planner.config import (
    DEFAULT_CONFIG_DIR,
    PoleConfig,
    ThrowConfig,
    VehicleConfig,
    load_planner_configs,
    load_spec,
    resolve_file,
)
from planner.errors import ConfigError


def test_shipped_files_load_and_match_the_seed():
    c = load_planner_configs()
    assert c.throw.s_T == (1.5, 2.0, 0.3, 5.5, -0.48, 0.48, 2.5)
    assert c.throw.u_T == (4.48, 2.5)
    assert c.throw.T == 2.5 and c.pole.L == 0.62
    assert (c.vehicle.a_q_min, c.vehicle.a_q_max, c.vehicle.omega_max) == (1.0, 20.0, 10.0)


def test_every_shipped_field_is_documented_in_the_file():
    """Each field of each spec appears in its file with a comment (unit, range, source)."""
    for cls, name in ((VehicleConfig, "vehicle.toml"), (PoleConfig, "pole.toml"),
                      (ThrowConfig, "throw.toml")):  # fmt: skip
        lines = (DEFAULT_CONFIG_DIR / name).read_text().splitlines()
        for f in dataclasses.fields(cls):
            if f.name == "weights":
                continue  # a table
            assert f.metadata.get("unit"), f.name
            i = next((i for i, ln in enumerate(lines) if ln.startswith(f"{f.name} ")), None)
            assert i is not None, f"{name}: {f.name} missing"
            assert "#" in lines[i] or lines[i - 1].startswith("#"), f"{name}: {f.name} undocumented"


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_out_of_range_value_names_file_field_value_and_range(tmp_path):
    p = _write(tmp_path, "vehicle.toml", "a_q_max = 99.0\n")
    with pytest.raises(ConfigError) as exc:
        load_spec(VehicleConfig, p)
    msg = str(exc.value)
    assert "\n" not in msg
    assert str(p) in msg and "'a_q_max'" in msg and "99.0" in msg and "[10, 60]" in msg


def test_unknown_field_is_rejected(tmp_path):
    p = _write(tmp_path, "pole.toml", "L = 0.6\nlenght = 1.0\n")
    with pytest.raises(ConfigError, match=r"pole\.toml: unknown field 'lenght'"):
        load_spec(PoleConfig, p)


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ('T = "long"\n', r"field 'T' = 'long' must be a number"),
        ("nodes = 50.5\n", r"field 'nodes' = 50.5 must be an integer"),
        ("s_T = [1, 2, 3]\n", r"field 's_T' = \[1, 2, 3\] must be a list of 7 numbers"),
        ("weights = 3\n", r"field 'weights' must be a table"),
        ("[weights]\nalpha = -1.0\n", r"\[weights\]: field 'alpha' = -1.0 is outside"),
        ("T = true\n", r"field 'T' = True must be a number"),
    ],
)
def test_wrong_types_are_rejected(tmp_path, text, pattern):
    p = _write(tmp_path, "throw.toml", text)
    with pytest.raises(ConfigError, match=pattern) as exc:
        load_spec(ThrowConfig, p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


def test_cross_field_validation_and_bad_toml(tmp_path):
    p = _write(tmp_path, "vehicle.toml", "a_q_min = 5.0\nthrust_full = 15.0\na_q_max = 16.0\n")
    with pytest.raises(ConfigError, match="cannot reach a_q_max"):
        load_spec(VehicleConfig, p)
    p = _write(tmp_path, "pole.toml", "L = = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_spec(PoleConfig, p)
    with pytest.raises(ConfigError, match="no such config file"):
        load_spec(PoleConfig, tmp_path / "missing.toml")


def test_overrides_apply_and_are_validated(tmp_path):
    t = load_spec(ThrowConfig, None, {"T": 3.0, "weights": {"alpha": 2.0}})
    assert t.T == 3.0 and t.weights.alpha == 2.0 and t.weights.omega_y == 8.0
    with pytest.raises(ConfigError, match="overrides.*'nodes' = 5 is outside"):
        load_spec(ThrowConfig, DEFAULT_CONFIG_DIR / "throw.toml", {"nodes": 5})


def test_resolve_file(tmp_path):
    own = _write(tmp_path, "pole.toml", "L = 0.5\n")
    assert resolve_file(tmp_path, "pole.toml") == own
    assert resolve_file(tmp_path, "throw.toml") == DEFAULT_CONFIG_DIR / "throw.toml"
    assert resolve_file(own, "pole.toml") == own
    assert resolve_file(own, "vehicle.toml") == DEFAULT_CONFIG_DIR / "vehicle.toml"
    assert load_planner_configs(tmp_path).pole.L == 0.5
    with pytest.raises(ConfigError, match="no such config file or directory"):
        resolve_file(tmp_path / "nope", "pole.toml")


def test_thrust_mapping_round_trip():
    v = VehicleConfig()
    for a in (1.0, 4.48, 9.81, 20.0):
        assert v.thrust_to_accel(v.accel_to_thrust(a)) == pytest.approx(a, rel=1e-12)
    assert 0.0 < v.hover_thrust < 1.0
    assert v.thrust_to_accel(1.0) == pytest.approx(v.thrust_full)


@given(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([0.0, 0.3, 0.7, 1.0]),
)
def test_accel_to_thrust_scalar_path_equals_the_array_path(a_q, curve):
    """The float fast path (one setpoint) computes the numpy path's numbers bit for bit."""
    import math

    import numpy as np

    from planner.config import VehicleConfig

    v = VehicleConfig(thrust_curve=curve)
    fast = v.accel_to_thrust(a_q)
    ref = float(v.accel_to_thrust(np.array([a_q]))[0])
    assert isinstance(fast, float)
    assert fast == ref or (math.isnan(fast) and math.isnan(ref))
