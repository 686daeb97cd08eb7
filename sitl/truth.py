"""Ground-truth messages of the SITL world (``sitl.mcap``), our frame, SI units.

Topics (DESIGN.md): ``/truth/vehicle`` (vehicle 1; ``/truth/vehicle2``, ... for
the others), ``/truth/pole``, ``/truth/contact``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from runlog import Message

if TYPE_CHECKING:
    from sitl.world import PoleTruth, VehicleTruth


@dataclass
class TruthVehicle(Message):
    """A vehicle: position, velocity, attitude (w, x, y, z; FLU body to world), FLU body rates."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.TruthVehicle"
    t: float
    p: list[float]
    v: list[float]
    q: list[float]
    omega: list[float]
    on_ground: bool


@dataclass
class TruthPole(Message):
    """The pole's centre, velocity, axis n (from the support to the centre), rates (24)."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.TruthPole"
    t: float
    p: list[float]
    v: list[float]
    n: list[float]
    omega: list[float]
    attached: bool


@dataclass
class TruthContact(Message):
    """Contact state: attached to vehicle ``carrier`` (0-based, -1 if none), normal force (63)."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.TruthContact"
    t: float
    attached: bool
    F_N: float
    carrier: int
    resting: bool


def _floats(a) -> list[float]:
    return [float(x) for x in a]


def vehicle_message(v: VehicleTruth) -> TruthVehicle:
    return TruthVehicle(
        v.t, _floats(v.p), _floats(v.v), _floats(v.q), _floats(v.omega), v.on_ground
    )


def pole_message(p: PoleTruth) -> TruthPole:
    return TruthPole(p.t, _floats(p.p), _floats(p.v), _floats(p.n), _floats(p.omega), p.attached)


def contact_message(p: PoleTruth) -> TruthContact:
    carrier = -1 if p.carrier is None else p.carrier
    return TruthContact(p.t, p.attached, float(p.F_N), carrier, p.resting)
