"""Moving returns: constant-velocity prediction of small clusters that move between scans.

The stack otherwise treats every LiDAR return as static. This module finds the returns that
belong to something moving (a pedestrian) from the last few scans in the world frame, and
estimates their velocity, so that the MPC can plan around where they will be and the collision
monitor can sweep the body through space-time (``Movers.at``). Pure and typed: no I/O, no clock.

Per scan (``clusters``): returns are thinned to one per ``voxel_m`` cell, cells closer than
``link_m`` are joined (single linkage) into clusters, and only clusters whose extent (bounding-box
diagonal) is below ``max_extent_m`` are candidates: the visible part of a wall slides with the
viewpoint, so a long cluster is never tracked.

Across scans (``MoverTracker``): each candidate is matched to the nearest candidate centroid of
the previous scan within a gate (the farthest a plausible mover gets in that time, plus the
centroid's jitter), mutual nearest only. A chain of matches is a track; a cluster with no match
(one that appears from nothing) has no velocity, so a cart that pops up and stands still is
static. A track's velocity is the least-squares slope of its last ``steps`` + 1 centroids; it
counts when it is at least ``min_speed_mps`` (and at most ``max_speed_mps``: faster is a wrong
match) and every step goes the same way (its speed along the velocity at least half
``min_speed_mps``). Of a nearly straight cluster (a wall fragment, ``line_ratio``) only the
motion across it is observable (the aperture problem), so the motion along it is discarded.

A centroid also slides when nothing moves: the visible side of a box or post turns with the
viewpoint, and a wall seen through a gap shows another piece of itself (measured on cast scans
of a static field from a driving robot: dozens of such "movers" in 40 scans). So a moving track
becomes a mover only once some of its returns (``free_fraction``) lie in space that the scan
``free_lag`` back saw free (``FreeSpace``: nearer than that scan's nearest return in the same
bearing from its viewpoint, by ``free_margin_m``): what a static object shows of itself lies
behind what was seen of it before, never in front. Then it stays one while it keeps moving.

``Movers.at(t)`` shifts the moving returns by v * min(t, ``predict_max_s``): a pedestrian
does not walk straight on for ever. ``Movers.ahead(lead)`` adds to each return the stretch it
walks in the next ``lead`` seconds: the space a robot that gives way keeps out of.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from functools import cached_property

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.footprint import Footprint
from shared.geometry import finite_rows
from shared.grid import filter_cloud
from shared.params import GridParams
from shared.sensor_mount import GO2_L1_EXTRINSIC

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class MoverParams:
    """How moving returns are found (units in brackets)."""

    voxel_m: float = 0.05  # returns are thinned to one per cell of this size [m]
    link_m: float = 0.30  # cells nearer than this belong to one cluster [m] (2-degree rays at 6 m: 0.21 m apart)
    max_extent_m: float = 1.2  # clusters at least this long (bounding-box diagonal) are never tracked [m]
    min_cells: int = 3  # a cluster of fewer cells is noise
    min_speed_mps: float = 0.25  # slower is static [m/s]
    max_speed_mps: float = 3.0  # faster is a wrong match [m/s]
    steps: int = 3  # scan-to-scan steps a velocity is measured over (steps + 1 scans)
    jitter_m: float = 0.15  # the gate's allowance for a centroid's jitter [m]
    line_ratio: float = 4.0  # principal std ratio above which a cluster is a line (wall fragment)
    predict_max_s: float = 2.0  # constant velocity is assumed this long at most [s]
    free_margin_m: float = 0.10  # a return this far short of the old scan's range in its bearing is in free space [m]
    free_fraction: float = 0.2  # a mover's cells in space the old scan saw free, at least this fraction
    bearing_bin_rad: float = math.radians(0.5)  # the old scan's ranges are kept per bearing bin of this width
    bearing_window: int = 4  # bins either side that must all lie beyond a return (the window spans two ray steps)
    free_lag: int = 5  # scans back the scan is that tells free space [scans]

    def __post_init__(self) -> None:
        positive = (
            "voxel_m",
            "link_m",
            "max_extent_m",
            "min_speed_mps",
            "max_speed_mps",
            "jitter_m",
            "line_ratio",
            "free_margin_m",
            "free_fraction",
            "bearing_bin_rad",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"MoverParams.{name} must be a positive number, got {value!r}")
        if self.min_cells < 1 or self.steps < 1 or self.bearing_window < 0 or self.free_lag < 1:
            raise ValueError(
                f"MoverParams needs min_cells >= 1, steps >= 1, bearing_window >= 0 and free_lag >= 1, got "
                f"{self.min_cells}, {self.steps}, {self.bearing_window}, {self.free_lag}"
            )
        if not (self.predict_max_s >= 0.0 and math.isfinite(self.predict_max_s)):
            raise ValueError(f"MoverParams.predict_max_s must be finite and >= 0, got {self.predict_max_s!r}")


@dataclass(frozen=True, eq=False)
class Cluster:
    """One candidate cluster of a scan: its centroid [m], its cells (one return per voxel) and the
    indices of the scan's returns in it. Its shape (principal axis, whether it is a line) is worked
    out on first use: most clusters are static, their centroids barely move, and never need it."""

    centroid: FloatArray  # (2,)
    cells: FloatArray  # (k, 2)
    members: NDArray[np.intp]

    @cached_property
    def _principal(self) -> tuple[FloatArray, FloatArray]:
        """Eigenvalues (ascending) and unit eigenvectors (columns) of the cells' covariance:
        ``np.cov((cells - centroid).T)``'s own steps, without its argument handling (which was
        three quarters of the time; about one cluster a scan needs its shape)."""
        deviations = np.array((self.cells - self.centroid).T, ndmin=2, dtype=np.float64)
        deviations -= deviations.mean(axis=1)[:, None]
        covariance = np.dot(deviations, deviations.T.conj())
        covariance *= np.true_divide(1, deviations.shape[1] - 1)
        eigen, vectors = np.linalg.eigh(covariance + 1e-12 * np.eye(2))
        return eigen, vectors

    @property
    def axis(self) -> FloatArray:
        """The unit major axis (2,)."""
        return self._principal[1][:, 1]

    def line(self, ratio: float) -> bool:
        """Whether the major axis's std is more than ``ratio`` times the minor's (a wall fragment)."""
        eigen = self._principal[0]
        return bool(eigen[1] > ratio**2 * max(eigen[0], 1e-12))


@dataclass(frozen=True)
class Movers:
    """The moving returns of the newest scan (world frame) and their velocities."""

    points: FloatArray  # (n, 2) [m]
    velocities: FloatArray  # (n, 2) [m/s]
    predict_max_s: float = MoverParams.predict_max_s
    clusters: int = 0  # moving clusters
    members: NDArray[np.intp] | None = None  # their indices among the tracker's input returns

    @classmethod
    def none(cls) -> Movers:
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), members=np.zeros(0, dtype=np.intp))

    @property
    def empty(self) -> bool:
        return len(self.points) == 0

    def horizon(self, t: ArrayLike) -> FloatArray:
        """The prediction times actually used, min(t, ``predict_max_s``), clipped at 0 [s]."""
        return np.clip(np.asarray(t, dtype=np.float64), 0.0, self.predict_max_s)

    def ahead(self, lead_s: float, step_s: float = 0.25) -> Movers:
        """The movers with, beside each return, where it will be up to ``lead_s`` [s] later (every
        ``step_s``): a mover then also occupies the stretch it is about to walk."""
        if lead_s <= 0.0 or self.empty:
            return self
        offsets = np.arange(0.0, lead_s + 1e-9, step_s)
        points = (self.points[None] + self.velocities[None] * offsets[:, None, None]).reshape(-1, 2)
        return Movers(points, np.tile(self.velocities, (len(offsets), 1)), self.predict_max_s, self.clusters)

    def at(self, t: ArrayLike) -> FloatArray:
        """The returns predicted at time(s) ``t`` [s] after the scan: (n, 2) for a scalar t,
        (*t.shape, n, 2) for an array."""
        tau = self.horizon(t)
        return self.points + self.velocities * tau[..., None, None]


@dataclass(frozen=True)
class TrackedScan:
    """One cloud through the tracker: the returns that can be obstacles (``filter_cloud``,
    (M, 3)), the movers among them, and which of the M those are."""

    points: FloatArray
    movers: Movers
    moving: NDArray[np.bool_]

    @classmethod
    def none(cls) -> TrackedScan:
        return cls(np.zeros((0, 3)), Movers.none(), np.zeros(0, dtype=bool))

    @property
    def static(self) -> FloatArray:
        """The returns that are not movers."""
        return self.points[~self.moving] if self.moving.any() else self.points


def sensor_position(pose: ArrayLike) -> FloatArray:
    """The LiDAR's world x, y [m] at the robot's ``pose`` (the Go2 L1 mount): the viewpoint of
    its scan, from which ``FreeSpace`` measures bearings."""
    x, y, yaw = (float(v) for v in np.asarray(pose, dtype=np.float64).reshape(3))
    dx, dy = GO2_L1_EXTRINSIC.x, GO2_L1_EXTRINSIC.y
    return np.array([x + math.cos(yaw) * dx - math.sin(yaw) * dy, y + math.sin(yaw) * dx + math.cos(yaw) * dy])


LINK_TABLE_BUCKETS = 256  # at most this many buckets along a side of the linkage table (wider clouds: wider buckets)


@numba.njit("Tuple((int64[::1], int64[::1]))(int64[::1], int64)", cache=True, nogil=True)
def _grouped(labels: NDArray[np.int64], count: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Where each label 0..count-1 starts (count + 1 bounds) and the indices grouped by label,
    each group ascending (a stable counting sort)."""
    starts = np.zeros(count + 1, dtype=np.int64)
    for label in labels:
        starts[label + 1] += 1
    for label in range(count):
        starts[label + 1] += starts[label]
    fill = starts[:-1].copy()
    grouped = np.empty(len(labels), dtype=np.int64)
    for i in range(len(labels)):
        grouped[fill[labels[i]]] = i
        fill[labels[i]] += 1
    return starts, grouped


@numba.njit("int64(int64[::1], int64)", cache=True, nogil=True)
def _root_of(root: NDArray[np.int64], i: int) -> int:
    """The union-find root of ``i``, halving the path on the way (a parent's index is below its
    child's, so the root is the component's smallest index)."""
    while root[i] != i:
        root[i] = root[root[i]]
        i = root[i]
    return i


@numba.njit("int64[::1](float64[:, ::1], float64)", cache=True, nogil=True)
def _linked_components(points: FloatArray, link: float) -> NDArray[np.int64]:
    """Single-linkage labels of (n, 2) ``points``: two points within ``link`` [m] (inclusive) are
    in one component. Components are numbered in the order of their first point, as
    ``scipy.sparse.csgraph.connected_components`` numbers them on the pairs that
    ``cKDTree.query_pairs`` finds (the earlier method; the same squared-distance test).

    Compiled (numba: when the module is imported, once per machine, then from its cache): the
    points go into square buckets 1.5 ``link`` wide (so that two points within ``link`` lie in the
    same or bordering buckets even when the division rounds: with buckets exactly ``link`` wide, two
    returns on a 0.1 m lattice landed two buckets apart; wider on a cloud more than
    ``LINK_TABLE_BUCKETS`` of them across), listed in a table of where each bucket's points start;
    each point is compared with those of its own and the eight bordering buckets, and a union-find
    joins them with the smaller index as the root, so neither the components nor their numbers
    depend on the order the pairs are found in.
    """
    n = points.shape[0]
    root = np.arange(n)
    if n == 0:
        return root
    low_x, low_y = np.min(points[:, 0]), np.min(points[:, 1])
    span_x, span_y = np.max(points[:, 0]) - low_x, np.max(points[:, 1]) - low_y
    width = max(1.5 * link, span_x / LINK_TABLE_BUCKETS, span_y / LINK_TABLE_BUCKETS)
    wide = math.isfinite(width)  # else (a span past the float range) all in one bucket
    columns = int(span_x / width) + 1 if wide else 1
    rows = int(span_y / width) + 1 if wide else 1
    bucket_x, bucket_y = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    if wide:
        for i in range(n):
            bucket_x[i] = min(int((points[i, 0] - low_x) / width), columns - 1)
            bucket_y[i] = min(int((points[i, 1] - low_y) / width), rows - 1)
    starts, members = _grouped(bucket_x * rows + bucket_y, columns * rows)
    link_sq = link * link
    for i in range(n):
        for column in range(max(bucket_x[i] - 1, 0), min(bucket_x[i] + 2, columns)):
            for row in range(max(bucket_y[i] - 1, 0), min(bucket_y[i] + 2, rows)):
                bucket = column * rows + row
                for s in range(starts[bucket + 1] - 1, starts[bucket] - 1, -1):  # ascending: from the end
                    j = members[s]
                    if j <= i:  # each pair once
                        break
                    dx, dy = points[i, 0] - points[j, 0], points[i, 1] - points[j, 1]
                    if dx * dx + dy * dy <= link_sq:
                        a, b = _root_of(root, i), _root_of(root, j)
                        root[max(a, b)] = min(a, b)
    labels = np.empty(n, dtype=np.int64)
    count = 0
    for i in range(n):  # a root is its component's smallest index, so it comes first
        if root[i] == i:
            labels[i] = count
            count += 1
        else:
            labels[i] = labels[root[i]]
    return labels


def clusters(xy: ArrayLike, params: MoverParams) -> list[Cluster]:
    """The candidate clusters (small enough to track) of one scan's (n, 2) returns."""
    points = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    points = finite_rows(points)  # a new C-contiguous array
    if len(points) == 0:
        return []
    cells = np.floor(points / params.voxel_m).astype(np.int64)
    if np.abs(cells).max() < 1 << 30:  # one int64 key per cell: a 1-D sort, not a sort of rows
        order = np.argsort((cells[:, 0] << 32) + (cells[:, 1] + (1 << 31)), kind="stable")
    else:
        order = np.lexsort((cells[:, 1], cells[:, 0]))
    ordered, cell_starts, by_label, starts, low, high = _voxel_clusters(points, cells, order, params.link_m)
    found: list[Cluster] = []
    for label in np.flatnonzero(np.diff(cell_starts) >= params.min_cells):
        if math.hypot(*(high[label] - low[label])) >= params.max_extent_m:
            continue
        cell_xy = ordered[cell_starts[label] : cell_starts[label + 1]]
        members = by_label[starts[label] : starts[label + 1]]  # ascending
        found.append(Cluster(cell_xy.mean(axis=0), cell_xy, members))
    return found


@numba.njit(
    "Tuple((float64[:, ::1], int64[::1], int64[::1], int64[::1], float64[:, ::1], float64[:, ::1]))"
    "(float64[:, ::1], int64[:, ::1], int64[::1], float64)",
    cache=True,
    nogil=True,
)
def _voxel_clusters(
    points: FloatArray, cells: NDArray[np.int64], order: NDArray[np.int64], link: float
) -> tuple[FloatArray, NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], FloatArray, FloatArray]:
    """The grouping of ``clusters``, compiled: one seed per voxel cell (``cells``: each return's,
    ``order``: the returns sorted by cell, stably), the cell's first return, the seeds in cell
    order (as ``np.unique`` of the cells gives them); single-linkage components of the seeds;
    and both seeds and returns grouped by component.
    Returns the seeds by component (C, 2), where each component's start among them (count + 1),
    the returns' indices by component (each ascending) and where each component's start among
    them, and each component's lowest and highest seed x, y (count, 2). The numpy version (a
    unique, two stable argsorts, two reduceats) cost about 0.45 ms a scan in operations on a few
    thousand returns."""
    n = points.shape[0]
    cell_of = np.empty(n, dtype=np.int64)  # each return's cell, numbered in (x, y) order
    first = np.empty(n, dtype=np.int64)  # each cell's first return
    seeded = 0
    for s in range(n):
        i = order[s]
        if s == 0 or cells[i, 0] != cells[order[s - 1], 0] or cells[i, 1] != cells[order[s - 1], 1]:
            first[seeded] = i
            seeded += 1
        cell_of[i] = seeded - 1
    seeds = np.empty((seeded, 2))
    for c in range(seeded):
        seeds[c] = points[first[c]]
    labels = _linked_components(seeds, link)
    count = labels.max() + 1
    cell_starts, by_cluster = _grouped(labels, count)
    ordered = np.empty((seeded, 2))
    low, high = np.full((count, 2), np.inf), np.full((count, 2), -np.inf)
    for s in range(seeded):
        c, label = by_cluster[s], labels[by_cluster[s]]
        ordered[s] = seeds[c]
        for axis in range(2):
            low[label, axis] = min(low[label, axis], seeds[c, axis])
            high[label, axis] = max(high[label, axis], seeds[c, axis])
    starts, by_label = _grouped(labels[cell_of], count)
    return ordered, cell_starts, by_label, starts, low, high


@numba.njit("Tuple((intp[::1], float64[::1]))(float64[:, ::1], float64[::1], float64, int64)", cache=True, nogil=True)
def _bearing_bins(
    offset: FloatArray, angle: FloatArray, bin_rad: float, bins: int
) -> tuple[NDArray[np.intp], FloatArray]:
    """Bins of the angles (wrapped into [0, 2 pi)) and lengths of the (n, 2) offsets."""
    bearing = np.empty(len(angle), dtype=np.intp)
    distance = np.empty(len(angle))
    for i in range(len(angle)):
        bearing[i] = min(int((angle[i] % (2.0 * math.pi)) / bin_rad), bins - 1)
        distance[i] = math.hypot(offset[i, 0], offset[i, 1])
    return bearing, distance


@numba.njit("float64[::1](intp[::1], float64[::1], int64)", cache=True, nogil=True)
def _nearest_per_bin(bearing: NDArray[np.intp], distance: FloatArray, bins: int) -> FloatArray:
    """The smallest distance in each bin (inf where none)."""
    nearest = np.full(bins, np.inf)
    for i in range(len(bearing)):
        nearest[bearing[i]] = min(nearest[bearing[i]], distance[i])
    return nearest


class FreeSpace:
    """What one scan saw free: per bearing bin around its viewpoint, the nearest return [m]
    (inf where the bin holds none). A thin post that the rays missed is "free" there, but a
    post does not move, so its centroid never gives it a velocity. The window spans two ray
    steps (2 degrees each on the L1): with one, the edge of a post that one old ray just missed
    read as free, and E1-E3 runs saw posts and box corners "move" now and then."""

    def __init__(self, xy: FloatArray, viewpoint: ArrayLike, params: MoverParams) -> None:
        self.viewpoint = np.asarray(viewpoint, dtype=np.float64).reshape(2)
        self.params = params
        self.bins = int(math.ceil(2.0 * math.pi / params.bearing_bin_rad))
        self.nearest = _nearest_per_bin(*self._polar(xy), self.bins)

    def _polar(self, xy: FloatArray) -> tuple[NDArray[np.intp], FloatArray]:
        """Each point's bearing bin and distance from the viewpoint. The angle is numpy's
        arctan2 (vectorised: it differs from libm's, which a compiled loop would call, in the last
        bit of about one angle in fourteen), the rest a compiled loop."""
        offset = np.asarray(xy, dtype=np.float64).reshape(-1, 2) - self.viewpoint
        angle = np.arctan2(offset[:, 1], offset[:, 0])
        return _bearing_bins(offset, angle, self.params.bearing_bin_rad, self.bins)

    def free(self, xy: FloatArray) -> NDArray[np.bool_]:
        """Whether each point (n, 2) lies in space this scan saw free: every bin of the window
        round its bearing has its nearest return at least ``free_margin_m`` beyond the point, or
        none (rays that hit nothing give no return)."""
        bearing, distance = self._polar(xy)
        window = np.arange(-self.params.bearing_window, self.params.bearing_window + 1)
        nearest = self.nearest[np.mod(bearing[:, None] + window[None, :], self.bins)].min(axis=1)
        return np.asarray(nearest >= distance + self.params.free_margin_m)


@dataclass
class _Track:
    stamps: deque[float]
    centroids: deque[FloatArray]
    confirmed: bool = False  # some scan put it in space an older one saw free


@dataclass
class MoverTracker:
    """Tracks candidate clusters over the last scans; ``update`` gives the newest scan's movers.

    A track with a moving centroid is a mover only once some of its returns lay in space that
    the scan ``free_lag`` back saw free (``FreeSpace``; then for as long as it keeps moving): a
    static object seen from a new viewpoint shows new parts of itself, and its centroid slides,
    but those parts lie behind what the old scan saw, never in front of it. Something that walks
    straight away from the sensor stays behind its old returns too, so it is never confirmed:
    it is no danger to the robot it walks away from.
    """

    params: MoverParams = field(default_factory=MoverParams)
    _previous: list[tuple[Cluster, _Track]] = field(default_factory=list)
    _stamp: float = -math.inf
    _seen: deque[FreeSpace] = field(default_factory=deque)

    def reset(self) -> None:
        self._previous = []
        self._stamp = -math.inf
        self._seen.clear()

    def update(self, xy: ArrayLike, stamp: float, viewpoint: ArrayLike) -> Movers:
        """Add one scan's world-frame (n, 2) returns taken at ``stamp`` [s] from ``viewpoint``
        (the sensor's world x, y [m]). A scan not later than the last one restarts the tracks (a
        new episode, or a clock that jumped back)."""
        prm = self.params
        points = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        points = finite_rows(points)
        current = clusters(points, prm)
        dt = stamp - self._stamp
        if not (math.isfinite(dt) and dt > 0.0):
            self._previous = []
            self._seen.clear()
        matches = self._match(current, dt) if self._previous else {}
        oldest = self._seen[0] if len(self._seen) == prm.free_lag else None
        tracked: list[tuple[Cluster, _Track]] = []
        keep = np.zeros(len(points), dtype=bool)
        velocity = np.zeros((len(points), 2))
        moving = 0
        for i, cluster in enumerate(current):
            track = _Track(deque(maxlen=prm.steps + 1), deque(maxlen=prm.steps + 1))
            if i in matches:
                old = self._previous[matches[i]][1]
                track.stamps.extend(old.stamps)
                track.centroids.extend(old.centroids)
                track.confirmed = old.confirmed
            track.stamps.append(stamp)
            track.centroids.append(cluster.centroid)
            tracked.append((cluster, track))
            v = self._velocity(cluster, track)
            if v is None:
                track.confirmed = False
                continue
            if not track.confirmed and oldest is not None:
                free = oldest.free(points[cluster.members])
                track.confirmed = bool(free.mean() >= prm.free_fraction)
            if track.confirmed:
                moving += 1
                keep[cluster.members] = True
                velocity[cluster.members] = v
        self._previous = tracked
        self._stamp = stamp
        if len(self._seen) == prm.free_lag:
            self._seen.popleft()
        self._seen.append(FreeSpace(points, viewpoint, prm))
        return Movers(points[keep], velocity[keep], prm.predict_max_s, moving, np.flatnonzero(keep))

    def _match(self, current: list[Cluster], dt: float) -> dict[int, int]:
        """Mutual-nearest centroid matches (current index -> previous index) within the gate."""
        if not current:
            return {}
        gate = self.params.max_speed_mps * dt + self.params.jitter_m
        new = np.array([c.centroid for c in current])
        old = np.array([c.centroid for c, _ in self._previous])
        distance = np.hypot(new[:, None, 0] - old[None, :, 0], new[:, None, 1] - old[None, :, 1])
        nearest_old = distance.argmin(axis=1)
        nearest_new = distance.argmin(axis=0)
        return {i: int(j) for i, j in enumerate(nearest_old) if distance[i, j] <= gate and nearest_new[j] == i}

    def _velocity(self, cluster: Cluster, track: _Track) -> FloatArray | None:
        """The track's velocity [m/s] when it moves (see the module docstring), else None."""
        prm = self.params
        if len(track.centroids) < prm.steps + 1:
            return None
        centroids = np.array(track.centroids)
        stamps = np.array(track.stamps)
        t = stamps - stamps.mean()
        v = (t @ (centroids - centroids.mean(axis=0))) / float(t @ t)  # least-squares slope
        if math.hypot(*v) < prm.min_speed_mps * (1.0 - 1e-9):  # so is its part across a line: static
            return None
        steps = np.diff(centroids, axis=0)
        if cluster.line(prm.line_ratio):  # only the motion across a straight cluster is observable
            normal = np.array([-cluster.axis[1], cluster.axis[0]])
            steps = (steps @ normal)[:, None] * normal[None, :]
            v = (v @ normal) * normal
        speed = float(np.hypot(*v))
        if not (prm.min_speed_mps <= speed <= prm.max_speed_mps):
            return None
        along = (steps @ (v / speed)) / np.diff(stamps)
        if np.any(along < 0.5 * prm.min_speed_mps):
            return None
        return np.asarray(v, dtype=np.float64)


@dataclass
class ScanTracker:
    """A ``MoverTracker`` fed each cloud once, in order of use, so that lock-step stays a function
    of the inputs. The MPC and the monitor each keep one and call it on every scan, so both see
    one set of movers; each keeps its own because the monitor is independent of the MPC."""

    tracker: MoverTracker = field(default_factory=MoverTracker)
    latest: TrackedScan = field(default_factory=TrackedScan.none)
    _cloud: object | None = None

    def reset(self) -> None:
        self.tracker.reset()
        self.latest = TrackedScan.none()
        self._cloud = None

    def see(
        self,
        cloud: object,
        points: ArrayLike,
        pose: ArrayLike,
        stamp: float,
        grid: GridParams,
        footprint: Footprint,
    ) -> bool:
        """Track the (N, 3) ``points`` of ``cloud`` (any object that names the scan: it is
        tracked only when it is not the one seen last), taken at ``pose`` and ``stamp`` [s].
        True when it was a new scan (``latest`` then holds it). The tracker sees the returns
        outside the body's rectangle: inside it they are the robot's own, which move with it."""
        if cloud is self._cloud:
            return False
        self._cloud = cloud
        x, y, yaw = (float(v) for v in np.asarray(pose, dtype=np.float64).reshape(3))
        filtered = filter_cloud(points, (x, y), grid)
        xy = filtered[:, :2].astype(np.float64)
        near = np.hypot(xy[:, 0] - x, xy[:, 1] - y) <= footprint.circumscribed_radius_m
        outside = np.ones(len(xy), dtype=bool)
        outside[near] = footprint.distance((x, y, yaw), xy[near]) > 0.0
        movers = self.tracker.update(xy[outside], stamp, sensor_position((x, y, yaw)))
        moving = np.zeros(len(xy), dtype=bool)
        if movers.members is not None:
            moving[np.flatnonzero(outside)[movers.members]] = True
        self.latest = TrackedScan(filtered, movers, moving)
        return True
