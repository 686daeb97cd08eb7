"""Message types used by the runlog tests (like the ones sitl and flightstack define)."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import ClassVar, Literal

from runlog import Message


class Mode(enum.Enum):
    ATTACHED = "attached"
    FREE = "free"


@dataclass
class Vec(Message):
    x: float
    y: float


@dataclass
class TruthPole(Message):
    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.TruthPole"
    t: float
    p: list[float]
    v: list[float]
    n: list[float]
    omega: list[float]
    attached: bool


@dataclass
class Everything(Message):
    """Every supported field type."""

    SCHEMA_NAME: ClassVar[str] = "test.Everything"
    f: float
    i: int
    b: bool
    s: str
    lf: list[float]
    li: list[int]
    t3: tuple[float, float, float]
    tv: tuple[float, ...]
    mixed: tuple[int, str]
    opt: float | None
    opt_vec: Vec | None
    nested: Vec
    vecs: list[Vec]
    lit: Literal["attached", "free"]
    mode: Mode
    d: dict[str, float]
    unit: float = field(default=0.0, metadata={"unit": "m/s", "description": "a speed"})
