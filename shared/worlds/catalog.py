"""Where worlds come from: names, files and generated families, and the task suites they offer.

Worlds come from four sources:

* our TOML format (``shared/worlds/E1.toml`` ... ; layout documented in
  ``shared/worlds/README.md``), validated by ``shared.worlds.model.parse_world``;
* Gazebo SDF files (``.world`` / ``.sdf``) through :mod:`shared.worlds.sdf` (geometry only);
* generated clutter worlds ``clutter-N`` (:mod:`shared.worlds.clutter`: seed N, a field of posts
  and boxes with a proven route for the footprint), built on load;
* the authors' reference worlds ``office``, ``warehouse`` and ``open``, read at run time from the
  reference directory (env ``NAVSTACK_REFERENCE_WORLDS``, else ``<repo>/../shared/reference_worlds``;
  that data is GPL and never copied into this repository), with their tasks taken from
  ``tuner_scenarios.json``.

The shipped tuning worlds E1 and E2 also have the suite ``train``. :func:`select_tasks` with
``world=None`` means the tuning worlds E1 + E2; the world family ``clutter`` means one generated
world per seed of its suite (:func:`family_worlds`). The sim, the tuner and ``navstack eval`` all
read worlds through this module, so they agree on what a world name means.
"""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path

import numpy as np

from shared.worlds import clutter
from shared.worlds.model import (
    Box,
    Cylinder,
    DynamicObstacle,
    Solid,
    Task,
    TaskKind,
    World,
    WorldError,
    parse_world,
    world_from_solids,
)
from shared.worlds.sdf import SdfError, parse_sdf

TUNING_WORLDS = ("E1", "E2")  # worlds whose ``train`` suites form the tuning set (E3 is held out)
SHIPPED_WORLDS = ("E1", "E2", "E3")
REFERENCE_WORLDS = ("office", "warehouse", "open")

WORLDS_DIR = Path(__file__).resolve().parent
REPO_ROOT = Path(__file__).resolve().parents[2]


def _load_toml(path: Path) -> World:
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
        raise WorldError(f"{path}: cannot read world file: {error}") from None
    return parse_world(data, str(path))


# ----------------------------------------------------------------------------------------------
# SDF and the authors' reference worlds


def _load_sdf(path: Path, model_path: Sequence[Path] | None = None) -> World:
    try:
        sdf = parse_sdf(path, model_path)
    except SdfError as error:
        raise WorldError(str(error)) from None
    return world_from_solids(sdf.name, sdf.solids, str(path))


def reference_dir() -> Path:
    """The authors' reference data: env ``NAVSTACK_REFERENCE_WORLDS`` or ``<repo>/../shared/reference_worlds``."""
    env = os.environ.get("NAVSTACK_REFERENCE_WORLDS")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "reference_worlds"


def _load_reference_json(path: Path) -> World:
    """A ``reference-world/1`` JSON obstacle list (boxes and cylinders) as a world without tasks."""
    try:
        data = json.loads(path.read_text())
        solids: list[Solid] = []
        for record in data["obstacles"]:
            x, y, z, roll, pitch, yaw = record["pose"]
            pose = {"name": record["name"], "center": (x, y, z), "roll": roll, "pitch": pitch, "yaw": yaw}
            if record["shape"] == "box":
                solids.append(Box(size=tuple(record["size"]), **pose))
            elif record["shape"] == "cylinder":
                solids.append(Cylinder(radius=record["radius"], height=record["length"], **pose))
            else:
                raise WorldError(f"{path}: obstacle {record['name']}: unsupported shape {record['shape']!r}")
        name = str(data["world_name"])
    except (OSError, ValueError, KeyError, TypeError) as error:
        if isinstance(error, WorldError):
            raise
        raise WorldError(f"{path}: not a reference-world/1 JSON file: {error!r}") from None
    return world_from_solids(name, solids, str(path))


# world name -> (geometry file in the reference dir, scenario 'world' value in tuner_scenarios.json)
_REFERENCE_SOURCES = {
    "office": ("indoor_office.world", "indoor_office.world"),
    "warehouse": ("warehouse.world", "warehouse.world"),
    "open": ("go2_sim_default.json", "default.sdf"),  # the raw default.sdf is not in the reference data
}
_REFERENCE_KINDS: dict[str, TaskKind] = {
    "open_square": "loop",
    "open_zigzag": "zigzag",
    "warehouse_loop": "loop",
    "warehouse_cross_aisle": "corridor",
    "office_traverse": "traverse",
    "office_corridor": "corridor",
}
_SMOKE_LENGTH_M = 3.5  # [m] length of the smoke task cut from a reference scenario's first leg
_SMOKE_BUDGET_S = 20.0  # [s]


def _reference_tasks(directory: Path, scenario_world: str) -> list[Task]:
    path = directory / "tuner_scenarios.json"
    try:
        scenarios = json.loads(path.read_text())["scenarios"]
    except (OSError, ValueError, KeyError) as error:
        raise WorldError(f"{path}: cannot read tuner scenarios: {error!r}") from None
    tasks = []
    for sc in scenarios:
        if sc.get("world") != scenario_world:
            continue
        # the tuner intended these obstacles (r 0.2 m, 1 m tall); they stand from t = 0
        extra = [
            DynamicObstacle(
                name=f"{sc['name']}_obstacle_{i}",
                shape="cylinder",
                radius=o["radius"],
                height=o["length"],
                waypoints=[(o["x"], o["y"])],
            )
            for i, o in enumerate(sc.get("spawned_obstacles", []))
        ]
        tasks.append(
            Task(
                name=sc["name"],
                kind=_REFERENCE_KINDS.get(sc["name"], "mixed"),
                start=(*sc["start"], sc.get("heading", 0.0)),
                goals=[tuple(g) for g in sc["goals"]],
                time_budget_s=float(sc.get("timeout", 120.0)),
                weight=float(sc["weight"]),
                dynamic=extra,
            )
        )
    if not tasks:
        raise WorldError(f"{path}: no scenario names world {scenario_world!r}")
    first = tasks[0]
    start, goal = np.asarray(first.start[:2]), np.asarray(first.goals[0])
    leg = goal - start
    length = float(np.linalg.norm(leg))
    end = goal if length <= _SMOKE_LENGTH_M else start + leg * (_SMOKE_LENGTH_M / length)
    smoke = Task(
        name=f"smoke_{first.name}",
        kind="straight",
        description=f"first {_SMOKE_LENGTH_M} m of {first.name}'s first leg, without its extra obstacles",
        start=first.start,
        goals=[(float(end[0]), float(end[1]))],
        time_budget_s=_SMOKE_BUDGET_S,
        weight=0.0,
    )
    return [*tasks, smoke]


def _load_reference(name: str) -> World:
    directory = reference_dir()
    geometry, scenario_world = _REFERENCE_SOURCES[name]
    path = directory / geometry
    if not path.is_file():
        raise WorldError(f"reference world '{name}': {path} not found (set NAVSTACK_REFERENCE_WORLDS)")
    base = _load_reference_json(path) if path.suffix == ".json" else _load_sdf(path, [])
    tasks = _reference_tasks(directory, scenario_world)
    return World(
        name=name,
        description=f"authors' world from {path.name}; tasks from tuner_scenarios.json",
        source=str(path),
        boxes=base.boxes,
        cylinders=base.cylinders,
        tasks=tuple(tasks),
        suites={"tuner": tuple(t.name for t in tasks[:-1]), "smoke": (tasks[-1].name,)},
    )


# ----------------------------------------------------------------------------------------------
# entry points


@lru_cache(maxsize=4)
def _clutter_world(seed: int) -> World:
    try:
        data = clutter.world_data(clutter.generate(seed))
    except clutter.ClutterError as error:
        raise WorldError(str(error)) from None
    return parse_world(data, f"generated: navstack world generate clutter --seed {seed}")


def load_world(ref: str | Path, model_path: Sequence[Path] | None = None) -> World:
    """A world from a name (E1, E2, E3, office, warehouse, open, clutter-N) or a .toml / .world / .sdf / .json path.

    ``model_path`` lists directories searched for SDF ``<include>`` models (default: the Gazebo
    resource path environment variables).
    """
    text = str(ref)
    named = {n.lower(): n for n in SHIPPED_WORLDS + REFERENCE_WORLDS}
    if not isinstance(ref, Path) and text.lower() in named:
        name = named[text.lower()]
        if name in SHIPPED_WORLDS:
            return _load_toml(WORLDS_DIR / f"{name}.toml")
        return _load_reference(name)
    seed = None if isinstance(ref, Path) else clutter.parse_world_name(text)
    if seed is not None:
        return _clutter_world(seed)
    path = Path(ref)
    if not path.is_file():
        names = ", ".join((*SHIPPED_WORLDS, *REFERENCE_WORLDS, f"{clutter.WORLD_PREFIX}N"))
        raise WorldError(f"{text}: no such world file, and not a world name ({names})")
    suffix = path.suffix.lower()
    if suffix == ".toml":
        return _load_toml(path)
    if suffix in (".world", ".sdf"):
        return _load_sdf(path, model_path)
    if suffix == ".json":
        return _load_reference_json(path)
    raise WorldError(f"{path}: unknown world file type {suffix!r} (expected .toml, .world, .sdf or .json)")


def family_worlds(world: str | Path, suite: str) -> list[str] | None:
    """The world names of a world family's suite, or None when ``world`` is one world.

    ``clutter`` is the family of generated clutter worlds, one world (and task) per seed:
    suites ``clutter`` (seeds 0-99, evaluation only; also ``all``), ``clutter-train`` (100-199),
    ``smoke`` (seed 0, the most open field) and ``NAME:K`` (the first K seeds of NAME).
    """
    if isinstance(world, Path) or str(world).lower() != clutter.FAMILY:
        return None
    try:
        return [clutter.world_name(seed) for seed in clutter.suite_seeds(suite)]
    except clutter.ClutterError as error:
        raise WorldError(str(error)) from None


def select_tasks(world: str | Path | None, suite: str) -> list[tuple[World, Task]]:
    """The (world, task) pairs of ``suite``; ``world=None`` means the tuning worlds E1 and E2, a
    family (``clutter``) every task of each of its suite's worlds."""
    members = None if world is None else family_worlds(world, suite)
    if members is not None:
        return [(w, t) for w in map(load_world, members) for t in w.tasks]
    worlds = [load_world(w) for w in TUNING_WORLDS] if world is None else [load_world(world)]
    missing = [w.name for w in worlds if suite not in w.suites]
    if missing:
        known = sorted(set().union(*(w.suites for w in worlds)))
        raise WorldError(f"no suite '{suite}' in world(s) {', '.join(missing)} (suites: {', '.join(known)})")
    return [(w, t) for w in worlds for t in w.suite(suite)]
