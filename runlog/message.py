"""Typed log messages: a dataclass that owns its JSON schema and its JSON encoding.

A message type is a ``@dataclass`` subclass of :class:`Message`. Its JSON schema
is derived from the type hints, so the schema written to the MCAP channel and the
data written on it cannot drift apart::

    @dataclass
    class TruthPole(Message):
        SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.TruthPole"
        t: float
        p: list[float]
        attached: bool

Supported field types: ``float``, ``int``, ``bool``, ``str``, ``list[X]``,
``tuple[X, ...]``, ``tuple[X, Y, Z]``, ``dict[str, X]``, ``Optional[X]`` /
``X | None``, ``Literal[...]``, ``Enum`` subclasses, ``Any`` and nested
:class:`Message` dataclasses. A field may override its schema with
``field(metadata={"schema": {...}})``; ``metadata={"description": ..., "unit": ...}``
documents it.

JSON has no NaN: every non-finite float is written as ``null``, so every float
field's exact schema admits ``null``.

One schema document serves two readers (:func:`schema_document`):

- validators (``jsonschema``, draft-07) follow the root ``$ref`` to the *exact*
  schema in ``definitions`` (draft-07 ignores the siblings of ``$ref``): nullable
  floats as ``"type": ["number", "null"]``, required fields, no extra fields;
- viewers read the root's ``type``/``properties``: the same fields in the plain
  subset Foxglove's JSON-schema reader accepts (one ``type`` string per field,
  ``oneOf`` only for numeric enums, objects always with ``properties``, arrays
  always with typed ``items``). :func:`viewer_problems` checks that subset.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import types
import typing
from typing import Any, ClassVar

import orjson

from runlog.errors import SchemaError

JSON_SCHEMA_DIALECT = "http://json-schema.org/draft-07/schema#"

_NUMBER = {"type": ["number", "null"]}


class Message:
    """Base class of every logged message type (a dataclass with a JSON schema).

    The base itself is not a dataclass, so subclasses may be frozen or use slots.

    Subclasses set ``SCHEMA_NAME`` (the MCAP schema name, e.g.
    ``"pole_acrobatics.TruthPole"``); without it the name is ``module.ClassName``.
    """

    SCHEMA_NAME: ClassVar[str] = ""

    @classmethod
    def schema_name(cls) -> str:
        """The MCAP schema name of this message type."""
        return cls.__dict__.get("SCHEMA_NAME") or f"{cls.__module__}.{cls.__qualname__}"

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """The channel's schema document: exact (validators) + viewer form (cached)."""
        cached = cls.__dict__.get("_runlog_schema")
        if cached is None:
            cached = schema_document(_object_schema(cls), cls.schema_name())
            type.__setattr__(cls, "_runlog_schema", cached)
        return cached

    @classmethod
    def exact_schema(cls) -> dict[str, Any]:
        """The exact schema of the data (draft-07): nullable floats, required fields."""
        return cls.json_schema()["definitions"]["exact"]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict; numpy values converted, non-finite floats -> None."""
        return sanitize(self)

    def to_json(self) -> bytes:
        """Compact JSON bytes as written to the log."""
        return encode_json(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Message:
        """Rebuild a message from its dict (as returned by ``runlog.read``)."""
        return _from_json(cls, data)


def _json_default(obj: Any) -> Any:
    """json.dumps hook: nested messages, numpy arrays/scalars, enums."""
    if isinstance(obj, Message):
        fields = _fields(type(obj))
        d = getattr(obj, "__dict__", None)
        # A dataclass's __init__ sets exactly its fields, in order: the instance dict
        # is the field dict (without building one) unless something else was added.
        if d is not None and len(d) == len(fields):
            return d
        return {f.name: getattr(obj, f.name) for f in fields}
    if isinstance(obj, enum.Enum):
        return obj.value
    tolist = getattr(obj, "tolist", None)  # numpy arrays and numpy scalars
    if tolist is not None:
        return tolist()
    if isinstance(obj, tuple | set | frozenset):
        return list(obj)
    raise TypeError(f"cannot log a value of type {type(obj).__name__}: {obj!r:.60}")


_c_make_encoder = getattr(json.encoder, "c_make_encoder", None)
#: json.dumps makes a JSONEncoder and a C encoder for every call (~2 us of a message's
#: ~10 us); this C encoder is made once with the settings ``_dumps`` documents, so it
#: writes the same bytes. No circular-reference bookkeeping: a cycle ends in
#: RecursionError, reported as json's ValueError.
_C_ENCODER = (
    _c_make_encoder(
        None,  # markers: no cycle check
        _json_default,
        json.encoder.encode_basestring_ascii,  # ensure_ascii, as json.dumps
        None,  # indent
        ":",
        ",",
        False,  # sort_keys
        False,  # skipkeys
        False,  # allow_nan
    )
    if _c_make_encoder is not None
    else None
)


def _dumps(obj: Any) -> str:
    """``json.dumps(obj, allow_nan=False, default=_json_default, separators=(",", ":"))``."""
    if _C_ENCODER is None:
        return json.dumps(obj, allow_nan=False, default=_json_default, separators=(",", ":"))
    try:
        return "".join(_C_ENCODER(obj, 0))
    except RecursionError:
        raise ValueError("Circular reference detected") from None


#: orjson: messages are dataclasses handed to ``_json_default`` (exactly their
#: fields), NaN and infinities become null as ``sanitize`` makes them, non-str keys
#: become strings as json makes them; numpy values go through ``tolist`` as in json.
_ORJSON_OPTION = orjson.OPT_PASSTHROUGH_DATACLASS | orjson.OPT_NON_STR_KEYS


def encode_json(obj: Any) -> bytes:
    """Encode a message (or dict) as compact JSON, non-finite floats as null.

    orjson writes it (a run log's main cost per message: ~0.5-1 us against 2-12 us
    for json's C encoder, same values when read back; its floats and non-ASCII text
    are spelled differently). What orjson refuses (an int beyond 64 bits, a cycle, a
    value nothing can log) takes the json path, which says what is wrong. That
    path lets ``json`` refuse NaN; only then is the object sanitized, so the common
    all-finite message is encoded in one pass.
    """
    try:
        return orjson.dumps(obj, default=_json_default, option=_ORJSON_OPTION)
    except TypeError:  # orjson.JSONEncodeError
        pass
    return encode_json_stdlib(obj)


def encode_json_stdlib(obj: Any) -> bytes:
    """:func:`encode_json` by the standard library's json alone."""
    try:
        text = _dumps(obj)
    except ValueError:
        text = _dumps(sanitize(obj))
    return text.encode()


def sanitize(obj: Any) -> Any:
    """Recursively convert to plain JSON types; non-finite floats become None."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, int):
        return obj
    if isinstance(obj, dict):
        return {str(k): sanitize(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [sanitize(v) for v in obj]
    return sanitize(_json_default(obj))


def _fields(cls: type) -> tuple[dataclasses.Field, ...]:
    cached = cls.__dict__.get("_runlog_fields")
    if cached is None:
        if not dataclasses.is_dataclass(cls):
            raise SchemaError(f"{cls.__qualname__} is a Message but not a @dataclass")
        cached = tuple(dataclasses.fields(cls))
        type.__setattr__(cls, "_runlog_fields", cached)
    return cached


def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except NameError as exc:
        raise SchemaError(f"{cls.__qualname__}: cannot resolve a type hint ({exc})") from exc


def _object_schema(cls: type) -> dict[str, Any]:
    hints = _hints(cls)
    props: dict[str, Any] = {}
    for f in _fields(cls):
        where = f"{cls.__qualname__}.{f.name}"
        schema = (
            dict(f.metadata["schema"]) if "schema" in f.metadata else _schema(hints[f.name], where)
        )
        for key in ("description", "unit"):
            if key in f.metadata:
                schema[key] = f.metadata[key]
        props[f.name] = schema
    schema: dict[str, Any] = {
        "type": "object",
        "properties": props,
        "required": list(props),
        "additionalProperties": False,
    }
    doc = (cls.__doc__ or "").strip()
    if doc and not doc.startswith(f"{cls.__name__}("):  # skip dataclass's generated doc
        schema["description"] = doc.splitlines()[0]
    return schema


def _schema(hint: Any, where: str) -> dict[str, Any]:
    """JSON schema of one type hint; ``where`` names the field in errors."""
    if hint is float:
        return dict(_NUMBER)
    if hint is bool:
        return {"type": "boolean"}
    if hint is int:
        return {"type": "integer"}
    if hint is str:
        return {"type": "string"}
    if hint is Any:
        return {}
    if isinstance(hint, type) and issubclass(hint, Message):
        return _object_schema(hint)
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return {"enum": [m.value for m in hint]}
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        options = [a for a in args if a is not type(None)]
        inner = [_schema(a, where) for a in options]
        if type(None) in args:
            if len(inner) == 1 and inner[0].get("type") == ["number", "null"]:
                return inner[0]  # float | None: floats admit null already
            inner.append({"type": "null"})
        return inner[0] if len(inner) == 1 else {"anyOf": inner}
    if origin is typing.Literal:
        return {"enum": list(args)}
    if origin is list:
        return {"type": "array", "items": _schema(args[0], where) if args else {}}
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": "array", "items": _schema(args[0], where)}
        if args and len(set(args)) == 1:
            return {
                "type": "array",
                "items": _schema(args[0], where),
                "minItems": len(args),
                "maxItems": len(args),
            }
        return {
            "type": "array",
            "items": [_schema(a, where) for a in args],
            "additionalItems": False,
            "minItems": len(args),
        }
    if origin is dict:
        if args and args[0] is not str:
            raise SchemaError(f"{where}: dict keys must be str in JSON, got {args[0]!r}")
        return {"type": "object", "additionalProperties": _schema(args[1], where) if args else {}}
    raise SchemaError(f"{where}: type hint {hint!r} has no JSON schema mapping")


def schema_document(exact: dict[str, Any], title: str) -> dict[str, Any]:
    """The schema written to a channel: viewer form at the root, exact form behind ``$ref``."""
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": title,
        "$comment": (
            "Validators: the root $ref is the exact schema (draft-07 ignores its siblings). "
            "Viewers (Foxglove): the root type/properties, the same fields without nulls."
        ),
        "$ref": "#/definitions/exact",
        **viewer_schema(exact),
        "definitions": {"exact": exact},
    }


_VIEWER_KEYS = ("type", "properties", "items", "oneOf", "description", "title")
_EMPTY_OBJECT = {"type": "object", "properties": {}}


def _json_type(values: list[Any]) -> str:
    if all(isinstance(v, bool) for v in values):
        return "boolean"
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return "integer"
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return "number"
    return "string"


def viewer_schema(schema: dict[str, Any]) -> dict[str, Any]:
    """Project a schema onto the subset Foxglove's JSON-schema reader understands.

    One type string per field (nullable -> the non-null type, unions -> their first
    non-null alternative, enums -> the type of their values), numeric ``oneOf``
    enums kept, every object with ``properties`` and every array with typed
    ``items`` (tuples -> their first item type; arrays of arrays and free-form
    values become empty objects: the data is still there, only undescribed).
    """
    if isinstance(schema.get("oneOf"), list) and all(
        isinstance(alt.get("const"), int | float) for alt in schema["oneOf"]
    ):
        return {k: schema[k] for k in ("oneOf", "description", "title") if k in schema}
    for key in ("anyOf", "oneOf"):
        if isinstance(schema.get(key), list):
            options = [alt for alt in schema[key] if alt.get("type") != "null"]
            out = viewer_schema(options[0]) if options else dict(_EMPTY_OBJECT)
            for k in ("description", "title"):
                if k in schema:
                    out[k] = schema[k]
            return out
    out = {k: schema[k] for k in ("description", "title") if k in schema}
    kind = schema.get("type")
    if isinstance(kind, list):
        kind = next((k for k in kind if k != "null"), None)
    if kind is None and "enum" in schema:
        kind = _json_type(list(schema["enum"]))
    if kind == "object":
        props = schema.get("properties", {})
        out.update(type="object", properties={k: viewer_schema(v) for k, v in props.items()})
    elif kind == "array":
        items = schema.get("items")
        if isinstance(items, list):
            items = items[0] if items else None
        item = viewer_schema(items) if isinstance(items, dict) else dict(_EMPTY_OBJECT)
        if item.get("type") == "array" or "type" not in item:
            item = {**_EMPTY_OBJECT, **{k: item[k] for k in ("description",) if k in item}}
        out.update(type="array", items=item)
    elif kind in ("boolean", "string", "number", "integer"):
        out["type"] = kind
    else:
        out.update(_EMPTY_OBJECT)
    return out


def viewer_problems(schema: dict[str, Any], where: str = "") -> list[str]:
    """Why Foxglove's JSON-schema reader would refuse ``schema`` (empty: it reads it).

    Mirrors that reader's rules: the root (and every nested object) has
    ``"type": "object"`` and ``properties``; a field is a numeric ``oneOf`` enum
    or has one of the types boolean, string, number, integer, object, array;
    array items have one of those types except array.
    """
    if schema.get("type") != "object" or not isinstance(schema.get("properties"), dict):
        return [f"{where or 'root'}: not an object with properties"]
    problems: list[str] = []
    for name, field_schema in schema["properties"].items():
        path = f"{where}.{name}" if where else name
        if isinstance(field_schema.get("oneOf"), list):
            if not all(isinstance(a.get("const"), int | float) for a in field_schema["oneOf"]):
                problems.append(f"{path}: oneOf alternatives must be numeric consts")
            continue
        kind = field_schema.get("type")
        if kind == "object":
            problems += viewer_problems(field_schema, path)
        elif kind == "array":
            items = field_schema.get("items")
            item_kind = items.get("type") if isinstance(items, dict) else None
            if item_kind == "object":
                problems += viewer_problems(items, path + "[]")
            elif item_kind not in ("boolean", "string", "number", "integer"):
                problems.append(f"{path}: array items of type {item_kind!r}")
        elif kind not in ("boolean", "string", "number", "integer"):
            problems.append(f"{path}: type {kind!r}")
    return problems


def _from_json(hint: Any, value: Any) -> Any:
    """Inverse of the JSON encoding for a type hint (null floats come back as NaN)."""
    if value is None:
        return math.nan if hint is float else None
    if isinstance(hint, type) and issubclass(hint, Message):
        hints = _hints(hint)
        kwargs = {
            f.name: _from_json(hints[f.name], value[f.name])
            for f in _fields(hint)
            if f.name in value
        }
        try:
            return hint(**kwargs)
        except TypeError as exc:
            raise SchemaError(
                f"cannot rebuild {hint.__qualname__} from {value!r:.80}: {exc}"
            ) from exc
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return hint(value)
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        options = [a for a in args if a is not type(None)]
        return _from_json(options[0], value) if len(options) == 1 else value
    if origin is list and args:
        return [_from_json(args[0], v) for v in value]
    if origin is tuple and args:
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_json(args[0], v) for v in value)
        return tuple(_from_json(a, v) for a, v in zip(args, value, strict=False))
    if origin is dict and len(args) == 2:
        return {k: _from_json(args[1], v) for k, v in value.items()}
    if hint is float:
        return float(value)
    return value
