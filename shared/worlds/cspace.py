"""The footprint's configuration space on a raster of the true world: a sound route proof and the shortest route.

The sim's yardstick (the clutter generator's route proof, the ground-truth reference route of
:mod:`services.sim.route`) must not lean on the planner it judges, so this is a plain grid
search of its own (scipy.sparse.csgraph's Dijkstra), on the true solids and the true rectangle.

Nodes are poses (x, y, theta) on a lattice: cell centres of a square raster of side ``res`` and
``headings`` yaws theta_k = k pi / K (the rectangle is symmetric under a half turn, so yaw modulo
pi decides contact). Edges join the 8 neighbouring cells at one heading and the two neighbouring
headings at one cell. Moving along an edge, no point of the body strays farther than ``slack``
from where it is at the nearer end: half the longest step (res sqrt 2 / 2 for a diagonal,
R theta_step / 2 for a turn, R the circumscribed radius). Clearance to a set is 1-Lipschitz in the
body's points, so a route of nodes that each keep ``clearance + slack`` keeps ``clearance`` all
along its continuous motion.

Solids come in groups of one shape standing at marked cell centres (:class:`Solids`), each with
its distance to the rectangle at a lattice offset: exact for the clutter generator's posts and
boxes, a lower bound for any solid material somewhere in a cell (:func:`cell_solids`, the
raster of an arbitrary world, off by at most res / sqrt 2). Per heading, the offsets closer than
``clearance + slack`` form a kernel, correlated with the group's raster to mark the blocked cells. The
proof is sound: a route found keeps at least ``clearance`` [m] all along; it may miss routes
that keep less than ``clearance + slack`` (plus the raster's bound).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy import fft as sp_fft
from scipy import ndimage
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from shared.footprint import Footprint

# The four "forward" neighbour offsets (di, dj); with their opposites they are the 8-neighbourhood.
_FORWARD = ((0, 1), (1, -1), (1, 0), (1, 1))
STAMP_MAX = 400  # solids of a group up to which stamping the kernel beats an FFT correlation
TURN_COST_M = 1e-3  # [m] cost of one heading step: breaks ties towards fewer turns, not a length


class CspaceError(ValueError):
    """A pose off the raster, or a raster that does not fit the footprint."""


@dataclass(frozen=True)
class Lattice:
    """A square raster over ``bounds`` = (xmin, ymin, xmax, ymax) [m]; cell (i, j) is row y, column x."""

    origin: tuple[float, float]  # [m] lower-left corner of cell (0, 0)
    res: float  # [m]
    shape: tuple[int, int]  # (rows, columns)

    @staticmethod
    def over(bounds: tuple[float, float, float, float], res: float) -> Lattice:
        xmin, ymin, xmax, ymax = bounds
        if not (res > 0.0 and xmax > xmin and ymax > ymin):
            raise CspaceError(f"lattice needs res > 0 and non-empty bounds, got {res!r}, {bounds!r}")
        shape = (max(1, math.ceil((ymax - ymin) / res - 1e-9)), max(1, math.ceil((xmax - xmin) / res - 1e-9)))
        return Lattice((float(xmin), float(ymin)), float(res), shape)

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centre x of each column (W,) and y of each row (H,) [m]."""
        xs = self.origin[0] + (np.arange(self.shape[1]) + 0.5) * self.res
        ys = self.origin[1] + (np.arange(self.shape[0]) + 0.5) * self.res
        return xs, ys

    def cell(self, x: float, y: float) -> tuple[int, int] | None:
        i = math.floor((y - self.origin[1]) / self.res)
        j = math.floor((x - self.origin[0]) / self.res)
        return (i, j) if 0 <= i < self.shape[0] and 0 <= j < self.shape[1] else None

    def centre(self, i: int, j: int) -> tuple[float, float]:
        return (self.origin[0] + (j + 0.5) * self.res, self.origin[1] + (i + 0.5) * self.res)


@dataclass(frozen=True)
class PoseRoute:
    """A route of lattice poses (K, 3) [m, m, rad] and its length (translation only) [m]."""

    poses: np.ndarray
    length_m: float


@dataclass(frozen=True)
class Solids:
    """Solids of one shape standing at marked cell centres, and their exact distance to the body.

    ``distance(footprint, yaw, offsets)`` is the signed distance (n,) [m] from the bare rectangle
    at the origin with ``yaw`` to the solid centred at each offset (n, 2) [m]: exact, or a lower
    bound (never more than the truth, so the proof stays sound).
    """

    at: np.ndarray  # (H, W) bool
    distance: Callable[[Footprint, float, np.ndarray], np.ndarray]
    radius_m: float  # [m] no point of a solid lies farther than this from its centre


def cell_solids(material: np.ndarray, res: float) -> Solids:
    """Any solid material somewhere in each marked cell: within res / sqrt 2 of its centre."""
    slack = res / math.sqrt(2.0)
    return Solids(material, lambda fp, yaw, v: fp.distance((0.0, 0.0, yaw), v) - slack, slack)


def _convolved_same(image: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """``scipy.signal.fftconvolve(image, kernel, mode="same")`` by ``scipy.fft`` itself: the sums of
    0/1 stamps are whole numbers, so a threshold of 0.5 reads them the same. (scipy.signal takes
    about 0.5 s of CPU to import, paid by each sim on its first episode's reference route.)"""
    full = [a + b - 1 for a, b in zip(image.shape, kernel.shape, strict=True)]
    shape = [sp_fft.next_fast_len(n, real=True) for n in full]
    product = sp_fft.rfft2(image, shape) * sp_fft.rfft2(kernel, shape)
    convolved = sp_fft.irfft2(product, shape)
    top, left = ((n - m) // 2 for n, m in zip(full, image.shape, strict=True))
    return convolved[top : top + image.shape[0], left : left + image.shape[1]]


class Cspace:
    """Free poses of ``footprint`` keeping ``clearance_m`` from ``solids`` (and inside ``inside``).

    ``inside`` (optional) gives, for poses (m, 3), the signed distance [m] of the rectangle to
    solids kept analytically (a corridor's straight walls).
    """

    def __init__(
        self,
        lattice: Lattice,
        solids: Sequence[Solids],
        footprint: Footprint,
        clearance_m: float,
        headings: int,
        inside: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        if any(s.at.shape != lattice.shape for s in solids):
            raise CspaceError(f"a solids raster does not match the lattice {lattice.shape}")
        if headings < 1 or clearance_m < 0.0:
            raise CspaceError(f"need headings >= 1 and clearance >= 0, got {headings}, {clearance_m}")
        self.lattice = lattice
        self.footprint = footprint
        self.clearance_m = float(clearance_m)
        self.headings = int(headings)
        self.theta_step = math.pi / headings
        res = lattice.res
        r_circ = footprint.circumscribed_radius_m
        self.slack_m = max(res * math.sqrt(2.0) / 2.0, r_circ * self.theta_step / 2.0 if headings > 1 else 0.0)
        self.node_clearance_m = self.clearance_m + self.slack_m
        free = np.ones((headings, *lattice.shape), dtype=bool)
        xs, ys = lattice.centres()
        gx, gy = np.meshgrid(xs, ys)
        for k in range(headings):
            for group in solids:
                free[k] &= self._clear_of(k, group)
            if inside is not None:
                poses = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, k * self.theta_step)]
                free[k] &= (inside(poses) >= self.node_clearance_m).reshape(lattice.shape)
        self.free = free  # (K, H, W)

    def _clear_of(self, k: int, group: Solids) -> np.ndarray:
        """Cells where the rectangle at heading k is at least node_clearance_m from every solid of ``group``."""
        if not group.at.any():
            return np.ones(self.lattice.shape, dtype=bool)
        res = self.lattice.res
        reach = math.ceil((self.footprint.circumscribed_radius_m + self.node_clearance_m + group.radius_m) / res) + 1
        offsets = np.arange(-reach, reach + 1) * res
        vx, vy = np.meshgrid(offsets, offsets)  # kernel[a, b]: offset (dy = offsets[a], dx = offsets[b])
        d = group.distance(self.footprint, k * self.theta_step, np.c_[vx.ravel(), vy.ravel()])
        kernel = (d < self.node_clearance_m).reshape(vx.shape)
        edge = np.r_[kernel[0], kernel[-1], kernel[:, 0], kernel[:, -1]]
        if edge.any():
            raise CspaceError("solid distance kernel reaches past the footprint's circumscribed reach")
        # p is blocked when a solid stands at p + v for a kernel offset v: a correlation of the raster with
        # the kernel, stamped around each of a few solids, by FFT for many
        stamp = kernel[::-1, ::-1]
        cells = np.nonzero(group.at)
        if cells[0].size > STAMP_MAX:
            return _convolved_same(group.at.astype(float), stamp.astype(float)) < 0.5
        h, w = self.lattice.shape
        blocked = np.zeros((h + 2 * reach, w + 2 * reach), dtype=bool)  # padded by the kernel's reach
        for i, j in zip(*cells, strict=True):
            blocked[i : i + 2 * reach + 1, j : j + 2 * reach + 1] |= stamp
        return ~blocked[reach : reach + h, reach : reach + w]

    # --- poses and nodes --------------------------------------------------------------------------

    def heading_index(self, yaw: float) -> int:
        return int(round((yaw % math.pi) / self.theta_step)) % self.headings

    def is_free(self, x: float, y: float, yaw: float) -> bool:
        cell = self.lattice.cell(x, y)
        return cell is not None and bool(self.free[(self.heading_index(yaw), *cell)])

    def _node(self, k: int, i: int, j: int) -> int:
        h, w = self.lattice.shape
        return (k * h + i) * w + j

    def _unravel(self, node: int) -> tuple[int, int, int]:
        h, w = self.lattice.shape
        k, rest = divmod(int(node), h * w)
        i, j = divmod(rest, w)
        return k, i, j

    def nearest_free(self, x: float, y: float, yaw: float | None, within_m: float) -> tuple[int, int, int] | None:
        """The free node nearest (x, y) (then nearest in heading), within ``within_m`` [m]; None if none."""
        xs, ys = self.lattice.centres()
        near_x = np.flatnonzero(np.abs(xs - x) <= within_m + self.lattice.res)
        near_y = np.flatnonzero(np.abs(ys - y) <= within_m + self.lattice.res)
        if near_x.size == 0 or near_y.size == 0:
            return None
        sub = self.free[:, near_y[0] : near_y[-1] + 1, near_x[0] : near_x[-1] + 1]
        k, i, j = np.nonzero(sub)
        if k.size == 0:
            return None
        i, j = i + near_y[0], j + near_x[0]
        dist = np.hypot(xs[j] - x, ys[i] - y)
        turn = (
            np.zeros_like(dist)
            if yaw is None
            else np.minimum(
                (k - self.heading_index(yaw)) % self.headings, (self.heading_index(yaw) - k) % self.headings
            )
        )
        order = np.lexsort((turn, np.round(dist, 9)))
        best = int(order[0])
        if dist[best] > within_m:
            return None
        return int(k[best]), int(i[best]), int(j[best])

    # --- graph search -------------------------------------------------------------------------------

    @cached_property
    def _graph(self) -> csr_matrix:
        """Undirected edges between free nodes: translations (length) and turns (TURN_COST_M)."""
        free = self.free
        kk, hh, ww = free.shape
        index = np.arange(kk * hh * ww).reshape(free.shape)
        rows, cols, weights = [], [], []
        for di, dj in _FORWARD:
            a = free[:, max(0, -di) : hh - max(0, di), max(0, -dj) : ww - max(0, dj)]
            b = free[:, max(0, di) : hh + min(0, di), max(0, dj) : ww + min(0, dj)]
            both = a & b
            ia = index[:, max(0, -di) : hh - max(0, di), max(0, -dj) : ww - max(0, dj)][both]
            ib = index[:, max(0, di) : hh + min(0, di), max(0, dj) : ww + min(0, dj)][both]
            rows.append(ia)
            cols.append(ib)
            weights.append(np.full(ia.size, self.lattice.res * math.hypot(di, dj)))
        if kk > 1:
            nxt = np.roll(free, -1, axis=0)
            both = free & nxt
            rows.append(index[both])
            cols.append(np.roll(index, -1, axis=0)[both])
            weights.append(np.full(rows[-1].size, TURN_COST_M))
        n = kk * hh * ww
        r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
        return coo_matrix((w, (r, c)), shape=(n, n)).tocsr()

    def _endpoints(
        self, start: tuple[float, float, float], goal: tuple[float, float], snap_m: float
    ) -> tuple[tuple[int, int, int], tuple[int, int]] | None:
        """The start node and the goal cell; None when either is off the lattice or not free."""
        start_cell, target_cell = self.lattice.cell(start[0], start[1]), self.lattice.cell(goal[0], goal[1])
        source = None if start_cell is None else (self.heading_index(start[2]), *start_cell)
        if snap_m > 0.0:
            source = self.nearest_free(start[0], start[1], start[2], snap_m)
            snapped = self.nearest_free(goal[0], goal[1], None, snap_m)
            target_cell = None if snapped is None else (snapped[1], snapped[2])
        if (
            source is None
            or target_cell is None
            or not self.free[source]
            or not self.free[:, target_cell[0], target_cell[1]].any()
        ):
            return None
        return source, target_cell

    def connected(self, start: tuple[float, float, float], goal: tuple[float, float], snap_m: float = 0.0) -> bool:
        """Whether a free route joins the start pose and the goal cell (connected components, no search)."""
        ends = self._endpoints(start, goal, snap_m)
        if ends is None:
            return False
        structure = np.zeros((3, 3, 3), dtype=bool)
        structure[1] = True  # the 8 neighbours at one heading
        structure[0, 1, 1] = structure[2, 1, 1] = True  # the two neighbouring headings
        labels, _ = ndimage.label(self.free, structure=structure)
        if self.headings > 1:  # the last heading turns into the first: join their labels
            both = self.free[0] & self.free[-1]
            pairs = np.unique(np.c_[labels[0][both], labels[-1][both]], axis=0)
            if len(pairs):
                n = int(labels.max()) + 1
                graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
                _, component = connected_components(graph, directed=False)
                labels = component[labels]
        (k, i, j), (gi, gj) = ends
        return bool(np.isin(labels[:, gi, gj][self.free[:, gi, gj]], labels[k, i, j]).any())

    def route(
        self, start: tuple[float, float, float], goal: tuple[float, float], snap_m: float = 0.0
    ) -> PoseRoute | None:
        """The shortest free route from the start pose to the goal cell (any heading); None if none.

        ``snap_m`` > 0 lets a blocked start or goal move to the nearest free node within that
        distance [m] (a task whose start hugs a wall); 0 demands the poses themselves be free.
        """
        ends = self._endpoints(start, goal, snap_m)
        if ends is None:
            return None
        source, target_cell = ends
        dist, pred = dijkstra(self._graph, directed=False, indices=self._node(*source), return_predecessors=True)
        targets = [self._node(k, *target_cell) for k in range(self.headings)]
        best = min(targets, key=lambda t: dist[t])
        if not math.isfinite(dist[best]):
            return None
        nodes = [best]
        while nodes[-1] != self._node(*source):
            nodes.append(int(pred[nodes[-1]]))
        return self._poses(nodes[::-1], start[2])

    def _poses(self, nodes: list[int], yaw0: float) -> PoseRoute:
        poses = []
        yaw = yaw0
        for node in nodes:
            k, i, j = self._unravel(node)
            x, y = self.lattice.centre(i, j)
            target = k * self.theta_step
            yaw = yaw + math.remainder(target - yaw, math.pi)  # unwrapped: the body turns the short way
            poses.append((x, y, yaw))
        arr = np.asarray(poses, dtype=float).reshape(-1, 3)
        length = float(np.linalg.norm(np.diff(arr[:, :2], axis=0), axis=1).sum()) if len(arr) > 1 else 0.0
        return PoseRoute(arr, length)
