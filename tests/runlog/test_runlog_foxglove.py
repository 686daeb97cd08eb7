"""Foxglove well-known schemas: exact field names, scene geometry, written channels."""

from __future__ import annotations

import math

import jsonschema
import numpy as np
from hypothesis import example, given
from hypothesis import strategies as st

import runlog
from runlog import RunLogger, foxglove

# Field lists of https://docs.foxglove.dev/docs/sdk/schemas (Log, FrameTransform,
# SceneUpdate, SceneEntity, CubePrimitive, CylinderPrimitive).
FOXGLOVE_FIELDS = {
    foxglove.Log: ["timestamp", "level", "message", "name", "file", "line"],
    foxglove.FrameTransform: [
        "timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation",
    ],
    foxglove.SceneUpdate: ["deletions", "entities"],
    foxglove.SceneEntity: [
        "timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows",
        "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models",
    ],
    foxglove.CubePrimitive: ["pose", "size", "color"],
    foxglove.CylinderPrimitive: ["pose", "size", "bottom_scale", "top_scale", "color"],
}  # fmt: skip


def test_field_names_match_foxglove() -> None:
    for cls, fields in FOXGLOVE_FIELDS.items():
        assert list(cls.json_schema()["properties"]) == fields, cls.__name__
    tf = foxglove.FrameTransform.json_schema()["properties"]
    assert list(tf["rotation"]["properties"]) == ["x", "y", "z", "w"]
    assert list(tf["timestamp"]["properties"]) == ["sec", "nsec"]


def _rotate(q: foxglove.Quaternion, v: np.ndarray) -> np.ndarray:
    w, u = q.w, np.array([q.x, q.y, q.z])
    return v + 2 * w * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))


unit = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-3)


@given(unit)
@example((5e-324, 5e-324, -1.0))  # denormal tilt of -e_z: |q| was sqrt 2 (found by CI)
@example((1e-200, 0.0, -1.0))
def test_cylinder_axis_points_along_n(n) -> None:
    n = np.asarray(n) / np.linalg.norm(n)
    q = foxglove.quaternion_z_to(n)
    assert math.isclose(q.w**2 + q.x**2 + q.y**2 + q.z**2, 1.0, rel_tol=1e-9)
    assert np.allclose(_rotate(q, np.array([0.0, 0.0, 1.0])), n, atol=1e-9)


def test_time_from_ns_splits_seconds() -> None:
    t = foxglove.Time.from_ns(3_000_000_007)
    assert (t.sec, t.nsec) == (3, 7)


def test_write_vehicle_pole_channels(tmp_path) -> None:
    path = tmp_path / "scene.mcap"
    with RunLogger(path) as log:
        for k in range(5):
            foxglove.write_vehicle_pole(
                log, k * 10_000_000, [0.1 * k, 0, 1], [1, 0, 0, 0], [0.1 * k, 0, 1.62],
                [0, 0, 1], 1.24, attached=k < 3,
            )  # fmt: skip
    reader = runlog.LogReader(path)
    recs = list(reader)
    for r in recs:
        jsonschema.validate(r.data, reader.schemas[r.topic][1])
    tfs = [r.data for r in recs if r.topic == "/tf"]
    assert [t["child_frame_id"] for t in tfs[:2]] == ["vehicle", "pole"]
    scenes = [r.data for r in recs if r.topic == "/scene"]
    assert len(scenes) == 5
    vehicle, pole = scenes[4]["entities"]
    assert vehicle["cubes"][0]["pose"]["position"]["x"] == 0.4
    assert pole["cylinders"][0]["size"]["z"] == 1.24
    assert pole["cylinders"][0]["color"] != scenes[0]["entities"][1]["cylinders"][0]["color"]
