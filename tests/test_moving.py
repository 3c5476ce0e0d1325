"""shared.moving: moving returns found and measured on synthetic scans cast by brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from shared.footprint import Footprint
from shared.moving import (
    FreeSpace,
    MoverParams,
    Movers,
    MoverTracker,
    ScanTracker,
    _linked_components,
    clusters,
    sensor_position,
)
from shared.params import GridParams

SCAN_DT = 0.1  # [s]


def cast(
    viewpoint: tuple[float, float],
    discs: list[tuple[float, float, float]],
    segments: list[tuple[float, float, float, float]],
    rng: np.random.Generator,
    noise_m: float = 0.02,
    rays: int = 180,
    rings: int = 4,
    max_range_m: float = 8.0,
) -> np.ndarray:
    """A 2-D LiDAR scan: ``rings`` turns of ``rays`` rays each at a random offset (a non-repetitive
    pattern), the nearest hit of each ray on discs (cx, cy, r) and segments (x0, y0, x1, y1), with
    Gaussian range noise. Every ray against every solid: brute force."""
    ox, oy = viewpoint
    angles = (np.arange(rays)[None, :] + rng.random((rings, 1))).reshape(-1) * (2.0 * math.pi / rays)
    dx, dy = np.cos(angles), np.sin(angles)
    best = np.full(len(angles), np.inf)
    for cx, cy, r in discs:
        fx, fy = ox - cx, oy - cy
        b = fx * dx + fy * dy
        c = fx * fx + fy * fy - r * r
        disc = b * b - c
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        best = np.where((disc >= 0.0) & (t > 0.0), np.minimum(best, t), best)
    for x0, y0, x1, y1 in segments:
        ex, ey = x1 - x0, y1 - y0
        denom = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((x0 - ox) * ey - (y0 - oy) * ex) / denom
            s = ((x0 - ox) * dy - (y0 - oy) * dx) / denom
        hit = (np.abs(denom) > 1e-12) & (t > 0.0) & (s >= 0.0) & (s <= 1.0)
        best = np.where(hit, np.minimum(best, t), best)
    keep = best <= max_range_m
    ranges = best[keep] + rng.normal(0.0, noise_m, int(keep.sum()))
    return np.column_stack([ox + ranges * dx[keep], oy + ranges * dy[keep]])


def feed(tracker: MoverTracker, t: float, viewpoint: tuple[float, float], *solids: object, **options: float) -> Movers:
    """One scan cast from ``viewpoint`` at time ``t`` [s], given to the tracker."""
    return tracker.update(cast(viewpoint, *solids, **options), t, viewpoint)  # type: ignore[arg-type]


Disc = tuple[float, float, float]
Segment = tuple[float, float, float, float]


def static_field(rng: np.random.Generator) -> tuple[list[Disc], list[Segment]]:
    """Thin posts and box-sized discs in a walled room (walls far longer than any tracked cluster)."""
    xs, ys, rs = rng.uniform(-4, 4, 25), rng.uniform(-3, 3, 25), rng.uniform(0.03, 0.3, 25)
    posts = [(float(x), float(y), float(r)) for x, y, r in zip(xs, ys, rs, strict=True)]
    posts = [p for p in posts if math.hypot(p[0], p[1]) > 0.8 and abs(p[1]) > 0.6]  # keep the drive line free
    walls = [(-5.0, -4.0, 5.0, -4.0), (5.0, -4.0, 5.0, 4.0), (5.0, 4.0, -5.0, 4.0), (-5.0, 4.0, -5.0, -4.0)]
    return posts, [*walls, (1.0, 1.5, 1.0, 3.5)]


@pytest.mark.parametrize("seed", range(6))
def test_static_field_with_noise_and_a_moving_viewpoint_has_no_movers(seed: int) -> None:
    rng = np.random.default_rng(seed)
    posts, walls = static_field(rng)
    tracker = MoverTracker()
    for k in range(40):  # the robot drives along y = 0 at 1 m/s
        movers = feed(tracker, k * SCAN_DT, (-4.0 + 0.1 * k, 0.0), posts, walls, rng, noise_m=0.02)
        assert movers.empty, f"scan {k}: {movers.clusters} static clusters read as moving"


@pytest.mark.parametrize(("speed", "heading"), [(1.0, math.pi / 2), (1.0, 2.0), (0.6, -1.2), (1.2, math.pi)])
def test_a_disc_moving_is_found_with_its_velocity(speed: float, heading: float) -> None:
    rng = np.random.default_rng(7)
    posts, walls = static_field(rng)
    velocity = speed * np.array([math.cos(heading), math.sin(heading)])
    start = np.array([0.5, 0.0]) - velocity * 1.0  # passes (0.5, 0) at t = 1 s
    tracker = MoverTracker()
    found: list[Movers] = []
    for k in range(20):
        t = k * SCAN_DT
        centre = start + velocity * t
        movers = feed(tracker, t, (-2.0, -0.3), [*posts, (*centre, 0.25)], walls, rng)
        if k < max(tracker.params.steps, tracker.params.free_lag):
            assert movers.empty, "no velocity before steps + 1 scans, no free space before free_lag"
        elif not movers.empty:
            found.append(movers)
            assert movers.clusters == 1, f"scan {k}: {movers.clusters} moving clusters"
            assert np.all(np.hypot(*(movers.points - centre).T) <= 0.25 + 0.1), "only the disc's returns move"
            assert np.allclose(movers.velocities, movers.velocities[0])
            error = np.hypot(*(movers.velocities[0] - velocity))
            assert error <= 0.25 * speed + 0.1, f"scan {k}: velocity {movers.velocities[0]} for {velocity}"
    # it passes posts and walls on its way (merged with one, it is no small cluster for a while)
    assert len(found) >= 8, f"found in {len(found)} of 14 scans"
    predicted = found[-1].at(0.5)
    assert np.allclose(predicted, found[-1].points + 0.5 * found[-1].velocities)
    assert found[-1].at(np.array([0.0, 10.0])).shape == (2, len(found[-1].points), 2)
    assert np.allclose(found[-1].at(10.0), found[-1].at(found[-1].predict_max_s)), "the prediction is capped"


def test_a_box_that_appears_and_stands_is_static() -> None:
    rng = np.random.default_rng(3)
    posts, walls = static_field(rng)
    tracker = MoverTracker()
    box = [(0.0, -0.8, 0.5, -0.8), (0.5, -0.8, 0.5, -1.3), (0.5, -1.3, 0.0, -1.3), (0.0, -1.3, 0.0, -0.8)]
    for k in range(20):
        extra = box if k >= 5 else []  # pops up at scan 5
        movers = feed(tracker, k * SCAN_DT, (-2.0 + 0.1 * k, 0.0), posts, walls + extra, rng)
        assert movers.empty


def test_a_stroller_below_the_speed_floor_is_static_and_one_above_it_moves() -> None:
    for speed, moves in ((0.15, False), (0.5, True)):
        rng = np.random.default_rng(11)
        tracker = MoverTracker()
        seen = 0
        for k in range(15):
            movers = feed(tracker, k * SCAN_DT, (0.0, 0.0), [(2.0, 1.0 + speed * k * SCAN_DT, 0.25)], [], rng)
            seen += movers.clusters
        assert (seen > 0) == moves, f"{speed} m/s"


def test_a_long_wall_is_never_a_cluster_and_time_going_back_restarts() -> None:
    rng = np.random.default_rng(5)
    scan = cast((0.0, 0.0), [], [(-3.0, 1.0, 3.0, 1.0)], rng)
    assert clusters(scan, MoverParams()) == []
    tracker = MoverTracker()
    for k in range(6):
        feed(tracker, k * SCAN_DT, (0.0, 0.0), [(2.0 + 1.0 * k * SCAN_DT, 1.0, 0.25)], [], rng)
    assert feed(tracker, 0.0, (0.0, 0.0), [(2.6, 1.0, 0.25)], [], rng).empty, "a new episode starts afresh"
    assert tracker.update(np.zeros((0, 2)), 0.1, (0.0, 0.0)).empty


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 100_000),
    n=st.integers(1, 500),
    decimals=st.sampled_from([None, 1, 2]),
    link=st.sampled_from([0.05, 0.1, 0.3, 1.0]),
)
def test_linked_components_are_scipy_s_on_the_kd_tree_pairs(
    seed: int, n: int, decimals: int | None, link: float
) -> None:
    """The labels of the single linkage are scipy's connected components of the pairs within
    ``link`` (``cKDTree.query_pairs``, inclusive), numbered the same way; rounded coordinates put
    many pairs exactly ``link`` apart."""
    rng = np.random.default_rng(seed)
    points = rng.normal(0.0, rng.uniform(0.1, 5.0), (n, 2))
    if decimals is not None:
        points = points.round(decimals)
    pairs = cKDTree(points).query_pairs(link, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    assert np.array_equal(_linked_components(points, link), connected_components(graph, directed=False)[1])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 100_000), n=st.integers(1, 2500), decimals=st.sampled_from([None, 1, 2]))
def test_clusters_are_those_of_unique_cells_and_scipy_components(seed: int, n: int, decimals: int | None) -> None:
    """Each candidate cluster, in order, is a component of scipy's connected components over the
    KD-tree pairs of the cells' first returns (np.unique of the cells, in its order): its cells,
    the indices of its returns ascending, and their mean, to the last bit."""
    params = MoverParams()
    rng = np.random.default_rng(seed)
    points = rng.normal(0.0, rng.uniform(0.2, 6.0), (n, 2))
    points = points.round(decimals) if decimals is not None else points
    cells = np.floor(points / params.voxel_m).astype(np.int64)
    _, first, inverse = np.unique(cells, axis=0, return_index=True, return_inverse=True)
    seeds = points[first]
    pairs = cKDTree(seeds).query_pairs(params.link_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(seeds), len(seeds)))
    labels = connected_components(graph, directed=False)[1]
    expected = []
    for label in range(labels.max() + 1):
        cell_xy = seeds[labels == label]
        extent = math.hypot(*(cell_xy.max(axis=0) - cell_xy.min(axis=0)))
        if len(cell_xy) >= params.min_cells and extent < params.max_extent_m:
            expected.append((cell_xy.mean(axis=0), cell_xy, np.flatnonzero(labels[inverse.reshape(-1)] == label)))
    found = clusters(points, params)
    assert len(found) == len(expected)
    for cluster, (centroid, cell_xy, members) in zip(found, expected, strict=True):
        assert cluster.cells.tobytes() == cell_xy.tobytes() and cluster.centroid.tobytes() == centroid.tobytes()
        assert np.array_equal(cluster.members, members)


def test_free_space_keeps_the_nearest_return_of_each_bearing_bin() -> None:
    """Per bin of the bearing from the viewpoint (numpy's arctan2, wrapped), the nearest return's
    np.hypot distance, inf where none; a point short of it by the margin in every bin of its
    window is free, one beyond it is not."""
    params = MoverParams()
    rng = np.random.default_rng(3)
    xy, viewpoint = rng.normal(0.0, 4.0, (3000, 2)), np.array([0.4, -0.2])
    offset = xy - viewpoint
    bins = int(math.ceil(2.0 * math.pi / params.bearing_bin_rad))
    bearing = (np.mod(np.arctan2(offset[:, 1], offset[:, 0]), 2.0 * math.pi) / params.bearing_bin_rad).astype(np.intp)
    nearest = np.full(bins, np.inf)
    np.minimum.at(nearest, np.minimum(bearing, bins - 1), np.hypot(offset[:, 0], offset[:, 1]))
    seen = FreeSpace(xy, viewpoint, params)
    assert seen.nearest.tobytes() == nearest.tobytes()
    ahead = viewpoint + np.array([[0.05, 0.0]])  # nearer than any return in its bearing
    behind = viewpoint + 20.0 * np.array([[1.0, 0.0]])
    assert seen.free(ahead).tolist() == [True] and seen.free(behind).tolist() == [False]


def test_linked_components_of_points_far_apart_are_judged_by_distance() -> None:
    """Coordinates near the float range (beyond any bucket index): still only the close pairs join."""
    points = np.array([[1e308, 0.0], [-1e308, 0.0], [0.0, 0.0], [0.2, 0.0], [5e307, 1e308], [1e308, 0.1]])
    assert _linked_components(points, 0.3).tolist() == [0, 1, 2, 2, 3, 0]
    assert _linked_components(np.zeros((0, 2)), 0.3).tolist() == []


def test_movers_ahead_hold_the_stretch_each_return_walks() -> None:
    # Each return, and where it will be every 0.25 s up to the lead, with its own velocity, as
    # written out one by one; the prediction of the copies is the original's, shifted.
    points = np.array([[0.0, 0.0], [1.0, 2.0]])
    velocities = np.array([[1.0, 0.0], [0.0, -0.5]])
    movers = Movers(points, velocities, predict_max_s=2.0, clusters=2)
    ahead = movers.ahead(1.0)
    expected = [p + v * lead for lead in (0.0, 0.25, 0.5, 0.75, 1.0) for p, v in zip(points, velocities, strict=True)]
    np.testing.assert_allclose(ahead.points, expected)
    np.testing.assert_array_equal(ahead.velocities, np.tile(velocities, (5, 1)))
    assert (ahead.clusters, ahead.predict_max_s) == (2, 2.0)
    np.testing.assert_allclose(ahead.at(3.0)[:2], movers.at(3.0))
    assert movers.ahead(0.0) is movers and Movers.none().ahead(1.0).empty


def test_params_are_checked() -> None:
    with pytest.raises(ValueError, match="min_speed_mps"):
        MoverParams(min_speed_mps=0.0)
    with pytest.raises(ValueError, match="steps"):
        MoverParams(steps=0)


def test_scan_tracker_tracks_each_cloud_once_and_leaves_the_robots_own_returns_static() -> None:
    """The walker is found through ``ScanTracker`` as through ``MoverTracker``; the same cloud
    given twice is tracked once (a second update would read it as a scan 0 s later and restart
    the tracks); returns inside the body's rectangle never reach the tracker."""
    rng = np.random.default_rng(7)
    posts, walls = static_field(rng)
    footprint, grid = Footprint(0.70, 0.31, 0.05), GridParams()
    velocity = np.array([0.0, 1.0])
    scans, plain = ScanTracker(), MoverTracker()
    pose = (-2.0, -0.3, 0.0)
    for k in range(20):
        centre = np.array([0.5, -1.0]) + velocity * k * SCAN_DT
        xy = cast((pose[0], pose[1]), [*posts, (*centre, 0.25)], walls, rng)
        own = np.array([[pose[0] + 0.2, pose[1]], [pose[0] - 0.2, pose[1] + 0.1]])  # on the body
        cloud = np.column_stack([np.vstack([xy, own]), np.full(len(xy) + 2, 0.3)])
        assert scans.see(cloud, cloud, pose, k * SCAN_DT, grid, footprint)
        assert not scans.see(cloud, cloud, pose, k * SCAN_DT, grid, footprint), "the same cloud is tracked once"
        latest = scans.latest
        assert not latest.moving[-2:].any() and len(latest.points) == len(cloud)
        assert len(latest.static) == len(cloud) - int(latest.moving.sum())
        plain_movers = plain.update(xy, k * SCAN_DT, sensor_position(pose))
        assert latest.movers.clusters == plain_movers.clusters
    assert latest.movers.clusters == 1
    scans.reset()
    assert scans.latest.movers.empty and scans.see(cloud, cloud, pose, 0.0, grid, footprint)
