"""Ray engines of the simulated LiDAR: pybullet's ``rayTestBatch`` and an Embree BVH.

Both answer one question: for rays of unit directions (N, 3) from one origin, each ray ending at
``range_m``, the hit fraction along each ray (inf for a miss), as pybullet's ``rayTestBatch``
reports it for the segment from the origin to ``origin + direction * range_m``.

:class:`EmbreeRays` casts against the merged static mesh (the same triangles, in the same order,
as :func:`services.sim.lidar.add_merged_mesh` gives pybullet) with Embree (``embreex``) in single
precision to find each ray's nearest triangle, then recomputes the hit on that triangle in double
precision with Bullet's own formula (``btTriangleRaycastCallback::processTriangle``: the plane
distances of the ray's two ends, ``d_a / (d_a - d_b)``), so a ray that both engines see hit the
same triangle gets the same fraction to the last bit. Measured on E2 (20 scans of 5,760 rays
from random poses): 115,193 of 115,200 fractions bitwise equal to pybullet's; the other 7 were
rays that meet the ground exactly at a box's bottom edge, which Bullet's edge tolerance counts as a
hit on the box's bottom face, at the ground's own distance (the scan takes the ground's anyway).

The dynamic obstacles (upright boxes and cylinders, a few at a time) are cast analytically: the
slab test of the box in its own frame, the quadratic of the upright cylinder clipped by its end
planes. pybullet casts them as primitive bodies with a GJK-based convex cast, which stops within
a small tolerance of the surface; the analytic hit is exact.

Cost (``navstack bench sim``): the Embree cast of 5,760 rays on E2 is a fraction of a millisecond;
``rayTestBatch`` spends most of its time building and reading Python lists.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
import pybullet as p
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from shared.worlds import Box, Cylinder, Solid

MAX_BATCH = 16383  # rays per rayTestBatch call (16,384 loses results in pybullet 3.2.x)


class RayEngine(Protocol):
    """Hit fractions of rays from ``origin`` (3,) along unit ``directions`` (N, 3) to ``range_m``;
    inf where a ray hits nothing."""

    def fractions(self, origin: np.ndarray, directions: np.ndarray, range_m: float) -> np.ndarray: ...


class PybulletRays:
    """``rayTestBatch`` against every body of one pybullet client (in batches of ``MAX_BATCH``)."""

    def __init__(self, client: int, num_threads: int = 0) -> None:
        self.client = client
        self.num_threads = num_threads

    def fractions(
        self, origin: np.ndarray, directions: np.ndarray, range_m: float, num_threads: int | None = None
    ) -> np.ndarray:
        ends = origin + directions * range_m
        out = np.empty(len(ends))
        start = origin.tolist()
        threads = self.num_threads if num_threads is None else num_threads
        for lo in range(0, len(ends), MAX_BATCH):
            chunk = ends[lo : lo + MAX_BATCH]
            hits = p.rayTestBatch([start] * len(chunk), chunk.tolist(), numThreads=threads, physicsClientId=self.client)
            out[lo : lo + len(chunk)] = [h[2] if h[0] >= 0 else math.inf for h in hits]
        return out


MESH_MAX_VERTICES = 65536  # per mesh body; pybullet refuses meshes of ~131k vertices


def mesh_chunks(solids: Sequence[Solid]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The solids' triangle meshes merged into as few meshes as the vertex limit allows, in input
    order: (vertices (V, 3) float64, triangles (T, 3)) of each, the bodies pybullet is given."""
    meshes = [s.mesh() for s in solids]
    chunks = []
    start = 0
    while start < len(meshes):
        stop, count = start, 0
        while stop < len(meshes) and (stop == start or count + len(meshes[stop][0]) <= MESH_MAX_VERTICES):
            count += len(meshes[stop][0])
            stop += 1
        offsets = np.cumsum([0] + [len(v) for v, _ in meshes[start:stop]])
        vertices = np.vstack([v for v, _ in meshes[start:stop]]).astype(np.float64)
        triangles = np.vstack([t + off for (_, t), off in zip(meshes[start:stop], offsets, strict=False)])
        chunks.append((vertices, triangles))
        start = stop
    return chunks


class BulletBvh:
    """Which triangles Bullet's quantized BVH lets a ray reach (``btQuantizedBvh``, as built for a
    ``btBvhTriangleMeshShape``): each triangle's bounds, widened to 2 mm where flat, quantized
    to 16 bits over the mesh's bounds (plus Bullet's margins), and the ray's slab test
    (``btRayAabb2``) against them. A hit just outside a triangle's edge, within Bullet's
    tolerance, is only taken when the ray also passes through those bounds."""

    def __init__(self, chunks: list[tuple[np.ndarray, np.ndarray]]) -> None:
        lows, highs, origins, tops, scales = [], [], [], [], []
        for vertices, triangles in chunks:
            bvh_min, bvh_max, quantization = _quantization(vertices.min(axis=0), vertices.max(axis=0))
            corners = vertices[triangles]  # (T, 3 corners, 3)
            low, high = corners.min(axis=1), corners.max(axis=1)
            flat = high - low < 0.002
            low, high = np.where(flat, low - 0.001, low), np.where(flat, high + 0.001, high)
            lows.append(_quantize(low, bvh_min, quantization, False))
            highs.append(_quantize(high, bvh_min, quantization, True))
            origins.append(np.broadcast_to(bvh_min, low.shape))
            tops.append(np.broadcast_to(bvh_max, low.shape))
            scales.append(np.broadcast_to(quantization, low.shape))
        empty = np.zeros((0, 3))
        self.low_q = np.vstack(lows) if lows else empty.astype(np.uint16)
        self.high_q = np.vstack(highs) if highs else empty.astype(np.uint16)
        self._bvh_min = np.vstack(origins) if origins else empty
        self._bvh_max = np.vstack(tops) if tops else empty
        self._quantization = np.vstack(scales) if scales else empty
        self.low = self.low_q / self._quantization + self._bvh_min  # unQuantize
        self.high = self.high_q / self._quantization + self._bvh_min

    def reaches(self, triangle: np.ndarray, origin: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """Whether each ray (origin -> ends row) is handed triangle ``triangle`` (same rows) by the BVH."""
        bvh_min, quantization, bvh_max = self._bvh_min[triangle], self._quantization[triangle], self._bvh_max[triangle]
        ray_low = np.clip(np.minimum(origin, ends), bvh_min, bvh_max)
        ray_high = np.clip(np.maximum(origin, ends), bvh_min, bvh_max)
        q_low = _quantize(ray_low, bvh_min, quantization, False)
        q_high = _quantize(ray_high, bvh_min, quantization, True)
        boxes = np.all((q_low <= self.high_q[triangle]) & (q_high >= self.low_q[triangle]), axis=1)
        delta = ends - origin
        length = np.sqrt(_dot(delta, delta))
        direction = delta / length[:, None]
        lambda_max = _dot(direction, delta)
        with np.errstate(divide="ignore"):
            inverse = np.where(direction == 0.0, 1e30, 1.0 / direction)
        negative = inverse < 0.0
        low, high = self.low[triangle], self.high[triangle]
        near = np.where(negative, high, low)
        far = np.where(negative, low, high)
        t_near = (near - origin) * inverse
        t_far = (far - origin) * inverse
        # btRayAabb2: x and y first, then z, with Bullet's comparisons
        tmin, tmax = t_near[:, 0], t_far[:, 0]
        ok = ~((tmin > t_far[:, 1]) | (t_near[:, 1] > tmax))
        tmin, tmax = np.maximum(tmin, t_near[:, 1]), np.minimum(tmax, t_far[:, 1])
        ok &= ~((tmin > t_far[:, 2]) | (t_near[:, 2] > tmax))
        tmin, tmax = np.maximum(tmin, t_near[:, 2]), np.minimum(tmax, t_far[:, 2])
        return boxes & ok & (tmin < lambda_max) & (tmax > 0.0)


def _quantization(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``btQuantizedBvh::setQuantizationValues`` with its margin of 1: (bvh min, bvh max, quantization)."""
    margin = 1.0
    bvh_min, bvh_max = low - margin, high + margin
    quantization = 65533.0 / (bvh_max - bvh_min)
    v = _quantize(bvh_min, bvh_min, quantization, False) / quantization + bvh_min
    bvh_min = np.minimum(bvh_min, v - margin)
    quantization = 65533.0 / (bvh_max - bvh_min)
    v = _quantize(bvh_max, bvh_min, quantization, True) / quantization + bvh_min
    bvh_max = np.maximum(bvh_max, v + margin)
    quantization = 65533.0 / (bvh_max - bvh_min)
    return bvh_min, bvh_max, quantization


def _quantize(point: np.ndarray, bvh_min: np.ndarray, quantization: np.ndarray, is_max: bool) -> np.ndarray:
    v = (point - bvh_min) * quantization
    if is_max:
        return (v + 1.0).astype(np.uint16) | 1
    return v.astype(np.uint16) & 0xFFFE


def merged_mesh(chunks: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and triangles (T, 3) of ``mesh_chunks`` in one mesh, in order."""
    if not chunks:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    offsets = np.cumsum([0] + [len(v) for v, _ in chunks[:-1]])
    vertices = np.vstack([v for v, _ in chunks])
    triangles = np.vstack([t + off for (_, t), off in zip(chunks, offsets, strict=True)])
    return vertices, triangles


EDGE_TOLERANCE = 1.0e-4  # Bullet's: a hit within this share of the triangle's size outside its edges counts
GROWN_SLACK_M = 1.0e-5  # grown triangles reach this much past Bullet's tolerance (Embree casts in float32)
NEAR_EDGE = 3.0 * EDGE_TOLERANCE  # hits this close to an edge (same measure) are checked against the neighbours
NEIGHBOUR_REACH_M = 1.0e-3  # neighbours: triangles whose grown bounds lie within this of the hit point [m]
PAIRS_PER_BLOCK = 1 << 22  # (ray, triangle) pairs tested at once in the neighbour search


class EmbreeRays:
    """The merged static mesh in an Embree scene plus analytic dynamic solids (see the module docstring).

    Bullet accepts a hit on a triangle's plane up to a small tolerance outside its edges (its
    ``edge_tolerance``: 1e-4 of the triangle's height over the edge; 0.25 mm beside the top edge
    of a 2.5 m wall), so it hits rays that graze an edge, and of two triangles meeting at an edge
    it takes the nearer in double precision. So the rays are cast against the triangles grown in
    their plane a little beyond that tolerance, and the nearest grown triangle is put to Bullet's
    own test in double precision. A ray whose candidate fails the test (it passed within the
    growth, not within the tolerance) or whose hit lies near the candidate's edge is tested
    against every triangle whose grown bounds hold the hit point and against the nearest exact
    triangle. The nearest hit Bullet takes wins.

    ``dynamic`` holds the dynamic obstacles where they stand now (boxes and upright cylinders);
    the simulator sets it before each scan.
    """

    def __init__(self, solids: Sequence[Solid]) -> None:
        chunks = mesh_chunks(solids)
        self.vertices, self.triangles = merged_mesh(chunks)
        self._bvh = BulletBvh(chunks)
        self.dynamic: list[Solid] = []
        self._exact: Any = None
        self._grown: Any = None
        v0, v1, v2 = (self.vertices[self.triangles[:, i]] for i in range(3))
        # Bullet's per-triangle terms, in its order of operations (v10 x v20, then v0 . n).
        self._v = (v0, v1, v2)
        self._normal = _cross(v1 - v0, v2 - v0)
        self._offset = _dot(v0, self._normal)
        self._length2 = _dot(self._normal, self._normal)
        if len(self.triangles):
            self._exact = _scene(self.vertices, self.triangles)
            grown, indices, self._scale, self._incentre = _grown_triangles(v0, v1, v2)
            self._grown = _scene(grown, indices)
            corners = grown.reshape(-1, 3, 3)
            self._low = corners.min(axis=1) - NEIGHBOUR_REACH_M
            self._high = corners.max(axis=1) + NEIGHBOUR_REACH_M

    def _bullet_test(self, triangle: np.ndarray, origin: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bullet's hit fraction of each ray on its triangle and whether Bullet takes the hit
        (``btTriangleRaycastCallback::processTriangle``, the same operations in the same order:
        the ray straddles the plane, and the hit lies inside the triangle up to the edge tolerance;
        and the BVH hands the triangle to the ray at all)."""
        normal, offset = self._normal[triangle], self._offset[triangle]
        dist_a = (normal[:, 0] * origin[0] + normal[:, 1] * origin[1] + normal[:, 2] * origin[2]) - offset
        dist_b = _dot(normal, ends) - offset
        with np.errstate(divide="ignore", invalid="ignore"):
            fraction = dist_a / (dist_a - dist_b)
        point = (1.0 - fraction)[:, None] * origin + fraction[:, None] * ends
        v0p, v1p, v2p = (v[triangle] - point for v in self._v)
        tolerance = -EDGE_TOLERANCE * self._length2[triangle]
        taken = (dist_a * dist_b < 0.0) & (fraction < 1.0)
        for a, b in ((v0p, v1p), (v1p, v2p), (v2p, v0p)):
            taken &= _dot(_cross(a, b), normal) >= tolerance
        taken &= self._bvh.reaches(triangle, origin, ends)
        return fraction, taken

    def _neighbours(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row of ``points``, triangle) for every triangle whose grown bounds hold the point."""
        rows, triangles = [], []
        block = max(1, PAIRS_PER_BLOCK // max(len(self.triangles), 1))
        low, high = self._low.T, self._high.T
        for lo in range(0, len(points), block):
            chunk = points[lo : lo + block]
            inside = (chunk[:, 0, None] >= low[0]) & (chunk[:, 0, None] <= high[0])
            for axis in (1, 2):
                inside &= (chunk[:, axis, None] >= low[axis]) & (chunk[:, axis, None] <= high[axis])
            r, t = np.nonzero(inside)
            rows.append(r + lo)
            triangles.append(t)
        return np.concatenate(rows), np.concatenate(triangles)

    def _cast(
        self, scene: Any, origin: np.ndarray, directions: np.ndarray, index: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Cast rays ``index`` (None: all) at ``scene``: the rays that hit, the triangle hit and
        Embree's barycentric (u, v) of the hit on it (float32)."""
        unit = np.ascontiguousarray(directions if index is None else directions[index], dtype=np.float32)
        starts = np.empty_like(unit)
        starts[:] = origin
        found = scene.run(starts, unit, output=1)
        candidate = np.asarray(found["primID"])
        hit = np.nonzero(candidate >= 0)[0]
        rays = hit if index is None else index[hit]
        return rays, candidate[hit], np.asarray(found["u"])[hit], np.asarray(found["v"])[hit]

    def static_fractions(self, origin: np.ndarray, directions: np.ndarray, range_m: float) -> np.ndarray:
        out = np.full(len(directions), math.inf)
        if self._grown is None or len(directions) == 0:
            return out
        index, triangle, u, v = self._cast(self._grown, origin, directions, None)
        # Bullet's fraction (its operations, its order) on the candidate triangle
        normal, offset = self._normal[triangle], self._offset[triangle]
        ends = origin + directions[index] * range_m  # pybullet's ray ends, to the bit
        dist_a = (normal[:, 0] * origin[0] + normal[:, 1] * origin[1] + normal[:, 2] * origin[2]) - offset
        dist_b = _dot(normal, ends) - offset
        with np.errstate(divide="ignore", invalid="ignore"):
            fraction = dist_a / (dist_a - dist_b)
        # How far inside the exact triangle the hit lies: its barycentrics on the grown triangle
        # mapped back (the growth is a scaling about the incentre), least of the three.
        scale, incentre = self._scale[triangle], self._incentre[triangle]
        u, v = u.astype(np.float64), v.astype(np.float64)
        shrink = 1.0 - scale
        inside = np.minimum(
            np.minimum(scale * (1.0 - u - v) + shrink * incentre[:, 0], scale * u + shrink * incentre[:, 1]),
            scale * v + shrink * incentre[:, 2],
        )
        clear = (dist_a * dist_b < 0.0) & (fraction < 1.0) & (inside >= NEAR_EDGE)
        out[index[clear]] = fraction[clear]
        if clear.all():
            return out
        # Near an edge or outside it: Bullet's own test on the candidate, on every triangle whose
        # grown bounds hold the hit point, and on the nearest exact triangle; the nearest it takes.
        doubtful, candidate, ends, fraction = index[~clear], triangle[~clear], ends[~clear], fraction[~clear]
        point = (1.0 - fraction)[:, None] * origin + fraction[:, None] * ends  # on the candidate's plane
        rows, near = self._neighbours(point)
        exact_rays, exact, _, _ = self._cast(self._exact, origin, directions, doubtful)
        rays = np.concatenate((doubtful, doubtful[rows], exact_rays))
        tested = np.concatenate((candidate, near, exact))
        fraction, taken = self._bullet_test(tested, origin, origin + directions[rays] * range_m)
        np.minimum.at(out, rays[taken], fraction[taken])
        return out

    def fractions(self, origin: np.ndarray, directions: np.ndarray, range_m: float) -> np.ndarray:
        out = self.static_fractions(origin, directions, range_m)
        for solid in self.dynamic:
            np.minimum(out, solid_fractions(solid, origin, directions * range_m), out=out)
        return out


def _scene(vertices: np.ndarray, triangles: np.ndarray) -> Any:
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, vertices.astype(np.float32), triangles.astype(np.int32))
    return scene


def _grown_triangles(
    v0: np.ndarray, v1: np.ndarray, v2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each triangle scaled about its incentre so that every edge moves out in the plane by more
    than Bullet's tolerance beside it (1e-4 of the height over that edge), as its own three
    vertices; also the scale and the incentre's barycentrics of each."""
    a = np.linalg.norm(v2 - v1, axis=1)  # opposite v0
    b = np.linalg.norm(v0 - v2, axis=1)
    c = np.linalg.norm(v1 - v0, axis=1)
    perimeter = a + b + c
    bary = np.column_stack((a, b, c)) / perimeter[:, None]
    incentre = bary[:, :1] * v0 + bary[:, 1:2] * v1 + bary[:, 2:] * v2
    area2 = np.linalg.norm(np.cross(v1 - v0, v2 - v0), axis=1)  # twice the area
    inradius = area2 / perimeter
    height = area2 / np.minimum(np.minimum(a, b), c)  # the largest height, over the shortest edge
    scale = 1.0 + (2.0 * EDGE_TOLERANCE * height + GROWN_SLACK_M) / np.maximum(inradius, 1e-12)
    grown = [incentre + scale[:, None] * (v - incentre) for v in (v0, v1, v2)]
    vertices = np.stack(grown, axis=1).reshape(-1, 3)
    return vertices, np.arange(len(vertices)).reshape(-1, 3), scale, bary


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.stack(
        (
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ),
        axis=1,
    )


def solid_fractions(solid: Solid, origin: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Exact hit fractions of segments origin -> origin + directions (N, 3) with an upright solid
    (a box turned about z, a cylinder with its axis along z); inf for a miss or a start inside."""
    if solid.roll or solid.pitch:
        raise ValueError(f"analytic rays need an upright solid, got roll {solid.roll}, pitch {solid.pitch}")
    center = np.asarray(solid.center, dtype=np.float64)
    rel = origin - center
    if isinstance(solid, Box):
        c, s = math.cos(solid.yaw), math.sin(solid.yaw)
        local_o = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]])
        local_d = np.column_stack(
            (
                c * directions[:, 0] + s * directions[:, 1],
                -s * directions[:, 0] + c * directions[:, 1],
                directions[:, 2],
            )
        )
        half = np.asarray(solid.size, dtype=np.float64) / 2.0
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - local_o) / local_d
            t2 = (half - local_o) / local_d
        # a direction parallel to a slab: inside it for all t, or never
        parallel = local_d == 0.0
        inside = np.abs(local_o) <= half
        low = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
        high = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
        entry, leave = low.max(axis=1), high.min(axis=1)
    else:
        assert isinstance(solid, Cylinder)
        a = directions[:, 0] ** 2 + directions[:, 1] ** 2
        b = 2.0 * (rel[0] * directions[:, 0] + rel[1] * directions[:, 1])
        q = rel[0] ** 2 + rel[1] ** 2 - solid.radius**2
        disc = b * b - 4.0 * a * q
        with np.errstate(divide="ignore", invalid="ignore"):
            root = np.sqrt(np.maximum(disc, 0.0))
            side_in = np.where(a > 0.0, (-b - root) / (2.0 * a), np.where(q <= 0.0, -np.inf, np.inf))
            side_out = np.where(a > 0.0, (-b + root) / (2.0 * a), np.where(q <= 0.0, np.inf, -np.inf))
            side_in = np.where((a > 0.0) & (disc < 0.0), np.inf, side_in)
            half_height = solid.height / 2.0
            dz = directions[:, 2]
            z1, z2 = (-half_height - rel[2]) / dz, (half_height - rel[2]) / dz
        between = abs(rel[2]) <= half_height
        vertical_in = np.where(dz == 0.0, np.where(between, -np.inf, np.inf), np.minimum(z1, z2))
        vertical_out = np.where(dz == 0.0, np.where(between, np.inf, -np.inf), np.maximum(z1, z2))
        entry, leave = np.maximum(side_in, vertical_in), np.minimum(side_out, vertical_out)
    hit = (entry <= leave) & (entry >= 0.0) & (entry <= 1.0)
    return np.where(hit, entry, np.inf)
