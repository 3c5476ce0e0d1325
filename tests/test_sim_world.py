"""World format, loader and task suites (shared.worlds)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from shared.worlds import (
    Box,
    Cylinder,
    DynamicObstacle,
    WorldError,
    default_time_budget,
    load_world,
    parse_world,
    reference_dir,
    rotation_rpy,
    select_tasks,
)

MINIMAL = """
[world]
name = "mini"

[[box]]
name = "b"
center = [1.0, 2.0]
size = [1.0, 2.0, 0.5]
yaw = 0.3

[[wall]]
from = [0.0, 0.0]
to = [3.0, 4.0]
thickness = 0.2
height = 2.0

[[task]]
name = "go"
kind = "straight"
start = [0.0, -2.0, 0.0]
goals = [[4.0, -2.0], [4.0, 1.0]]
"""


def test_rotation_matches_scipy_extrinsic_xyz() -> None:
    rng = np.random.default_rng(1)
    for roll, pitch, yaw in rng.uniform(-3, 3, (20, 3)):
        expected = Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix()
        assert np.allclose(rotation_rpy(roll, pitch, yaw), expected, atol=1e-12)


def test_minimal_world_parses_with_walls_as_boxes_and_defaults() -> None:
    world = parse_world(tomllib.loads(MINIMAL), "mini.toml")
    assert len(world.boxes) == 2 and world.cylinders == ()
    box = world.boxes[0]
    assert box.center == (1.0, 2.0, 0.25)  # two-value center rests on the ground
    wall = world.boxes[1]
    assert wall.size == pytest.approx((5.0, 0.2, 2.0))
    assert wall.center == pytest.approx((1.5, 2.0, 1.0))
    assert wall.yaw == pytest.approx(math.atan2(4.0, 3.0))
    task = world.task("go")
    assert task.tolerance_m == 0.5 and task.weight == 1.0
    assert task.d0 == pytest.approx(7.0)
    assert task.time_budget_s == pytest.approx(default_time_budget(7.0)) == pytest.approx(45.0)
    assert world.suites["all"] == ("go",) and world.suites["smoke"] == ("go",)


@pytest.mark.parametrize(
    ("edit", "fragment"),
    [
        (lambda d: d["task"][0].update(goalz=[[1, 1]]), "task[0] (name=go).goalz"),
        (lambda d: d["task"][0].update(goals=[]), "task[0] (name=go).goals"),
        (lambda d: d["box"][0].update(size=[1.0, -2.0, 0.5]), "box[0] (name=b)"),
        (lambda d: d["wall"][0].update(to=[0.0, 0.0]), "wall"),
        (lambda d: d.update(suites={"train": ["nope"]}), "unknown task"),
        (lambda d: d.update(suites={"all": []}), "reserved"),
        (lambda d: d["world"].update(colour="red"), "world.colour"),
        (lambda d: d["task"][0].update(kind="flying"), "task[0] (name=go).kind"),
    ],
)
def test_malformed_world_names_file_and_key(edit, fragment) -> None:
    data = tomllib.loads(MINIMAL)
    edit(data)
    with pytest.raises(WorldError) as info:
        parse_world(data, "mini.toml")
    message = str(info.value)
    assert message.startswith("mini.toml: ") and fragment in message and "\n" not in message


def test_bad_toml_file_and_unknown_names(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[world\nname=")
    with pytest.raises(WorldError, match="bad.toml: cannot read"):
        load_world(bad)
    with pytest.raises(WorldError, match="no such world file"):
        load_world("E9")
    with pytest.raises(WorldError, match="unknown world file type"):
        (tmp_path / "w.yaml").write_text("x")
        load_world(tmp_path / "w.yaml")


def test_box_and_cylinder_mesh_bounds_and_volume() -> None:
    box = Box(center=(1.0, -1.0, 0.6), size=(2.0, 1.0, 1.2), roll=0.2, pitch=-0.4, yaw=1.0)
    vertices, tris = box.mesh()
    hull = ConvexHull(vertices)
    assert hull.volume == pytest.approx(2.0 * 1.0 * 1.2)
    assert np.allclose(box.aabb(), [*vertices.min(axis=0), *vertices.max(axis=0)])
    _assert_closed_outward(vertices, tris)
    cyl = Cylinder(center=(0.0, 0.0, 0.5), radius=0.4, height=1.0)
    vertices, tris = cyl.mesh()
    _assert_closed_outward(vertices, tris)
    assert ConvexHull(vertices).volume == pytest.approx(math.pi * 0.4**2 * 1.0, rel=2e-3)
    assert cyl.aabb() == pytest.approx((-0.4, -0.4, 0.0, 0.4, 0.4, 1.0))
    tilted = Cylinder(center=(0.0, 0.0, 1.0), radius=0.2, height=2.0, pitch=math.pi / 2)
    assert tilted.aabb() == pytest.approx((-1.0, -0.2, 0.8, 1.0, 0.2, 1.2))


def _assert_closed_outward(vertices: np.ndarray, tris: np.ndarray) -> None:
    """Every edge is shared by exactly two triangles and normals point away from the centroid."""
    edges: dict[tuple[int, int], int] = {}
    for a, b, c in tris:
        for e in ((a, b), (b, c), (c, a)):
            key = (min(e), max(e))
            edges[key] = edges.get(key, 0) + 1
    assert set(edges.values()) == {2}
    centroid = vertices.mean(axis=0)
    a, b, c = vertices[tris[:, 0]], vertices[tris[:, 1]], vertices[tris[:, 2]]
    normals = np.cross(b - a, c - a)
    assert np.all(np.einsum("ij,ij->i", (a + b + c) / 3 - centroid, normals) > 0)


def test_dynamic_obstacle_positions() -> None:
    walker = DynamicObstacle(
        shape="cylinder", radius=0.3, waypoints=[(0.0, 0.0), (4.0, 0.0), (4.0, 2.0)], speed=2.0, t_appear=1.0
    )
    assert walker.position(0.5) is None
    assert walker.position(1.0) == pytest.approx((0.0, 0.0))
    assert walker.position(2.5) == pytest.approx((3.0, 0.0))
    assert walker.position(3.5) == pytest.approx((4.0, 1.0))
    assert walker.position(9.0) == pytest.approx((4.0, 2.0))  # stops at the end
    bounce = walker.model_copy(update={"repeat": "bounce"})
    assert bounce.position(1.0 + 4.0) == pytest.approx((4.0, 0.0))  # 8 m: 6 out, 2 back
    loop = walker.model_copy(update={"repeat": "loop"})
    closing = 6.0 + math.hypot(4.0, 2.0)
    assert loop.position(1.0 + closing / 2.0) == pytest.approx((0.0, 0.0))
    with pytest.raises(ValueError, match="needs 'radius'"):
        DynamicObstacle(shape="cylinder", waypoints=[(0.0, 0.0)])


def test_shipped_worlds_suites_and_tuning_set() -> None:
    train = select_tasks(None, "train")
    assert {w.name for w, _ in train} == {"E1", "E2"}
    assert len(train) == len(load_world("E1").suite("train")) + len(load_world("E2").suite("train"))
    assert sum(t.weight for _, t in train) == pytest.approx(1.0)
    for name in ("E1", "E2", "E3"):
        world = load_world(name)
        assert set(world.suites["all"]) == {t.name for t in world.tasks}
        (smoke,) = world.suite("smoke")
        assert smoke.time_budget_s < 20.0 + 1e-9 and smoke.d0 / 0.6 < 20.0
        for task in world.tasks:
            assert task.time_budget_s <= 300.0 and task.time_budget_s >= 2.0 * task.d0 / 0.6
        kinds = {t.kind for t in world.tasks}
        assert {"straight", "zigzag", "tight_turn", "around_obstacle", "exploration", "dynamic"} <= kinds
    for _, task in train:
        assert 5.5 <= task.d0 <= 15.0 or task.kind == "exploration"
    with pytest.raises(WorldError, match="no suite 'train'"):
        select_tasks("E3", "train")
    with pytest.raises(WorldError, match="no suite 'bogus'"):
        select_tasks(None, "bogus")
    e2 = load_world("E2")
    assert e2.suite("e2_dynamic") == [e2.task("e2_dynamic")], "a task's name is the suite of that task"


def test_adhoc_task() -> None:
    world = load_world("E1")
    task = world.adhoc_task((1.0, 2.0), [(3.0, 2.0)])
    assert task.start == (1.0, 2.0, 0.0) and task.kind == "adhoc" and task.d0 == pytest.approx(2.0)
    with pytest.raises(WorldError, match="ad-hoc task"):
        world.adhoc_task((1.0,), [(3.0, 2.0)])
    with pytest.raises(WorldError, match="tolerance_m"):
        world.adhoc_task((1.0, 2.0), [(3.0, 2.0)], tolerance_m=-1.0)


needs_reference = pytest.mark.skipif(
    not (reference_dir() / "tuner_scenarios.json").is_file(), reason="authors' reference worlds not available"
)


@needs_reference
def test_reference_worlds_take_their_scenarios() -> None:
    office, warehouse, open_world = load_world("office"), load_world("warehouse"), load_world("open")
    assert office.suites["tuner"] == ("office_traverse", "office_corridor")
    assert warehouse.suites["tuner"] == ("warehouse_loop", "warehouse_cross_aisle")
    assert open_world.suites["tuner"] == ("open_square", "open_zigzag")
    loop = warehouse.task("warehouse_loop")
    assert loop.start == (-10.0, -8.0, 0.0) and loop.weight == 0.25 and loop.time_budget_s == 180.0
    assert len(loop.dynamic) == 4 and all(d.radius == 0.2 and d.height == 1.0 for d in loop.dynamic)
    total = sum(t.weight for w in (office, warehouse, open_world) for t in w.suite("tuner"))
    assert total == pytest.approx(1.0)
    for world in (office, warehouse, open_world):
        (smoke,) = world.suite("smoke")
        assert smoke.time_budget_s <= 20.0
    assert len(office.solids()) == 16 and len(open_world.cylinders) == 2
