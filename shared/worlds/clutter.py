"""Procedural clutter worlds: fields of thin posts and boxes, each with a proven route for the footprint.

After public clutter benchmarks (BARN: the robot starts in front of a dense field and its goal is
10 m ahead, beyond it), a world of seed N is a walled corridor, 13 m by 5 m, with the robot at
(0, 0) facing +x and the goal at (10, 0). Between them, a field 6 m deep fills the corridor's
width: each cell of a 0.15 m lattice holds, with probability ``density``, a post (a cylinder of
radius 0.05 m) or a box filling the cell. Difficulty runs from open fields to the narrowest
gaps the footprint still passes: the density of seed N is spread evenly over
[DENSITY_MIN, DENSITY_MAX] by the golden-ratio sequence, so any first few seeds span the range.

The generator proves that the footprint (the rectangle, at every yaw, not a disc; the default
``[robot]`` body, 0.70 x 0.31 m, so that a world is the same whoever loads it) can drive from
the start to the goal keeping at least ``CLEARANCE_M`` (0.10 m) from every solid on each side
(:mod:`shared.worlds.cspace`, on an exact raster of the posts, boxes and walls); a layout without
such a route is rejected and regenerated with the next attempt of the seed's random stream. The
world carries the proven route's length (the task's ``reference_route_m``): T_opt of the clutter
metric is that length over v_max. It is the length of the lattice route (8-connected at 0.05 m,
so up to 8% longer than an any-angle route through the same gaps).

Named suites: ``clutter`` (seeds 0-99: evaluation only, never tuning) and ``clutter-train``
(seeds 100-199). :func:`clutter_world_data` returns the world in the TOML layout of
``shared/worlds/README.md``, so ``navstack world generate clutter --out F`` writes a file
that loads like any other world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared.footprint import Footprint
from shared.worlds.cspace import Cspace, Lattice, PoseRoute, Solids

FAMILY = "clutter"  # ``--world clutter``: one generated world per seed of the suite
SUITES: dict[str, range] = {"clutter": range(0, 100), "clutter-train": range(100, 200)}
EVALUATION_SUITE = "clutter"  # never tuned on
SUITE_ALIASES = {"all": "clutter", "smoke": "clutter:1"}  # the family's ``all`` is its evaluation suite
WORLD_PREFIX = "clutter-"  # world name of seed N: clutter-N
TASK_NAME = "cross"

CORRIDOR = (-1.5, -2.5, 11.5, 2.5)  # [m] inner faces of the walls: xmin, ymin, xmax, ymax
WALL_THICKNESS_M = 0.15
START = (0.0, 0.0, 0.0)  # [m, m, rad]
GOAL = (10.0, 0.0)  # [m]
FIELD_X = (1.5, 7.5)  # [m] the field spans the corridor's width between these x
LATTICE_M = 0.15  # [m] obstacle lattice
POST_RADIUS_M = 0.05  # [m]
OBSTACLE_HEIGHT_M = 1.0  # [m] posts, boxes and walls: above the robot, seen by the LiDAR
DENSITY_MIN, DENSITY_MAX = 0.005, 0.065  # fraction of lattice cells holding an obstacle (0.075: hardly ever a route)
BOX_FRACTION_MAX = 0.5  # at most this share of the obstacles are boxes (drawn per world)
CLEARANCE_M = 0.10  # [m] proven room on each side of the footprint along the route
PROOF_RES_M = 0.05  # [m] raster of the proof
PROOF_HEADINGS = 18  # yaws over a half turn (10 degrees apart)
MAX_ATTEMPTS = 200
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


class ClutterError(ValueError):
    """A seed whose attempts all lack a route, or an unknown clutter suite."""


@dataclass(frozen=True)
class Layout:
    """The solids of one attempt: post centres (P, 2) and box centres (B, 2) on the lattice [m]."""

    posts: np.ndarray
    boxes: np.ndarray


@dataclass(frozen=True)
class ClutterWorld:
    """A generated world: its seed, density, the attempt that passed, its layout and proven route."""

    seed: int
    density: float
    attempt: int
    layout: Layout
    route: PoseRoute


def seed_density(seed: int) -> float:
    """Obstacle density of ``seed``: the golden-ratio sequence over [DENSITY_MIN, DENSITY_MAX]."""
    return DENSITY_MIN + (DENSITY_MAX - DENSITY_MIN) * ((seed * _GOLDEN) % 1.0)


def lattice_centres() -> np.ndarray:
    """Centres (N, 2) [m] of the field's lattice cells, the rows centred in the corridor."""
    x0, x1 = FIELD_X
    ymin, ymax = CORRIDOR[1], CORRIDOR[3]
    cols = int(round((x1 - x0) / LATTICE_M))
    rows = int(math.floor((ymax - ymin) / LATTICE_M))
    ys = (ymin + ymax) / 2.0 + (np.arange(rows) - (rows - 1) / 2.0) * LATTICE_M
    xs = x0 + (np.arange(cols) + 0.5) * LATTICE_M
    gx, gy = np.meshgrid(xs, ys)
    return np.c_[gx.ravel(), gy.ravel()]


def draw_layout(seed: int, attempt: int, density: float) -> Layout:
    """Attempt ``attempt`` of ``seed``: every lattice cell filled with probability ``density``."""
    rng = np.random.default_rng([seed, attempt])
    cells = lattice_centres()
    box_share = rng.uniform(0.0, BOX_FRACTION_MAX)
    filled = rng.random(len(cells)) < density
    boxed = rng.random(len(cells)) < box_share
    return Layout(posts=cells[filled & ~boxed], boxes=cells[filled & boxed])


def wall_boxes() -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """The four walls as (centre, size) of axis-aligned boxes whose inner faces are CORRIDOR [m]."""
    xmin, ymin, xmax, ymax = CORRIDOR
    t = WALL_THICKNESS_M
    cx, cy = (xmin + xmax) / 2.0, (ymin + ymax) / 2.0
    length, width = xmax - xmin + 2 * t, ymax - ymin
    return [
        ((cx, ymin - t / 2), (length, t)),
        ((cx, ymax + t / 2), (length, t)),
        ((xmin - t / 2, cy), (t, width)),
        ((xmax + t / 2, cy), (t, width)),
    ]


def square_distance(footprint: Footprint, yaw: float, offsets: np.ndarray, half: float) -> np.ndarray:
    """Signed distance (n,) [m] from the rectangle at the origin with ``yaw`` to axis-aligned squares
    of half side ``half`` centred at ``offsets`` (n, 2).

    Two disjoint convex polygons are closest at a vertex of one of them, so the distance is the
    least over both polygons' vertices of the vertex's distance to the other. Overlap shows as a
    vertex inside the other (negative): a square narrower than the rectangle cannot cross it
    without one (checked by :func:`prove_route`).
    """
    v = np.asarray(offsets, dtype=float).reshape(-1, 2)
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float) * half
    square_corners = (v[:, None, :] + signs[None, :, :]).reshape(-1, 2)
    d_square = footprint.distance((0.0, 0.0, yaw), square_corners).reshape(-1, 4).min(axis=1)
    q = np.abs(footprint.corners((0.0, 0.0, yaw))[None, :, :] - v[:, None, :]) - half  # (n, 4, 2)
    outside = np.hypot(np.maximum(q[..., 0], 0.0), np.maximum(q[..., 1], 0.0))
    d_rect = (outside + np.minimum(np.maximum(q[..., 0], q[..., 1]), 0.0)).min(axis=1)
    return np.asarray(np.minimum(d_square, d_rect))


def corridor_distance(footprint: Footprint, poses: np.ndarray) -> np.ndarray:
    """Signed distance (m,) [m] from the rectangle at each pose to the walls: its corners' least
    distance to the corridor's inner faces (exact for a convex body in a convex corridor)."""
    xmin, ymin, xmax, ymax = CORRIDOR
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    hl, hw = footprint.half_length_m, footprint.half_width_m
    # corner offsets: the largest |x| and |y| reach of the rotated rectangle
    rx = np.abs(c) * hl + np.abs(s) * hw
    ry = np.abs(s) * hl + np.abs(c) * hw
    x, y = poses[:, 0], poses[:, 1]
    return np.asarray(np.minimum.reduce([x - rx - xmin, xmax - x - rx, y - ry - ymin, ymax - y - ry]))


def proof_lattice() -> Lattice:
    """The proof's raster over the corridor, aligned so that every obstacle lattice centre is a cell centre."""
    res = PROOF_RES_M
    first = lattice_centres()[0]
    xmin, ymin, xmax, ymax = CORRIDOR
    nx = math.ceil((first[0] - xmin) / res)
    ny = math.ceil((first[1] - ymin) / res)
    ox, oy = first[0] - (nx + 0.5) * res, first[1] - (ny + 0.5) * res
    shape = (math.ceil((ymax - oy) / res), math.ceil((xmax - ox) / res))
    return Lattice((ox, oy), res, shape)


def _raster(lattice: Lattice, centres: np.ndarray) -> np.ndarray:
    at = np.zeros(lattice.shape, dtype=bool)
    if len(centres):
        j = np.rint((centres[:, 0] - lattice.origin[0]) / lattice.res - 0.5).astype(int)
        i = np.rint((centres[:, 1] - lattice.origin[1]) / lattice.res - 0.5).astype(int)
        xs, ys = lattice.centres()
        if not (np.allclose(xs[j], centres[:, 0]) and np.allclose(ys[i], centres[:, 1])):
            raise ClutterError("obstacle centres are off the proof raster")
        at[i, j] = True
    return at


def prove_route(layout: Layout, footprint: Footprint, clearance_m: float = CLEARANCE_M) -> PoseRoute | None:
    """A route from START to GOAL keeping ``clearance_m`` for the footprint, or None (no proof)."""
    half = LATTICE_M / 2.0
    if footprint.width_m <= 2.0 * math.sqrt(2.0) * half:
        raise ClutterError(f"footprint width {footprint.width_m} m: boxes could cross it unseen by the proof")
    lattice = proof_lattice()
    solids = [
        Solids(
            _raster(lattice, layout.posts),
            lambda fp, yaw, v: fp.distance((0.0, 0.0, yaw), v) - POST_RADIUS_M,
            POST_RADIUS_M,
        ),
        Solids(
            _raster(lattice, layout.boxes), lambda fp, yaw, v: square_distance(fp, yaw, v, half), math.sqrt(2.0) * half
        ),
    ]
    space = Cspace(
        lattice,
        solids,
        footprint,
        clearance_m,
        PROOF_HEADINGS,
        inside=lambda poses: corridor_distance(footprint, poses),
    )
    return space.route(START, GOAL) if space.connected(START, GOAL) else None


def generate(
    seed: int, footprint: Footprint | None = None, density: float | None = None, max_attempts: int = MAX_ATTEMPTS
) -> ClutterWorld:
    """The world of ``seed``: the first attempt whose layout has a proven route."""
    if seed < 0:
        raise ClutterError(f"clutter seed must be >= 0, got {seed}")
    body = footprint or Footprint()
    rho = seed_density(seed) if density is None else float(density)
    if not 0.0 <= rho < 1.0:
        raise ClutterError(f"clutter density must be in [0, 1), got {rho}")
    for attempt in range(max_attempts):
        layout = draw_layout(seed, attempt, rho)
        route = prove_route(layout, body)
        if route is not None:
            return ClutterWorld(seed, rho, attempt, layout, route)
    raise ClutterError(f"clutter seed {seed}: no layout of density {rho:.3f} with a route in {max_attempts} attempts")


def is_evaluation_world(name: str) -> bool:
    """True for the world of a seed of the evaluation suite (never to be tuned on)."""
    seed = parse_world_name(name)
    return seed is not None and seed in SUITES[EVALUATION_SUITE]


def world_name(seed: int) -> str:
    return f"{WORLD_PREFIX}{seed}"


def parse_world_name(name: str) -> int | None:
    """The seed of a world name ``clutter-N``; None for any other name."""
    if not name.startswith(WORLD_PREFIX):
        return None
    digits = name[len(WORLD_PREFIX) :]
    return int(digits) if digits.isdigit() else None


def suite_seeds(suite: str) -> list[int]:
    """Seeds of a clutter suite: ``clutter``, ``clutter-train``, or ``NAME:K`` (its first K seeds)."""
    name, sep, count = SUITE_ALIASES.get(suite, suite).partition(":")
    if name not in SUITES or (sep and not count.isdigit()):
        known = ", ".join((*SUITES, *SUITE_ALIASES))
        raise ClutterError(f"no clutter suite {suite!r} (suites: {known}, or NAME:K for the first K seeds)")
    seeds = list(SUITES[name])
    return seeds[: int(count)] if sep else seeds


def world_data(generated: ClutterWorld, custom_density: bool = False) -> dict[str, Any]:
    """The world as a mapping in the TOML world layout.

    ``custom_density``: the density was chosen, not the seed's; the world is then no suite's
    (named ``clutter-N-dD``, in no suite).
    """
    seed = generated.seed
    name = f"{world_name(seed)}-d{generated.density:g}" if custom_density else world_name(seed)
    xmin, ymin, xmax, ymax = CORRIDOR
    h = OBSTACLE_HEIGHT_M
    t = WALL_THICKNESS_M
    layout = generated.layout
    suite = None if custom_density else next((s for s, seeds in SUITES.items() if seed in seeds), None)
    return {
        "world": {
            "name": name,
            "description": (
                f"procedural clutter, seed {seed}: density {generated.density:.3f}, {len(layout.posts)} posts, "
                f"{len(layout.boxes)} boxes (attempt {generated.attempt}); route proven with "
                f"{CLEARANCE_M:.2f} m to spare"
            ),
            "bounds": [xmin - t, ymin - t, xmax + t, ymax + t],
        },
        "cylinder": [
            {
                "name": f"post_{k}",
                "center": [round(float(x), 6), round(float(y), 6)],
                "radius": POST_RADIUS_M,
                "height": h,
            }
            for k, (x, y) in enumerate(layout.posts)
        ],
        "box": [
            {"name": f"box_{k}", "center": [round(float(x), 6), round(float(y), 6)], "size": [LATTICE_M, LATTICE_M, h]}
            for k, (x, y) in enumerate(layout.boxes)
        ]
        + [
            {"name": f"wall_{k}", "center": [c[0], c[1]], "size": [s[0], s[1], h]}
            for k, (c, s) in enumerate(wall_boxes())
        ],
        "task": [
            {
                "name": TASK_NAME,
                "kind": "clutter",
                "description": f"cross the field: {GOAL[0] - START[0]:.0f} m from start to goal",
                "start": list(START),
                "goals": [list(GOAL)],
                "reference_route_m": round(generated.route.length_m, 4),
            }
        ],
        "suites": {suite: [TASK_NAME]} if suite else {},
    }
