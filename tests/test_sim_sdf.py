"""Gazebo SDF importer (shared.worlds.sdf) against the authors' converted JSON and hand-built files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from shared.worlds import WorldError, load_world, reference_dir
from shared.worlds.sdf import SdfError, parse_sdf

REFERENCE = reference_dir()
WORLDS = ["navigation_empty", "indoor_office", "warehouse"]


def _pose_matrix(pose: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", pose[3:]).as_matrix()  # extrinsic x, y, z = Rz Ry Rx
    T[:3, 3] = pose[:3]
    return T


@pytest.mark.skipif(not (REFERENCE / "warehouse.world").is_file(), reason="reference worlds not available")
@pytest.mark.parametrize("name", WORLDS)
def test_reference_world_matches_json(name: str) -> None:
    sdf = parse_sdf(REFERENCE / f"{name}.world", [])
    expected = json.loads((REFERENCE / f"{name}.json").read_text())
    assert len(sdf.solids) == expected["obstacle_count"] == len(expected["obstacles"])
    assert sdf.ground_planes == len(expected["ground_planes"])
    for solid, record in zip(sdf.solids, expected["obstacles"], strict=True):
        assert solid.name == record["name"] and solid.kind == record["shape"]
        got = _pose_matrix([*solid.center, solid.roll, solid.pitch, solid.yaw])
        assert np.allclose(got, _pose_matrix(record["pose"]), atol=1e-3)
        assert np.allclose(solid.size, record["size"], atol=1e-3)  # type: ignore[union-attr]
        assert np.allclose(solid.aabb(), record["aabb"], atol=1e-3)
    world = load_world(REFERENCE / f"{name}.world")
    assert np.allclose(world.bbox(), expected["obstacles_bbox"], atol=1e-3)  # type: ignore[arg-type]


NESTED = """<?xml version="1.0"?>
<sdf version="1.8"><world name="w">
  <model name="ground_plane"><static>true</static><link name="link">
    <collision name="c"><geometry><plane><normal>0 0 1</normal></plane></geometry></collision></link></model>
  <model name="outer">
    <pose>1 2 0 0 0 1.5707963267948966</pose>
    <frame name="f"><pose>0 0 0.5 0 0 0.3</pose></frame>
    <link name="l">
      <pose>0.5 0 0 0 0 0</pose>
      <visual name="v"><geometry><mesh><uri>x.dae</uri></mesh></geometry></visual>
      <collision name="c"><pose>0 0 0.25 0.1 0.2 0.3</pose>
        <geometry><box><size>1 2 0.5</size></box></geometry></collision>
    </link>
    <link name="l2">
      <pose relative_to="f">1 0 0 0 0 0</pose>
      <collision name="cyl">
        <geometry><cylinder><radius>0.2</radius><length>1.0</length></cylinder></geometry></collision>
    </link>
    <model name="inner">
      <pose>0 1 0 0 0 -0.5</pose>
      <link name="k"><collision name="c"><pose>0 0 0.5 0 0 0</pose>
        <geometry><box><size>0.4 0.4 1</size></box></geometry></collision></link>
    </model>
  </model>
  <include><uri>model://crate</uri><name>crate_1</name><pose>3 0 0 0 0 0.7</pose></include>
  <include><uri>model://sun</uri></include>
</world></sdf>
"""

CRATE_SDF = """<?xml version="1.0"?>
<sdf version="1.8"><model name="crate"><static>true</static><pose>9 9 9 0 0 0</pose>
  <link name="body"><collision name="col"><pose>0.1 0 0.3 0 0 0</pose>
    <geometry><box><size>0.6 0.4 0.6</size></box></geometry></collision></link>
</model></sdf>
"""


def _write_models(tmp_path: Path) -> Path:
    models = tmp_path / "models"
    (models / "crate").mkdir(parents=True)
    (models / "crate" / "model.config").write_text(
        "<model><name>crate</name><sdf version='1.8'>crate.sdf</sdf></model>"
    )
    (models / "crate" / "crate.sdf").write_text(CRATE_SDF)
    return models


def test_nested_poses_frames_and_includes(tmp_path: Path) -> None:
    models = _write_models(tmp_path)
    path = tmp_path / "w.world"
    path.write_text(NESTED)
    sdf = parse_sdf(path, [models])
    by_name = {s.name: s for s in sdf.solids}
    assert set(by_name) == {"outer/l/c", "outer/l2/cyl", "outer::inner/k/c", "crate_1/body/col"}
    assert sdf.ground_planes == 1 and sdf.skipped_includes == ("model://sun",)
    model = _pose_matrix([1, 2, 0, 0, 0, math.pi / 2])
    cases = {
        "outer/l/c": model @ _pose_matrix([0.5, 0, 0, 0, 0, 0]) @ _pose_matrix([0, 0, 0.25, 0.1, 0.2, 0.3]),
        "outer/l2/cyl": model @ _pose_matrix([0, 0, 0.5, 0, 0, 0.3]) @ _pose_matrix([1, 0, 0, 0, 0, 0]),
        "outer::inner/k/c": model @ _pose_matrix([0, 1, 0, 0, 0, -0.5]) @ _pose_matrix([0, 0, 0.5, 0, 0, 0]),
        # the include's pose replaces the model's own <pose> (9 9 9)
        "crate_1/body/col": _pose_matrix([3, 0, 0, 0, 0, 0.7]) @ _pose_matrix([0.1, 0, 0.3, 0, 0, 0]),
    }
    for name, expected in cases.items():
        s = by_name[name]
        assert np.allclose(_pose_matrix([*s.center, s.roll, s.pitch, s.yaw]), expected, atol=1e-9), name
    assert by_name["outer/l2/cyl"].radius == 0.2  # type: ignore[union-attr]


def test_unsupported_geometry_and_missing_include(tmp_path: Path) -> None:
    path = tmp_path / "mesh.world"
    path.write_text(
        "<sdf version='1.8'><world name='w'><model name='m'><link name='l'><collision name='c'>"
        "<geometry><mesh><uri>model://x/meshes/a.dae</uri></mesh></geometry></collision></link></model></world></sdf>"
    )
    with pytest.raises(SdfError, match=r"collision m/l/c: unsupported geometry <mesh> \(model://x/meshes/a.dae\)"):
        parse_sdf(path, [])
    with pytest.raises(WorldError, match="unsupported geometry <mesh>"):
        load_world(path)
    path.write_text("<sdf version='1.8'><world name='w'><include><uri>model://crate</uri></include></world></sdf>")
    with pytest.raises(SdfError, match="'model://crate': model not found"):
        parse_sdf(path, [tmp_path])
    path.write_text(
        "<sdf version='1.8'><world name='w'><model name='m'><link name='l'><collision name='c'>"
        "<geometry><box><size>1 2</size></box></geometry></collision></link></model></world></sdf>"
    )
    with pytest.raises(SdfError, match="m/l/c <box><size>: expected 3 numbers"):
        parse_sdf(path, [])
    path.write_text("<sdf><world")
    with pytest.raises(SdfError, match="cannot parse SDF"):
        parse_sdf(path, [])


def test_degrees_and_quaternion_poses(tmp_path: Path) -> None:
    path = tmp_path / "q.sdf"
    q = Rotation.from_euler("xyz", [0.2, 0.1, 0.9]).as_quat()  # x y z w
    path.write_text(
        "<sdf version='1.9'><world name='w'>"
        "<model name='a'><pose degrees='true'>1 0 0 0 0 90</pose><link name='l'><collision name='c'>"
        "<geometry><box><size>1 1 1</size></box></geometry></collision></link></model>"
        f"<model name='b'><pose rotation_format='quat_xyzw'>0 1 0 {q[0]} {q[1]} {q[2]} {q[3]}</pose>"
        "<link name='l'><collision name='c'><geometry><box><size>1 1 1</size></box></geometry></collision>"
        "</link></model></world></sdf>"
    )
    a, b = parse_sdf(path, []).solids
    assert a.yaw == pytest.approx(math.pi / 2)
    assert (b.roll, b.pitch, b.yaw) == pytest.approx((0.2, 0.1, 0.9))
