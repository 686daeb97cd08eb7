"""Foxglove's well-known JSON schemas, as Message dataclasses, and scene helpers.

Field names follow https://docs.foxglove.dev/docs/sdk/schemas exactly
(``foxglove.Log``, ``foxglove.FrameTransform``, ``foxglove.SceneUpdate``), so
Foxglove recognises the channels by schema name and shows `/events` in its Log
panel and `/tf` + `/scene` in its 3D panel. Foxglove quaternions are (x, y, z, w);
ours are (w, x, y, z) — the helpers take ours.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

from runlog.message import Message

WORLD_FRAME = "world"


class LogLevel(enum.IntEnum):
    """foxglove.LogLevel."""

    UNKNOWN = 0
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


_LEVEL_SCHEMA = {"oneOf": [{"title": m.name, "const": m.value} for m in LogLevel]}
_TIME_SCHEMA_NSEC = {"type": "integer", "minimum": 0, "maximum": 999_999_999}


@dataclass
class Time(Message):
    """A timestamp (foxglove time: sec, nsec)."""

    sec: int
    nsec: int = field(default=0, metadata={"schema": _TIME_SCHEMA_NSEC})

    @classmethod
    def from_ns(cls, ns: int) -> Time:
        return cls(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


@dataclass
class Duration(Message):
    """A duration (foxglove duration: sec, nsec)."""

    sec: int = 0
    nsec: int = field(default=0, metadata={"schema": _TIME_SCHEMA_NSEC})


@dataclass
class Vector3(Message):
    SCHEMA_NAME: ClassVar[str] = "foxglove.Vector3"
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@dataclass
class Point3(Message):
    SCHEMA_NAME: ClassVar[str] = "foxglove.Point3"
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@dataclass
class Quaternion(Message):
    SCHEMA_NAME: ClassVar[str] = "foxglove.Quaternion"
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    w: float = 1.0

    @classmethod
    def from_wxyz(cls, q: Sequence[float]) -> Quaternion:
        return cls(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0]))


@dataclass
class Pose(Message):
    SCHEMA_NAME: ClassVar[str] = "foxglove.Pose"
    position: Vector3 = field(default_factory=Vector3)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class Color(Message):
    SCHEMA_NAME: ClassVar[str] = "foxglove.Color"
    r: float = 1.0
    g: float = 1.0
    b: float = 1.0
    a: float = 1.0


@dataclass
class KeyValuePair(Message):
    SCHEMA_NAME: ClassVar[str] = "foxglove.KeyValuePair"
    key: str = ""
    value: str = ""


@dataclass
class Log(Message):
    """A log message (foxglove.Log), the schema of every `/events` channel."""

    SCHEMA_NAME: ClassVar[str] = "foxglove.Log"
    timestamp: Time
    level: int = field(metadata={"schema": _LEVEL_SCHEMA})
    message: str
    name: str
    file: str
    line: int = field(metadata={"schema": {"type": "integer", "minimum": 0}})


@dataclass
class FrameTransform(Message):
    """A transform between two reference frames (foxglove.FrameTransform)."""

    SCHEMA_NAME: ClassVar[str] = "foxglove.FrameTransform"
    timestamp: Time
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3
    rotation: Quaternion


@dataclass
class ArrowPrimitive(Message):
    SCHEMA_NAME: ClassVar[str] = "foxglove.ArrowPrimitive"
    pose: Pose = field(default_factory=Pose)
    shaft_length: float = 1.0
    shaft_diameter: float = 0.05
    head_length: float = 0.2
    head_diameter: float = 0.1
    color: Color = field(default_factory=Color)


@dataclass
class CubePrimitive(Message):
    SCHEMA_NAME: ClassVar[str] = "foxglove.CubePrimitive"
    pose: Pose = field(default_factory=Pose)
    size: Vector3 = field(default_factory=lambda: Vector3(1.0, 1.0, 1.0))
    color: Color = field(default_factory=Color)


@dataclass
class SpherePrimitive(Message):
    SCHEMA_NAME: ClassVar[str] = "foxglove.SpherePrimitive"
    pose: Pose = field(default_factory=Pose)
    size: Vector3 = field(default_factory=lambda: Vector3(1.0, 1.0, 1.0))
    color: Color = field(default_factory=Color)


@dataclass
class CylinderPrimitive(Message):
    """A cylinder along the pose's z axis (foxglove.CylinderPrimitive)."""

    SCHEMA_NAME: ClassVar[str] = "foxglove.CylinderPrimitive"
    pose: Pose = field(default_factory=Pose)
    size: Vector3 = field(default_factory=lambda: Vector3(1.0, 1.0, 1.0))
    bottom_scale: float = 1.0
    top_scale: float = 1.0
    color: Color = field(default_factory=Color)


@dataclass
class LinePrimitive(Message):
    SCHEMA_NAME: ClassVar[str] = "foxglove.LinePrimitive"
    type: int = field(
        default=0,
        metadata={
            "schema": {
                "oneOf": [
                    {"title": "LINE_STRIP", "const": 0},
                    {"title": "LINE_LOOP", "const": 1},
                    {"title": "LINE_LIST", "const": 2},
                ]
            }
        },
    )
    pose: Pose = field(default_factory=Pose)
    thickness: float = 0.01
    scale_invariant: bool = False
    points: list[Point3] = field(default_factory=list)
    color: Color = field(default_factory=Color)
    colors: list[Color] = field(default_factory=list)
    indices: list[int] = field(default_factory=list)


@dataclass
class TextPrimitive(Message):
    SCHEMA_NAME: ClassVar[str] = "foxglove.TextPrimitive"
    pose: Pose = field(default_factory=Pose)
    billboard: bool = True
    font_size: float = 12.0
    scale_invariant: bool = True
    color: Color = field(default_factory=Color)
    text: str = ""


_UNUSED_ARRAY = {
    "type": "array",
    "items": {"type": "object", "properties": {}},
    "description": "not used by runlog (always empty)",
}


@dataclass
class SceneEntity(Message):
    SCHEMA_NAME: ClassVar[str] = "foxglove.SceneEntity"
    timestamp: Time
    frame_id: str
    id: str
    lifetime: Duration = field(default_factory=Duration)
    frame_locked: bool = False
    metadata: list[KeyValuePair] = field(default_factory=list)
    arrows: list[ArrowPrimitive] = field(default_factory=list)
    cubes: list[CubePrimitive] = field(default_factory=list)
    spheres: list[SpherePrimitive] = field(default_factory=list)
    cylinders: list[CylinderPrimitive] = field(default_factory=list)
    lines: list[LinePrimitive] = field(default_factory=list)
    triangles: list = field(default_factory=list, metadata={"schema": _UNUSED_ARRAY})
    texts: list[TextPrimitive] = field(default_factory=list)
    models: list = field(default_factory=list, metadata={"schema": _UNUSED_ARRAY})


@dataclass
class SceneEntityDeletion(Message):
    SCHEMA_NAME: ClassVar[str] = "foxglove.SceneEntityDeletion"
    timestamp: Time
    type: int = field(
        default=0,
        metadata={
            "schema": {
                "oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}]
            }
        },
    )
    id: str = ""


@dataclass
class SceneUpdate(Message):
    """An update to the entities displayed in a 3D scene (foxglove.SceneUpdate)."""

    SCHEMA_NAME: ClassVar[str] = "foxglove.SceneUpdate"
    deletions: list[SceneEntityDeletion] = field(default_factory=list)
    entities: list[SceneEntity] = field(default_factory=list)


def _vec(p: Sequence[float]) -> Vector3:
    return Vector3(float(p[0]), float(p[1]), float(p[2]))


def frame_transform(
    log_time_ns: int,
    child_frame_id: str,
    p: Sequence[float],
    q_wxyz: Sequence[float],
    parent_frame_id: str = WORLD_FRAME,
) -> FrameTransform:
    """`/tf` message: pose of ``child_frame_id`` in ``parent_frame_id`` (our frame I)."""
    return FrameTransform(
        timestamp=Time.from_ns(log_time_ns),
        parent_frame_id=parent_frame_id,
        child_frame_id=child_frame_id,
        translation=_vec(p),
        rotation=Quaternion.from_wxyz(q_wxyz),
    )


def quaternion_z_to(n: Sequence[float]) -> Quaternion:
    """Shortest rotation taking e_z to the unit vector n (cylinders lie along z)."""
    nx, ny, nz = (float(v) for v in n)
    norm = math.sqrt(nx * nx + ny * ny + nz * nz)
    if not norm > 0.0:
        return Quaternion()
    nx, ny, nz = nx / norm, ny / norm, nz / norm
    # q = (1 + e_z.n, e_z x n) normalised; e_z x n = (-ny, nx, 0). Near n = -e_z,
    # 1 + nz = (nx^2 + ny^2) / (1 - nz) avoids the cancellation.
    r = math.hypot(nx, ny)
    if nz < 0.0 and r < 1e-150:
        # n = -e_z to within rounding: a half turn, about (-ny, nx) if that has a
        # direction. Scaled first: at denormal nx, ny the division below has a bit
        # or two of precision left (|q| came out as sqrt 2).
        if r == 0.0:
            return Quaternion(x=1.0, y=0.0, z=0.0, w=0.0)
        ax, ay = -ny * 2.0**600, nx * 2.0**600
        m = math.hypot(ax, ay)
        return Quaternion(x=ax / m, y=ay / m, z=0.0, w=0.0)
    w = 1.0 + nz if nz >= 0.0 else r * r / (1.0 - nz)
    s = math.hypot(w, nx, ny)  # no underflow for tiny nx, ny
    return Quaternion(x=-ny / s, y=nx / s, z=0.0, w=w / s)


VEHICLE_COLOR = Color(0.2, 0.4, 0.9, 0.9)
POLE_COLOR_ATTACHED = Color(0.95, 0.6, 0.1, 1.0)
POLE_COLOR_FREE = Color(0.9, 0.15, 0.15, 1.0)


def vehicle_pole_scene(
    log_time_ns: int,
    p_vehicle: Sequence[float],
    q_vehicle_wxyz: Sequence[float],
    p_pole: Sequence[float] | None = None,
    n_pole: Sequence[float] | None = None,
    pole_length: float = 1.24,
    *,
    attached: bool = True,
    vehicle_size: tuple[float, float, float] = (0.35, 0.35, 0.08),
    pole_diameter: float = 0.02,
    frame_id: str = WORLD_FRAME,
    vehicle_id: str = "vehicle",
    pole_id: str = "pole",
) -> SceneUpdate:
    """`/scene` message: a box for the vehicle and a cylinder for the pole.

    ``p_pole`` is the pole's centre and ``n_pole`` its axis (pointing from the
    vehicle to the centre), both in frame I; the pole is drawn orange while
    attached, red in free flight.
    """
    stamp = Time.from_ns(log_time_ns)
    entities = [
        SceneEntity(
            timestamp=stamp,
            frame_id=frame_id,
            id=vehicle_id,
            cubes=[
                CubePrimitive(
                    pose=Pose(_vec(p_vehicle), Quaternion.from_wxyz(q_vehicle_wxyz)),
                    size=_vec(vehicle_size),
                    color=VEHICLE_COLOR,
                )
            ],
        )
    ]
    if p_pole is not None and n_pole is not None:
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=frame_id,
                id=pole_id,
                cylinders=[
                    CylinderPrimitive(
                        pose=Pose(_vec(p_pole), quaternion_z_to(n_pole)),
                        size=Vector3(pole_diameter, pole_diameter, float(pole_length)),
                        color=POLE_COLOR_ATTACHED if attached else POLE_COLOR_FREE,
                    )
                ],
            )
        )
    return SceneUpdate(entities=entities)


def write_vehicle_pole(
    logger: Any,
    log_time_ns: int,
    p_vehicle: Sequence[float],
    q_vehicle_wxyz: Sequence[float],
    p_pole: Sequence[float] | None = None,
    n_pole: Sequence[float] | None = None,
    pole_length: float = 1.24,
    *,
    attached: bool = True,
) -> None:
    """Write `/tf` (world -> vehicle, world -> pole) and `/scene` for Foxglove's 3D panel.

    ``logger`` is a :class:`runlog.RunLogger`. Scene updates are ~1.5 kB each:
    30 Hz is plenty for viewing, so decimate the control rate.
    """
    logger.write(
        "/tf", frame_transform(log_time_ns, "vehicle", p_vehicle, q_vehicle_wxyz), log_time_ns
    )
    if p_pole is not None and n_pole is not None:
        q_pole = quaternion_z_to(n_pole)
        pole_tf = FrameTransform(
            timestamp=Time.from_ns(log_time_ns),
            parent_frame_id=WORLD_FRAME,
            child_frame_id="pole",
            translation=_vec(p_pole),
            rotation=q_pole,
        )
        logger.write("/tf", pole_tf, log_time_ns)
    scene = vehicle_pole_scene(
        log_time_ns, p_vehicle, q_vehicle_wxyz, p_pole, n_pole, pole_length, attached=attached
    )
    logger.write("/scene", scene, log_time_ns)
