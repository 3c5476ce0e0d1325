"""Worlds and their task suites, read by the sim, the tuner and ``navstack eval`` alike.

``model`` holds the world model (solids, dynamic obstacles, spawns, tasks, suites) and
``catalog`` where worlds come from (names, files, generated families); ``sdf`` reads Gazebo
geometry, ``clutter`` generates the clutter family and ``cspace`` is the footprint's
configuration space that proves a generated world passable. The names below are the public API.
"""

from shared.worlds.catalog import (
    REFERENCE_WORLDS,
    SHIPPED_WORLDS,
    TUNING_WORLDS,
    family_worlds,
    load_world,
    reference_dir,
    select_tasks,
)
from shared.worlds.model import (
    Box,
    Cylinder,
    DynamicObstacle,
    Solid,
    Task,
    World,
    WorldError,
    default_time_budget,
    parse_world,
    polyline_length,
    rotation_rpy,
)

__all__ = [
    "REFERENCE_WORLDS",
    "SHIPPED_WORLDS",
    "TUNING_WORLDS",
    "Box",
    "Cylinder",
    "DynamicObstacle",
    "Solid",
    "Task",
    "World",
    "WorldError",
    "default_time_budget",
    "family_worlds",
    "load_world",
    "parse_world",
    "polyline_length",
    "reference_dir",
    "rotation_rpy",
    "select_tasks",
]
