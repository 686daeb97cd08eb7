"""Typed log messages: a dataclass that owns its JSON schema and its JSON encoding.

A message type is a ``@dataclass`` subclass of :class:`Message`. Its JSON schema
(draft 2020-12) is derived from the type hints, so the schema written to the MCAP
channel and the data written on it cannot drift apart::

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
field's schema admits ``null``.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import types
import typing
from typing import Any, ClassVar

from runlog.errors import SchemaError

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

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
        """The JSON schema (draft 2020-12) derived from the type hints (cached)."""
        cached = cls.__dict__.get("_runlog_schema")
        if cached is None:
            cached = {"$schema": JSON_SCHEMA_DIALECT, **_object_schema(cls)}
            cached["title"] = cls.schema_name()
            type.__setattr__(cls, "_runlog_schema", cached)
        return cached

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
        return {f.name: getattr(obj, f.name) for f in _fields(type(obj))}
    if isinstance(obj, enum.Enum):
        return obj.value
    tolist = getattr(obj, "tolist", None)  # numpy arrays and numpy scalars
    if tolist is not None:
        return tolist()
    if isinstance(obj, tuple | set | frozenset):
        return list(obj)
    raise TypeError(f"cannot log a value of type {type(obj).__name__}: {obj!r:.60}")


def encode_json(obj: Any) -> bytes:
    """Encode a message (or dict) as compact JSON, non-finite floats as null.

    The fast path lets ``json`` refuse NaN; only then is the object sanitized,
    so the common all-finite message is encoded in one pass.
    """
    try:
        text = json.dumps(obj, allow_nan=False, default=_json_default, separators=(",", ":"))
    except ValueError:
        text = json.dumps(sanitize(obj), allow_nan=False, separators=(",", ":"))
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
            "prefixItems": [_schema(a, where) for a in args],
            "items": False,
            "minItems": len(args),
        }
    if origin is dict:
        if args and args[0] is not str:
            raise SchemaError(f"{where}: dict keys must be str in JSON, got {args[0]!r}")
        return {"type": "object", "additionalProperties": _schema(args[1], where) if args else {}}
    raise SchemaError(f"{where}: type hint {hint!r} has no JSON schema mapping")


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
