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

Cost (``navstack bench sim``, 5,760 rays on E2): Embree's cast, one ray at a time, is about
0.65 ms; Bullet's tests on its candidates run compiled (numba), ray by ray, about 0.05 ms (as
numpy array operations they took 1.3 ms: some 80 operations, most on the dozen rays near an
edge). ``rayTestBatch`` spends most of its time building and reading Python lists.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Protocol

import numba
import numpy as np
import pybullet as p
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh
from numpy.typing import NDArray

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
    to 16 bits over the mesh's bounds (plus Bullet's margins); a ray reaches a triangle when it
    passes Bullet's slab test (``btRayAabb2``) against them (:func:`_bvh_reaches`). A hit just
    outside a triangle's edge, within Bullet's tolerance, is only taken when the ray also passes
    through those bounds.

    Per triangle (rows of (T, 3) arrays): ``low_q``, ``high_q`` the quantized bounds, ``low``,
    ``high`` the same unquantized, and ``bvh_min``, ``bvh_max``, ``quantization`` of its mesh."""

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
        self.bvh_min = np.ascontiguousarray(np.vstack(origins)) if origins else empty
        self.bvh_max = np.ascontiguousarray(np.vstack(tops)) if tops else empty
        self.quantization = np.ascontiguousarray(np.vstack(scales)) if scales else empty
        self.low = self.low_q / self.quantization + self.bvh_min  # unQuantize
        self.high = self.high_q / self.quantization + self.bvh_min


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

    The tests after each Embree cast run compiled, ray by ray (:func:`_take_clear_hits`,
    :func:`_settle_doubtful`): the same operations in the same order as Bullet's.

    ``dynamic`` holds the dynamic obstacles where they stand now (boxes and upright cylinders);
    the simulator sets it before each scan.
    """

    def __init__(self, solids: Sequence[Solid]) -> None:
        chunks = mesh_chunks(solids)
        self.vertices, self.triangles = merged_mesh(chunks)
        self.dynamic: list[Solid] = []
        self._exact: Any = None
        self._grown: Any = None
        v0, v1, v2 = (np.ascontiguousarray(self.vertices[self.triangles[:, i]]) for i in range(3))
        # Bullet's per-triangle terms, in its order of operations (v10 x v20, then v0 . n).
        self._normal = _cross(v1 - v0, v2 - v0)
        self._offset = _dot(v0, self._normal)
        self._length2 = _dot(self._normal, self._normal)
        self._mesh = (v0, v1, v2, self._normal, self._offset, self._length2)
        bvh = BulletBvh(chunks)
        self._bvh = (bvh.low_q, bvh.high_q, bvh.low, bvh.high, bvh.bvh_min, bvh.bvh_max, bvh.quantization)
        if len(self.triangles):
            self._exact = _scene(self.vertices, self.triangles)
            grown, indices, self._scale, self._incentre = _grown_triangles(v0, v1, v2)
            self._grown = _scene(grown, indices)
            corners = grown.reshape(-1, 3, 3)
            self._low = corners.min(axis=1) - NEIGHBOUR_REACH_M
            self._high = corners.max(axis=1) + NEIGHBOUR_REACH_M

    def static_fractions(self, origin: np.ndarray, directions: np.ndarray, range_m: float) -> np.ndarray:
        out = np.full(len(directions), math.inf)
        if self._grown is None or len(directions) == 0:
            return out
        origin = np.ascontiguousarray(origin, dtype=np.float64)
        directions = np.ascontiguousarray(directions, dtype=np.float64)
        grown = _nearest(self._grown, origin, directions)
        doubtful, fraction = _take_clear_hits(
            grown["primID"], grown["u"], grown["v"], origin, directions, range_m,
            self._normal, self._offset, self._scale, self._incentre, out,
        )  # fmt: skip
        if len(doubtful) == 0:
            return out
        exact = _nearest(self._exact, origin, directions[doubtful])["primID"]
        _settle_doubtful(
            doubtful, grown["primID"], fraction, exact, origin, directions, range_m,
            self._mesh, self._bvh, self._low, self._high, out,
        )  # fmt: skip
        return out

    def fractions(self, origin: np.ndarray, directions: np.ndarray, range_m: float) -> np.ndarray:
        out = self.static_fractions(origin, directions, range_m)
        for solid in self.dynamic:
            np.minimum(out, solid_fractions(solid, origin, directions * range_m), out=out)
        return out


def _nearest(scene: Any, origin: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
    """Embree's nearest hit of each ray (float32) on ``scene``: ``primID`` (-1: none), ``u``, ``v``."""
    unit = np.ascontiguousarray(directions, dtype=np.float32)
    starts = np.empty_like(unit)
    starts[:] = origin
    found: dict[str, np.ndarray] = scene.run(starts, unit, output=1)
    return found


Mesh = tuple[NDArray[np.float64], ...]  # v0, v1, v2 (T, 3), normal (T, 3), offset (T,), length2 (T,)
Bvh = tuple[NDArray[Any], ...]  # low_q, high_q (T, 3) uint16, low, high, bvh_min, bvh_max, quantization (T, 3)
# numba signatures of the kernels' arguments (the arrays are C-contiguous; slices may not be)
_C2 = "float64[:, ::1]"
_MESH = f"Tuple(({_C2}, {_C2}, {_C2}, {_C2}, float64[::1], float64[::1]))"
_BVH = f"Tuple((uint16[:, ::1], uint16[:, ::1], {_C2}, {_C2}, {_C2}, {_C2}, {_C2}))"


@numba.njit(cache=True, nogil=True)
def _plane_distances(
    t: int, origin_end: NDArray[np.float64], normal: NDArray[np.float64], offset: NDArray[np.float64]
) -> tuple[float, float]:
    """Bullet's signed distances of the ray's two ends (origin_end: origin, end) from triangle
    ``t``'s plane, scaled by its normal's length (v0 . n subtracted last, as Bullet does)."""
    n0, n1, n2 = normal[t, 0], normal[t, 1], normal[t, 2]
    dist_a = (n0 * origin_end[0] + n1 * origin_end[1] + n2 * origin_end[2]) - offset[t]
    dist_b = (n0 * origin_end[3] + n1 * origin_end[4] + n2 * origin_end[5]) - offset[t]
    return dist_a, dist_b


@numba.njit(
    f"Tuple((intp[:], float64[:]))(int32[::1], float32[::1], float32[::1], float64[::1], {_C2}, float64, {_C2},"
    f" float64[::1], float64[::1], {_C2}, float64[::1])",
    cache=True,
    nogil=True,
    error_model="numpy",
)
def _take_clear_hits(
    candidate: NDArray[np.int32],
    u: NDArray[np.float32],
    v: NDArray[np.float32],
    origin: NDArray[np.float64],
    directions: NDArray[np.float64],
    range_m: float,
    normal: NDArray[np.float64],
    offset: NDArray[np.float64],
    scale: NDArray[np.float64],
    incentre: NDArray[np.float64],
    out: NDArray[np.float64],
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Bullet's fraction of each ray on its ``candidate`` (grown) triangle, written to ``out``
    where Bullet surely takes it: the ray straddles the plane and the hit lies inside the exact
    triangle, clear of its edges (Embree's barycentrics on the grown triangle mapped back: the
    growth is a scaling about the incentre). Returns the other rays that hit (the doubtful ones)
    and their fraction on the candidate's plane."""
    n = candidate.shape[0]
    doubtful = np.empty(n, dtype=np.intp)
    fractions = np.empty(n)
    count = 0
    origin_end = np.empty(6)
    origin_end[:3] = origin
    for i in range(n):
        t = candidate[i]
        if t < 0:
            continue
        for c in range(3):
            origin_end[3 + c] = origin[c] + directions[i, c] * range_m  # pybullet's ray ends, to the bit
        dist_a, dist_b = _plane_distances(t, origin_end, normal, offset)
        fraction = dist_a / (dist_a - dist_b)
        uu, vv = np.float64(u[i]), np.float64(v[i])
        s = scale[t]
        shrink = 1.0 - s
        inside = min(
            min(s * (1.0 - uu - vv) + shrink * incentre[t, 0], s * uu + shrink * incentre[t, 1]),
            s * vv + shrink * incentre[t, 2],
        )
        if dist_a * dist_b < 0.0 and fraction < 1.0 and inside >= NEAR_EDGE:
            out[i] = fraction
        else:
            doubtful[count] = i
            fractions[count] = fraction
            count += 1
    return doubtful[:count], fractions[:count]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _bullet_fraction(
    t: int,
    origin_end: NDArray[np.float64],
    v0: NDArray[np.float64],
    v1: NDArray[np.float64],
    v2: NDArray[np.float64],
    normal: NDArray[np.float64],
    offset: NDArray[np.float64],
    length2: NDArray[np.float64],
) -> float:
    """Bullet's hit fraction of the ray (origin, end) on triangle ``t``, inf where Bullet does not
    take it (``btTriangleRaycastCallback::processTriangle``, the same operations in the same
    order): the ray straddles the plane, and the hit lies inside the triangle up to the edge
    tolerance."""
    o0, o1, o2, e0, e1, e2 = origin_end[0], origin_end[1], origin_end[2], origin_end[3], origin_end[4], origin_end[5]
    n0, n1, n2 = normal[t, 0], normal[t, 1], normal[t, 2]
    dist_a, dist_b = _plane_distances(t, origin_end, normal, offset)
    fraction = dist_a / (dist_a - dist_b)
    if not (dist_a * dist_b < 0.0 and fraction < 1.0):
        return math.inf
    p0 = (1.0 - fraction) * o0 + fraction * e0
    p1 = (1.0 - fraction) * o1 + fraction * e1
    p2 = (1.0 - fraction) * o2 + fraction * e2
    a0, a1, a2 = v0[t, 0] - p0, v0[t, 1] - p1, v0[t, 2] - p2
    b0, b1, b2 = v1[t, 0] - p0, v1[t, 1] - p1, v1[t, 2] - p2
    c0, c1, c2 = v2[t, 0] - p0, v2[t, 1] - p1, v2[t, 2] - p2
    tolerance = -EDGE_TOLERANCE * length2[t]
    for x0, x1, x2, y0, y1, y2 in ((a0, a1, a2, b0, b1, b2), (b0, b1, b2, c0, c1, c2), (c0, c1, c2, a0, a1, a2)):
        cross0 = x1 * y2 - x2 * y1
        cross1 = x2 * y0 - x0 * y2
        cross2 = x0 * y1 - x1 * y0
        if not (cross0 * n0 + cross1 * n1 + cross2 * n2 >= tolerance):
            return math.inf
    return fraction


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _bvh_reaches(
    t: int,
    origin_end: NDArray[np.float64],
    low_q: NDArray[np.uint16],
    high_q: NDArray[np.uint16],
    box_low: NDArray[np.float64],
    box_high: NDArray[np.float64],
    bvh_min: NDArray[np.float64],
    bvh_max: NDArray[np.float64],
    quantization: NDArray[np.float64],
) -> bool:
    """Whether Bullet's BVH hands triangle ``t`` to the ray (origin, end) (:class:`BulletBvh`):
    the ray's quantized bounds overlap the triangle's, and the ray passes ``btRayAabb2``."""
    for c in range(3):
        o, e = origin_end[c], origin_end[3 + c]
        ray_low = min(max(min(o, e), bvh_min[t, c]), bvh_max[t, c])
        ray_high = min(max(max(o, e), bvh_min[t, c]), bvh_max[t, c])
        q_low = np.uint16((ray_low - bvh_min[t, c]) * quantization[t, c]) & np.uint16(0xFFFE)
        q_high = np.uint16((ray_high - bvh_min[t, c]) * quantization[t, c] + 1.0) | np.uint16(1)
        if not (q_low <= high_q[t, c] and q_high >= low_q[t, c]):
            return False
    d0 = origin_end[3] - origin_end[0]
    d1 = origin_end[4] - origin_end[1]
    d2 = origin_end[5] - origin_end[2]
    length = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    direction = (d0 / length, d1 / length, d2 / length)
    lambda_max = direction[0] * d0 + direction[1] * d1 + direction[2] * d2
    t_near = np.empty(3)
    t_far = np.empty(3)
    for c in range(3):
        inverse = 1e30 if direction[c] == 0.0 else 1.0 / direction[c]
        near, far = (box_high[t, c], box_low[t, c]) if inverse < 0.0 else (box_low[t, c], box_high[t, c])
        t_near[c] = (near - origin_end[c]) * inverse
        t_far[c] = (far - origin_end[c]) * inverse
    # btRayAabb2: x and y first, then z, with Bullet's comparisons
    tmin, tmax = t_near[0], t_far[0]
    if tmin > t_far[1] or t_near[1] > tmax:
        return False
    tmin, tmax = max(tmin, t_near[1]), min(tmax, t_far[1])
    if tmin > t_far[2] or t_near[2] > tmax:
        return False
    tmin, tmax = max(tmin, t_near[2]), min(tmax, t_far[2])
    return tmin < lambda_max and tmax > 0.0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _taken_fraction(t: int, origin_end: NDArray[np.float64], mesh: Mesh, bvh: Bvh) -> float:
    """Bullet's hit fraction of the ray (origin_end: origin, end) on triangle ``t`` where Bullet
    takes the hit and its BVH hands it the triangle; inf where not."""
    fraction = _bullet_fraction(t, origin_end, *mesh)
    if fraction < math.inf and _bvh_reaches(t, origin_end, *bvh):
        return fraction
    return math.inf


@numba.njit(
    f"void(intp[:], int32[::1], float64[:], int32[::1], float64[::1], {_C2}, float64, {_MESH}, {_BVH}, {_C2}, {_C2},"
    " float64[::1])",
    cache=True,
    nogil=True,
    error_model="numpy",
)
def _settle_doubtful(
    doubtful: NDArray[np.intp],
    candidate: NDArray[np.int32],
    plane_fraction: NDArray[np.float64],
    exact: NDArray[np.int32],
    origin: NDArray[np.float64],
    directions: NDArray[np.float64],
    range_m: float,
    mesh: Mesh,
    bvh: Bvh,
    grown_low: NDArray[np.float64],
    grown_high: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """The nearest hit Bullet takes of each doubtful ray, into ``out``: of its ``candidate`` (each
    ray's grown triangle, as ``_take_clear_hits`` had it), of every triangle whose grown bounds
    hold the hit point on the candidate's plane, and of the nearest exact triangle (``exact``,
    one per doubtful ray, -1: none)."""
    origin_end = np.empty(6)
    origin_end[:3] = origin
    point = np.empty(3)
    for j in range(doubtful.shape[0]):
        i = doubtful[j]
        for c in range(3):
            origin_end[3 + c] = origin[c] + directions[i, c] * range_m
            point[c] = (1.0 - plane_fraction[j]) * origin[c] + plane_fraction[j] * origin_end[3 + c]
        best = _taken_fraction(candidate[i], origin_end, mesh, bvh)
        for t in range(grown_low.shape[0]):
            if (
                grown_low[t, 0] <= point[0] <= grown_high[t, 0]
                and grown_low[t, 1] <= point[1] <= grown_high[t, 1]
                and grown_low[t, 2] <= point[2] <= grown_high[t, 2]
            ):
                best = min(best, _taken_fraction(t, origin_end, mesh, bvh))
        if exact[j] >= 0:
            best = min(best, _taken_fraction(exact[j], origin_end, mesh, bvh))
        out[i] = best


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
