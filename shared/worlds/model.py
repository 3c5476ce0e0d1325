"""The world model: static solids, moving obstacles, spawn poses and navigation tasks grouped into suites.

A world is a set of static solids (boxes and cylinders, each with a full roll/pitch/yaw pose,
R = Rz(yaw) Ry(pitch) Rx(roll)), dynamic obstacles that follow waypoints, and named tasks grouped
into suites. Every world has the suites ``all`` (every task, derived) and ``smoke`` (one short
task). The models are pydantic models that forbid unknown keys; ``parse_world`` validates a
mapping in the TOML layout (``shared/worlds/README.md``) and a malformed one raises
:class:`WorldError` naming the source and the element or key. Where worlds come from (names,
files, generated families) is ``shared.worlds.catalog``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import cached_property
from typing import Any, Literal, Self

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

CRUISE_SPEED = 0.6  # [m/s] nominal robot speed used for default time budgets
DEFAULT_BUDGET_FACTOR = 3.0  # default budget = factor * nominal travel time (+ a fixed allowance)
DEFAULT_BUDGET_EXTRA_S = 10.0  # [s] fixed allowance added to the default budget
MAX_DEFAULT_BUDGET_S = 300.0  # [s] cap of the default time budget
CYLINDER_CHORD_M = 0.05  # [m] target chord of the polygon that tessellates a cylinder

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
AABB = tuple[float, float, float, float, float, float]  # [xmin, ymin, zmin, xmax, ymax, zmax] [m]


def _aabb(lo: np.ndarray, hi: np.ndarray) -> AABB:
    return (float(lo[0]), float(lo[1]), float(lo[2]), float(hi[0]), float(hi[1]), float(hi[2]))


class WorldError(ValueError):
    """A world, task or suite that cannot be loaded or does not exist; the message names it."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)


def rotation_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), the SDF / ROS fixed-axis convention."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (monotone chain) of (N, 2) points."""
    pts = sorted({(round(float(x), 9), round(float(y), 9)) for x, y in points})
    if len(pts) < 3:
        return np.array(pts, dtype=float)

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    upper: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1], dtype=float)


class _Solid(_Model):
    """A rigid static solid: a local triangle mesh placed by center and roll/pitch/yaw [m, rad]."""

    name: str = ""
    center: Vec3 = Field(description="geometric center [m]; two values: resting on the ground (z = h/2)")
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0

    @classmethod
    def _height_of(cls, data: dict[str, Any]) -> float:
        """Vertical extent from raw input, for a two-value center (KeyError etc. if malformed)."""
        raise NotImplementedError

    @model_validator(mode="before")
    @classmethod
    def _ground_center(cls, data: Any) -> Any:
        if isinstance(data, dict) and isinstance(data.get("center"), list | tuple) and len(data["center"]) == 2:
            try:
                height = float(cls._height_of(data))
            except (KeyError, TypeError, IndexError, ValueError):
                return data  # the field validators report the missing or malformed size
            data = {**data, "center": (*data["center"], height / 2.0)}
        return data

    def rotation(self) -> np.ndarray:
        return rotation_rpy(self.roll, self.pitch, self.yaw)

    def local_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(V, 3) vertices in the solid frame and (T, 3) outward-wound triangle indices."""
        raise NotImplementedError

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """World-frame triangle mesh: (V, 3) vertices [m] and (T, 3) int indices."""
        vertices, triangles = self.local_mesh()
        return vertices @ self.rotation().T + np.asarray(self.center), triangles

    @cached_property
    def footprint(self) -> np.ndarray:
        """Counter-clockwise convex polygon (K, 2) of the solid projected onto the ground [m]."""
        return _convex_hull_2d(self.mesh()[0][:, :2])

    def aabb(self) -> AABB:
        """World axis-aligned bounds [xmin, ymin, zmin, xmax, ymax, zmax] of the exact shape [m]."""
        raise NotImplementedError


class Box(_Solid):
    """A box with full extents ``size`` along its local axes."""

    kind: Literal["box"] = "box"
    size: tuple[float, float, float] = Field(description="full extents [sx, sy, sz] [m]")

    @model_validator(mode="after")
    def _positive(self) -> Self:
        if min(self.size) <= 0 or not all(math.isfinite(v) for v in self.size):
            raise ValueError(f"box size must be positive and finite, got {list(self.size)}")
        return self

    @classmethod
    def _height_of(cls, data: dict[str, Any]) -> float:
        return float(data["size"][2])

    def local_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        half = np.asarray(self.size) / 2.0
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        # vertex index = 4*ix + 2*iy + iz; two triangles per face, wound outward
        faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        triangles = np.array([t for a, b, c, d in faces for t in ((a, b, c), (a, c, d))], dtype=np.int64)
        return signs * half, triangles

    def aabb(self) -> AABB:
        extent = np.abs(self.rotation()) @ (np.asarray(self.size) / 2.0)
        lo, hi = np.asarray(self.center) - extent, np.asarray(self.center) + extent
        return _aabb(lo, hi)


class Cylinder(_Solid):
    """A cylinder with its axis along local z (upright unless rolled or pitched)."""

    kind: Literal["cylinder"] = "cylinder"
    radius: float = Field(gt=0.0, description="[m]")
    height: float = Field(gt=0.0, description="length along the axis [m]")

    @classmethod
    def _height_of(cls, data: dict[str, Any]) -> float:
        return float(data["height"])

    def segments(self) -> int:
        """Polygon sides of the tessellation: chords of about ``CYLINDER_CHORD_M``, 16..128."""
        return int(np.clip(math.ceil(2.0 * math.pi * self.radius / CYLINDER_CHORD_M), 16, 128))

    def local_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.segments()
        # vertex radius splitting the polygon error evenly inside and outside the true circle
        rv = self.radius * 2.0 / (1.0 + math.cos(math.pi / n))
        angles = 2.0 * math.pi * np.arange(n) / n
        ring = np.stack([rv * np.cos(angles), rv * np.sin(angles)], axis=1)
        half = self.height / 2.0
        vertices = np.vstack(
            [np.c_[ring, np.full(n, -half)], np.c_[ring, np.full(n, half)], [[0, 0, -half], [0, 0, half]]]
        )
        i = np.arange(n)
        j = (i + 1) % n
        bottom, top = 2 * n, 2 * n + 1
        tris = np.concatenate(
            [
                np.stack([i, j, n + j], axis=1),
                np.stack([i, n + j, n + i], axis=1),
                np.stack([np.full(n, bottom), j, i], axis=1),
                np.stack([np.full(n, top), n + i, n + j], axis=1),
            ]
        )
        return vertices, tris.astype(np.int64)

    def aabb(self) -> AABB:
        axis = self.rotation()[:, 2]
        extent = np.abs(axis) * self.height / 2.0 + self.radius * np.sqrt(np.clip(1.0 - axis**2, 0.0, 1.0))
        lo, hi = np.asarray(self.center) - extent, np.asarray(self.center) + extent
        return _aabb(lo, hi)


Solid = Box | Cylinder


class Wall(_Model):
    """A straight wall from ``from`` to ``to`` (file format only; becomes a :class:`Box`)."""

    name: str = ""
    start: Vec2 = Field(alias="from", description="segment start [m]")
    end: Vec2 = Field(alias="to", description="segment end [m]; the box spans the segment exactly")
    thickness: float = Field(0.15, gt=0.0, description="[m]")
    height: float = Field(2.5, gt=0.0, description="[m]")

    def to_box(self) -> Box:
        dx, dy = self.end[0] - self.start[0], self.end[1] - self.start[1]
        length = math.hypot(dx, dy)
        if length <= 0.0:
            raise ValueError("wall 'from' and 'to' coincide")
        mid = ((self.start[0] + self.end[0]) / 2.0, (self.start[1] + self.end[1]) / 2.0, self.height / 2.0)
        return Box(name=self.name, center=mid, size=(length, self.thickness, self.height), yaw=math.atan2(dy, dx))


class DynamicObstacle(_Model):
    """An upright cylinder or box that appears at ``t_appear`` and moves along its waypoints.

    Before ``t_appear`` it does not exist. It then travels the waypoint polyline at ``speed``:
    ``repeat = "stop"`` halts at the last waypoint, ``"loop"`` returns to the first, ``"bounce"``
    walks the polyline back and forth. One waypoint or speed 0 is an obstacle that pops up.
    """

    name: str = ""
    shape: Literal["cylinder", "box"]
    radius: float | None = Field(None, gt=0.0, description="cylinder radius [m]")
    size: Vec2 | None = Field(None, description="box footprint [sx, sy] [m]")
    yaw: float = Field(0.0, description="box yaw [rad]")
    height: float = Field(1.7, gt=0.0, description="[m]")
    waypoints: list[Vec2] = Field(min_length=1, description="[m]")
    speed: float = Field(0.0, ge=0.0, description="[m/s]")
    t_appear: float = Field(0.0, ge=0.0, description="sim time at which it appears [s]")
    repeat: Literal["stop", "loop", "bounce"] = "stop"

    @model_validator(mode="after")
    def _shape_fields(self) -> Self:
        if self.shape == "cylinder" and (self.radius is None or self.size is not None):
            raise ValueError("a cylinder obstacle needs 'radius' and no 'size'")
        if self.shape == "box" and (self.size is None or self.radius is not None or min(self.size) <= 0):
            raise ValueError("a box obstacle needs a positive 'size' = [sx, sy] and no 'radius'")
        return self

    @property
    def is_static(self) -> bool:
        """True when it never moves once it has appeared."""
        return self.speed == 0.0 or len(self.waypoints) == 1

    def position(self, t: float) -> Vec2 | None:
        """Ground position at sim time ``t`` [s], or None before it appears."""
        if t < self.t_appear:
            return None
        pts = np.asarray(self.waypoints, dtype=float)
        if self.repeat == "loop":
            pts = np.vstack([pts, pts[:1]])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        total = float(seg.sum())
        if self.is_static or total == 0.0:
            return (float(pts[0, 0]), float(pts[0, 1]))
        s = self.speed * (t - self.t_appear)
        if self.repeat == "stop":
            s = min(s, total)
        elif self.repeat == "loop":
            s = s % total
        else:
            s = s % (2.0 * total)
            s = 2.0 * total - s if s > total else s
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        k = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1))
        frac = 0.0 if seg[k] == 0.0 else (s - cum[k]) / seg[k]
        p = pts[k] + frac * (pts[k + 1] - pts[k])
        return (float(p[0]), float(p[1]))

    def solid_at(self, position: Vec2) -> Solid:
        """The obstacle as a static solid standing at ``position``."""
        center = (position[0], position[1], self.height / 2.0)
        if self.shape == "cylinder":
            assert self.radius is not None
            return Cylinder(name=self.name, center=center, radius=self.radius, height=self.height)
        assert self.size is not None
        return Box(name=self.name, center=center, size=(*self.size, self.height), yaw=self.yaw)


class Spawn(_Model):
    name: str
    pose: Vec3 = Field(description="x [m], y [m], yaw [rad]")


TaskKind = Literal[
    "straight",
    "zigzag",
    "tight_turn",
    "around_obstacle",
    "exploration",
    "dynamic",
    "loop",
    "corridor",
    "traverse",
    "mixed",
    "adhoc",
    "clutter",
]


def polyline_length(points: Sequence[Sequence[float]]) -> float:
    """Total length of the polyline through ``points`` [m]."""
    pts = np.asarray(points, dtype=float)[:, :2]
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0


def default_time_budget(d0: float) -> float:
    """Generous budget for a task of nominal length ``d0`` [m]: 3x the cruise time + 10 s, <= 300 s."""
    return min(MAX_DEFAULT_BUDGET_S, DEFAULT_BUDGET_FACTOR * d0 / CRUISE_SPEED + DEFAULT_BUDGET_EXTRA_S)


class Task(_Model):
    """A navigation task: start pose, goals visited in order, budget and tuner weight."""

    name: str = Field(min_length=1)
    kind: TaskKind
    description: str = ""
    start: Vec3 = Field(description="x [m], y [m], yaw [rad]")
    goals: list[Vec2] = Field(min_length=1, description="visited in order [m]")
    tolerance_m: float = Field(0.5, gt=0.0, description="a goal is reached within this distance [m]")
    time_budget_s: float = Field(  # None is filled from d0 by _fill_budget
        default=None,
        validate_default=False,
        gt=0.0,
        description="[s]; default from the nominal length",
    )
    weight: float = Field(1.0, ge=0.0, description="scenario weight w_s in the tuner's score (eq. 16)")
    dynamic: list[DynamicObstacle] = Field(default_factory=list, description="obstacles of this task only")
    reference_route_m: float | None = Field(
        None, gt=0.0, description="length of a proven footprint route (generated worlds; T_opt = it / v_max) [m]"
    )

    @model_validator(mode="after")
    def _fill_budget(self) -> Self:
        values = [*self.start, *(c for g in self.goals for c in g)]
        if not all(math.isfinite(v) for v in values):
            raise ValueError("start and goals must be finite")
        if self.time_budget_s is None:
            object.__setattr__(self, "time_budget_s", default_time_budget(self.d0))
        return self

    @property
    def d0(self) -> float:
        """Nominal length: the polyline start -> g1 -> g2 -> ... [m]."""
        return polyline_length([self.start[:2], *self.goals])


class World(_Model):
    """A loaded world; ``suites`` always holds ``all`` and, when there are tasks, ``smoke``."""

    name: str
    description: str = ""
    source: str = Field("", description="file or reference the world was loaded from")
    bounds: tuple[float, float, float, float] | None = Field(
        None, description="[xmin, ymin, xmax, ymax] of the navigable area [m]; default: from content"
    )
    boxes: tuple[Box, ...] = ()
    cylinders: tuple[Cylinder, ...] = ()
    dynamic: tuple[DynamicObstacle, ...] = ()
    spawns: tuple[Spawn, ...] = ()
    tasks: tuple[Task, ...] = ()
    suites: dict[str, tuple[str, ...]] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check(self) -> Self:
        names = [t.name for t in self.tasks]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"duplicate task name(s): {', '.join(duplicates)}")
        if "all" in self.suites and tuple(self.suites["all"]) != tuple(names):
            raise ValueError("suite 'all' is reserved: it always holds every task")
        for suite, members in self.suites.items():
            unknown = [m for m in members if m not in names]
            if unknown:
                raise ValueError(f"suite '{suite}' names unknown task(s): {', '.join(unknown)}")
        suites = {"all": tuple(names), **{k: tuple(v) for k, v in self.suites.items() if k != "all"}}
        if self.tasks and "smoke" not in suites:
            shortest = min(self.tasks, key=lambda t: t.time_budget_s)
            suites["smoke"] = (shortest.name,)
        if self.tasks and len(suites["smoke"]) != 1:
            raise ValueError(f"suite 'smoke' must hold exactly one task, has {len(suites['smoke'])}")
        object.__setattr__(self, "suites", suites)
        if self.bounds is None:
            object.__setattr__(self, "bounds", self._content_bounds())
        return self

    def _content_bounds(self, margin: float = 1.0) -> tuple[float, float, float, float]:
        xy = [np.asarray(s.footprint) for s in self.solids()]
        xy += [np.asarray([t.start[:2], *t.goals]) for t in self.tasks]
        xy += [np.asarray(d.waypoints) for d in self.dynamic]
        if not xy:
            return (-10.0, -10.0, 10.0, 10.0)
        pts = np.vstack(xy)
        lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
        return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))

    def solids(self) -> tuple[Solid, ...]:
        """Every static solid (boxes, then cylinders)."""
        return (*self.boxes, *self.cylinders)

    def bbox(self) -> AABB | None:
        """[xmin, ymin, zmin, xmax, ymax, zmax] over all static solids, None for an empty world."""
        if not self.solids():
            return None
        a = np.array([s.aabb() for s in self.solids()])
        return _aabb(a[:, :3].min(axis=0), a[:, 3:].max(axis=0))

    def task(self, name: str) -> Task:
        for t in self.tasks:
            if t.name == name:
                return t
        raise WorldError(f"world {self.name}: no task '{name}' (tasks: {', '.join(t.name for t in self.tasks)})")

    def suite(self, name: str) -> list[Task]:
        """The tasks of suite ``name``, in suite order; a task's own name is the suite of that task
        alone (to rerun, record or draw one episode of a suite)."""
        if name in self.suites:
            return [self.task(n) for n in self.suites[name]]
        if name in (t.name for t in self.tasks):
            return [self.task(name)]
        raise WorldError(
            f"world {self.name}: no suite '{name}' (suites: {', '.join(sorted(self.suites))}; or a task's name)"
        )

    def adhoc_task(
        self,
        start: Sequence[float],
        goals: Sequence[Sequence[float]],
        *,
        tolerance_m: float = 0.5,
        time_budget_s: float | None = None,
        name: str = "adhoc",
    ) -> Task:
        """A task built from command-line values: start (x, y[, yaw]) and goals [(x, y), ...]."""
        if len(start) not in (2, 3) or not goals or any(len(g) != 2 for g in goals):
            raise WorldError("ad-hoc task: start must be x,y[,yaw] and each goal x,y")
        data: dict[str, Any] = {
            "name": name,
            "kind": "adhoc",
            "start": (*start, 0.0) if len(start) == 2 else tuple(start),
            "goals": [tuple(g) for g in goals],
            "tolerance_m": tolerance_m,
        }
        if time_budget_s is not None:
            data["time_budget_s"] = time_budget_s
        xmin, ymin, xmax, ymax = self.bounds or self._content_bounds()
        for what, (x, y) in [("start", start[:2]), *((f"goal {g[0]},{g[1]}", g) for g in goals)]:
            if not (xmin <= x <= xmax and ymin <= y <= ymax):
                raise WorldError(
                    f"ad-hoc task: {what} is outside world {self.name} (x {xmin:g}..{xmax:g}, y {ymin:g}..{ymax:g})"
                )
        try:
            return Task.model_validate(data)
        except ValidationError as error:
            raise WorldError(f"ad-hoc task: {_describe(error, data)}") from None


# ----------------------------------------------------------------------------------------------
# the TOML layout, and worlds built from solids


class _Header(_Model):
    name: str = Field(min_length=1)
    description: str = ""
    bounds: tuple[float, float, float, float] | None = None


class _WorldFile(_Model):
    world: _Header
    box: list[Box] = Field(default_factory=list)
    cylinder: list[Cylinder] = Field(default_factory=list)
    wall: list[Wall] = Field(default_factory=list)
    dynamic: list[DynamicObstacle] = Field(default_factory=list)
    spawn: list[Spawn] = Field(default_factory=list)
    task: list[Task] = Field(default_factory=list)
    suites: dict[str, list[str]] = Field(default_factory=dict)


def _describe(error: ValidationError, data: Any) -> str:
    """'task[2] (name=zigzag).goals.0: <message>' from the first validation error."""
    first = error.errors()[0]
    parts: list[str] = []
    node = data
    for item in first["loc"]:
        if isinstance(item, int) and parts:
            parts[-1] += f"[{item}]"
            element = node[item] if isinstance(node, list) and item < len(node) else None
            if isinstance(element, dict) and element.get("name"):
                parts[-1] += f" (name={element['name']})"
            node = element
        else:
            parts.append(str(item))
            node = node.get(item) if isinstance(node, dict) else None
    where = ".".join(parts) or "<top level>"
    message = first["msg"].removeprefix("Value error, ")
    return f"{where}: {message}"


def parse_world(data: dict[str, Any], source: str = "<world>") -> World:
    """Validate a world mapping in the TOML layout; ``WorldError`` names ``source`` and the key."""
    try:
        spec = _WorldFile.model_validate(data)
    except ValidationError as error:
        raise WorldError(f"{source}: {_describe(error, data)}") from None
    try:
        walls = [w.to_box() for w in spec.wall]
    except ValueError as error:
        raise WorldError(f"{source}: wall: {error}") from None
    try:
        return World(
            name=spec.world.name,
            description=spec.world.description,
            source=source,
            bounds=spec.world.bounds,
            boxes=(*spec.box, *walls),
            cylinders=tuple(spec.cylinder),
            dynamic=tuple(spec.dynamic),
            spawns=tuple(spec.spawn),
            tasks=tuple(spec.task),
            suites={k: tuple(v) for k, v in spec.suites.items()},
        )
    except ValidationError as error:
        raise WorldError(f"{source}: {_describe(error, data)}") from None


def world_from_solids(name: str, solids: Sequence[Solid], source: str) -> World:
    """A world without tasks from a flat list of solids (the SDF and JSON importers)."""
    return World(
        name=name,
        source=source,
        boxes=tuple(s for s in solids if isinstance(s, Box)),
        cylinders=tuple(s for s in solids if isinstance(s, Cylinder)),
    )
