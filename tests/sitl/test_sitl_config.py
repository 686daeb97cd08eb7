"""sitl.toml and the --inject grammar: validated, one-line errors naming file, field, value."""

from __future__ import annotations

import math

import pytest

from planner.errors import ConfigError
from sitl.config import INJECT_DEFAULT_VALUE, find_sitl_config, load_sitl_config
from sitl.injection import InjectionSchedule, parse_inject
from sitl.mavlink_endpoint import parse_url


def test_shipped_file_is_the_documented_defaults():
    path = find_sitl_config(None)
    assert path is not None and path.name == "sitl.toml"
    assert load_sitl_config(path) == load_sitl_config(None)


@pytest.mark.parametrize(
    "text, words",
    [
        ("[clock]\ntick_hz = 0.5\n", ["tick_hz", "0.5", "[10, 1000]"]),
        ("[clock]\nmode = 'fast'\n", ["mode", "'fast'", "lockstep"]),
        ("[autopilot]\ncom_of_los_t = 1.0\n", ["unknown field", "com_of_los_t"]),
        ("[clock]\ntick_hz = 300.0\n", ["physics.rate_hz", "tick_hz"]),
        ("[mavlink]\nsigning_key = 'abc'\n", ["signing_key", "64 hex"]),
        ("[[inject]]\nkind = 'meteor'\nt = 1.0\n", ["inject", "kind", "meteor"]),
        ("[[inject]]\nkind = 'link_loss'\nvehicle = 3\n", ["vehicle 3", "1"]),
        ("vehicles = \n", ["not valid TOML"]),
    ],
)
def test_bad_files_name_file_field_and_value(tmp_path, text, words):
    path = tmp_path / "sitl.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_sitl_config(path)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg
    for w in words:
        assert w in msg


def test_inject_grammar():
    assert parse_inject("link_loss@2.5:0.5") == {"kind": "link_loss", "t": 2.5, "dur": 0.5}
    assert parse_inject("pole_push@1:0:0.7") == {
        "kind": "pole_push", "t": 1.0, "dur": 0.0, "value": 0.7,
    }  # fmt: skip
    for bad in ("meteor@1", "link_loss", "link_loss@x", "link_loss@1:2:3:4"):
        with pytest.raises(ConfigError, match="--inject"):
            parse_inject(bad)
    cfg = load_sitl_config(None, inject=[parse_inject("thrust_loss@1:0.5")])
    (inj,) = cfg.inject
    assert inj.kind == "thrust_loss" and inj.vehicle == 1 and math.isnan(inj.value)
    with pytest.raises(ConfigError, match="thrust_loss value"):
        load_sitl_config(None, inject=[parse_inject("thrust_loss@1:0.5:7")])
    # a pilot switches to a mode a pilot flies (not OFFBOARD 6, not AUTO 4)
    for main in (6, 4, 3.5):
        with pytest.raises(ConfigError, match=r"pilot_takeover value = .* MANUAL.*POSCTL"):
            load_sitl_config(None, inject=[parse_inject(f"pilot_takeover@1:2:{main}")])
    (inj,) = load_sitl_config(None, inject=[parse_inject("pilot_takeover@1:2:7")]).inject
    assert inj.value == 7


def test_schedule_counts_from_the_first_offboard_entry():
    cfg = load_sitl_config(
        None,
        inject=[parse_inject("thrust_loss@1:0.5"), parse_inject("pole_push@0.2:0:0.3")],
    )
    sched = InjectionSchedule(cfg.inject)
    assert sched.due(100.0, None) == []  # never in OFFBOARD yet
    seen = []
    for k in range(300):
        t = 5.0 + k * 0.01
        seen += [(round(t - 5.0, 2), a.phase, a.inject.kind, a.value) for a in sched.due(t, 5.0)]
    assert seen == [
        (0.2, "start", "pole_push", 0.3),
        (1.0, "start", "thrust_loss", INJECT_DEFAULT_VALUE["thrust_loss"]),
        (1.5, "end", "thrust_loss", INJECT_DEFAULT_VALUE["thrust_loss"]),
    ]


def test_urls():
    assert parse_url("udpout:127.0.0.1:14540") == ("udpout", "127.0.0.1", 14540)
    assert parse_url("udpin::14550") == ("udpin", "127.0.0.1", 14550)
    for bad in ("tcp:127.0.0.1:5760", "udpout:127.0.0.1", "udpout:h:x", "udpout:h:0"):
        with pytest.raises(Exception, match="MAVLink URL"):
            parse_url(bad)
