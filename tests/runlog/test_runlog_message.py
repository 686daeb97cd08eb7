"""Schemas derived from type hints, JSON encoding, NaN -> null, round trip."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import jsonschema
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from runlog_types import Everything, Mode, TruthPole, Vec

from runlog import Message, SchemaError, encode_json, foxglove
from runlog.message import encode_json_stdlib, viewer_problems, viewer_schema


def _everything(**over) -> Everything:
    kw = dict(
        f=1.5,
        i=3,
        b=True,
        s="x",
        lf=[1.0, 2.0],
        li=[1, 2],
        t3=(0.0, 1.0, 2.0),
        tv=(1.0,),
        mixed=(1, "a"),
        opt=None,
        opt_vec=Vec(1.0, 2.0),
        nested=Vec(3.0, 4.0),
        vecs=[Vec(0.0, 1.0)],
        lit="free",
        mode=Mode.FREE,
        d={"a": 1.0},
    )
    kw.update(over)
    return Everything(**kw)


ALL_TYPES = [
    Everything,
    TruthPole,
    foxglove.Log,
    foxglove.FrameTransform,
    foxglove.SceneUpdate,
    foxglove.SceneEntity,
]


@pytest.mark.parametrize("cls", ALL_TYPES)
def test_derived_schema_is_valid_json_schema_and_viewer_readable(cls: type[Message]) -> None:
    schema = cls.json_schema()
    validator = jsonschema.validators.validator_for(schema)
    assert validator is jsonschema.Draft7Validator
    validator.check_schema(schema)
    assert schema["title"] == cls.schema_name()
    exact = cls.exact_schema()
    assert set(exact["required"]) == set(exact["properties"]) == set(schema["properties"])
    assert viewer_problems(schema) == []


def test_validators_use_the_exact_schema() -> None:
    schema = TruthPole.json_schema()
    good = {"t": None, "p": [1.0, None], "v": [], "n": [], "omega": [], "attached": True}
    jsonschema.validate(good, schema)  # nulls pass: the exact schema, not the viewer's
    for bad in ({**good, "t": "now"}, {**good, "extra": 1}, {k: good[k] for k in list(good)[1:]}):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, schema)


def test_viewer_problems_catch_what_foxglove_refuses() -> None:
    bad = {
        "type": "object",
        "properties": {
            "nullable": {"type": ["number", "null"]},
            "union": {"anyOf": [{"type": "number"}, {"type": "null"}]},
            "free": {"type": "object"},
            "nested_list": {"type": "array", "items": {"type": "array", "items": {}}},
            "enum": {"oneOf": [{"const": "a"}]},
        },
    }
    problems = viewer_problems(bad)
    assert len(problems) == 5, problems
    assert viewer_problems(viewer_schema(bad)) == []


def test_schema_maps_each_hint() -> None:
    props = Everything.exact_schema()["properties"]
    assert props["f"]["type"] == ["number", "null"]
    assert props["i"] == {"type": "integer"}
    assert props["t3"]["minItems"] == props["t3"]["maxItems"] == 3
    assert props["mixed"]["items"] == [{"type": "integer"}, {"type": "string"}]
    assert props["opt_vec"]["anyOf"][1] == {"type": "null"}
    assert props["lit"] == {"enum": ["attached", "free"]}
    assert props["mode"] == {"enum": ["attached", "free"]}
    assert props["unit"]["unit"] == "m/s"
    assert props["nested"]["properties"]["x"]["type"] == ["number", "null"]


def test_encoded_message_validates_and_round_trips() -> None:
    msg = _everything(f=math.nan, lf=[math.inf, 1.0], opt=-math.inf)
    data = json.loads(encode_json(msg))
    jsonschema.validate(data, Everything.json_schema())
    assert data["f"] is None and data["lf"] == [None, 1.0] and data["opt"] is None
    back = Everything.from_dict(data)
    assert math.isnan(back.f) and math.isnan(back.lf[0]) and back.opt is None
    assert back.nested == Vec(3.0, 4.0) and back.mode is Mode.FREE and back.t3 == (0.0, 1.0, 2.0)


def test_numpy_values_are_encoded_as_plain_json() -> None:
    msg = TruthPole(
        t=np.float64(0.5),
        p=np.array([1.0, np.nan, 3.0]),
        v=np.zeros(3, dtype=np.float32),
        n=[np.float32(0.0), 0.0, 1.0],
        omega=np.array([1, 2, 3]),
        attached=np.bool_(True),
    )
    data = json.loads(encode_json(msg))
    jsonschema.validate(data, TruthPole.json_schema())
    assert data["p"] == [1.0, None, 3.0] and data["omega"] == [1, 2, 3] and data["attached"] is True


def test_unsupported_hint_is_a_schema_error_naming_the_field() -> None:
    @dataclass
    class Bad(Message):
        x: complex

    with pytest.raises(SchemaError, match=r"Bad\.x"):
        Bad.json_schema()


def test_non_dataclass_message_is_a_schema_error() -> None:
    class NotData(Message):
        x: float

    with pytest.raises(SchemaError, match="NotData"):
        NotData.json_schema()


def test_frozen_and_slots_subclasses_work() -> None:
    @dataclass(frozen=True, slots=True)
    class Frozen(Message):
        a: float
        b: list[int] = field(default_factory=list)

    assert json.loads(encode_json(Frozen(1.0, [2]))) == {"a": 1.0, "b": [2]}
    assert Frozen.json_schema()["properties"]["b"]["items"] == {"type": "integer"}


floats = st.floats(allow_nan=True, allow_infinity=True)


@given(st.lists(floats, max_size=8), floats)
def test_any_float_encodes_to_valid_json(values: list[float], t: float) -> None:
    msg = TruthPole(t=t, p=values, v=[], n=[], omega=[], attached=False)
    raw = encode_json(msg)
    data = json.loads(raw)  # strict JSON: no NaN/Infinity tokens
    assert b"NaN" not in raw and b"Infinity" not in raw
    jsonschema.validate(data, TruthPole.json_schema())
    for got, want in zip(data["p"], values, strict=True):
        assert got == (want if math.isfinite(want) else None)


def test_log_level_enum_matches_foxglove() -> None:
    names = [o["title"] for o in foxglove.Log.json_schema()["properties"]["level"]["oneOf"]]
    assert names == ["UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"]


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.tuples(inner, inner)
        | st.dictionaries(st.text(max_size=5), inner, max_size=4)
    ),
    max_leaves=20,
)


@given(json_values)
def test_encoding_reads_back_as_json_dumps_of_the_sanitized_value(value) -> None:
    """orjson's bytes (floats and non-ASCII text spelled its way) read back as the
    very values json.dumps writes, float bits and -0.0 included."""
    from runlog.message import sanitize

    ref = json.dumps(sanitize(value), allow_nan=False, separators=(",", ":"))
    assert repr(json.loads(encode_json(value))) == repr(json.loads(ref))
    msg = _everything(d={"v": 1.0}, lf=[1.0, math.nan])
    assert repr(json.loads(encode_json(msg))) == repr(json.loads(encode_json_stdlib(msg)))


@given(json_values)
def test_stdlib_encoding_is_json_dumps_of_the_sanitized_value(value) -> None:
    # what the one-time C encoder must write: json.dumps' own bytes
    from runlog.message import sanitize

    ref = json.dumps(sanitize(value), allow_nan=False, separators=(",", ":")).encode()
    assert encode_json_stdlib(value) == ref
    assert (
        encode_json_stdlib(_everything(d={"v": 1.0}, lf=[1.0, math.nan]))
        == json.dumps(
            sanitize(_everything(d={"v": 1.0}, lf=[1.0, math.nan])),
            allow_nan=False,
            separators=(",", ":"),
        ).encode()
    )


def test_an_attribute_that_is_no_field_is_not_encoded() -> None:
    v = Vec(1.0, 2.0)
    plain = encode_json(v)
    v.note = "scratch"  # not a field: the instance dict is no longer the field dict
    assert encode_json(v) == plain == b'{"x":1.0,"y":2.0}'
    v.y = math.inf  # a field set again keeps its place
    assert encode_json(v) == b'{"x":1.0,"y":null}'


def test_a_circular_value_is_a_value_error_not_a_crash() -> None:
    loop: list = []
    loop.append(loop)
    with pytest.raises((ValueError, RecursionError)):
        encode_json(loop)
