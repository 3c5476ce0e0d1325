"""Occupancy grid: cloud filter, geometry, KD-tree distances against brute force, thin walls."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy import ndimage
from scipy.spatial import cKDTree
from scipy.special import ndtr

from services.mapper.grid import RecentReturns, build_grid, densify, k_nearest, nearest_return_distance
from services.planner.astar import astar
from shared.grid import OccupancyGrid, distance_from_occupancy, filter_cloud, grid_cell_centers, occupancy_from_distance
from shared.params import GridParams
from shared.visibility import visible_cells

PARAMS = GridParams()
NO_BRIDGES = GridParams(bridge_gap_m=0.0, bridge_max_m=0.0)  # the raw eq. 6 mapping, returns as they are


def brute_force_distance(centers: np.ndarray, points: np.ndarray) -> np.ndarray:
    return np.sqrt(((centers[:, None, :] - points[None, :, :]) ** 2).sum(axis=2)).min(axis=1)


def wall_points(angle: float, offset: float, thickness: float = 0.1, spacing: float = 0.02) -> np.ndarray:
    """Dense returns filling a straight wall strip through the grid (direction ``angle``)."""
    along = np.arange(-8.0, 8.0, spacing)
    across = np.linspace(-thickness / 2, thickness / 2, 3)
    u = np.array([math.cos(angle), math.sin(angle)])
    n = np.array([-u[1], u[0]])
    a, c = np.meshgrid(along, across)
    xy = a.ravel()[:, None] * u + (c.ravel() + offset)[:, None] * n
    return np.column_stack([xy, np.full(len(xy), 0.5)])


def sides_of_wall(grid: OccupancyGrid, angle: float, offset: float) -> tuple[np.ndarray, np.ndarray]:
    ny, nx = grid.shape
    cols, rows = np.meshgrid(np.arange(nx), np.arange(ny))
    centers = grid.cell_centers(np.column_stack([cols.ravel(), rows.ravel()])).reshape(ny, nx, 2)
    signed = centers @ np.array([-math.sin(angle), math.cos(angle)]) - offset
    return signed > 0.5, signed < -0.5


def test_filter_cloud_drops_bad_ground_high_body_and_far_returns() -> None:
    robot = (1.0, 2.0)
    points = np.array(
        [
            [3.0, 2.0, 0.5],  # kept
            [3.0, 2.0, 0.15],  # low obstacle: kept
            [np.nan, 2.0, 0.5],
            [3.0, np.inf, 0.5],
            [3.0, 2.0, 0.01],  # ground
            [3.0, 2.0, 2.0],  # overhead
            [1.1, 2.1, 0.5],  # the robot's body
            [20.0, 2.0, 0.5],  # beyond max range
        ]
    )
    kept = filter_cloud(points, robot, PARAMS)
    np.testing.assert_array_equal(kept, points[:2])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 100_000), n=st.integers(0, 3000), float32=st.booleans())
def test_filter_cloud_equals_numpy_masks(seed: int, n: int, float32: bool) -> None:
    """The compiled filter keeps the rows that numpy's masks keep (finite, in the height band,
    np.hypot's horizontal distance within [self radius, max range]), in order, as float64."""
    rng = np.random.default_rng(seed)
    cloud = rng.normal(0.0, rng.uniform(0.2, 10.0), (n, 3))
    cloud[rng.integers(0, n, n // 8) if n else []] = rng.choice([np.nan, np.inf, -np.inf])
    cloud = cloud.astype(np.float32) if float32 else cloud
    robot = tuple(rng.normal(0.0, 1.0, 2))
    reference = np.asarray(cloud, dtype=np.float64)
    reference = reference[np.isfinite(reference).all(axis=1)]
    horizontal = np.hypot(reference[:, 0] - robot[0], reference[:, 1] - robot[1])
    z = reference[:, 2]
    keep = (z >= PARAMS.ground_z_m) & (z <= PARAMS.max_z_m)
    keep &= (horizontal >= PARAMS.self_radius_m) & (horizontal <= PARAMS.max_range_m)
    kept = filter_cloud(cloud, robot, PARAMS)
    assert kept.dtype == np.float64 and kept.flags.c_contiguous
    assert kept.tobytes() == reference[keep].tobytes()


@pytest.mark.parametrize("bad", [np.zeros((4, 2)), np.zeros(3), np.zeros((2, 3, 1))])
def test_filter_cloud_rejects_wrong_shapes(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="shape"):
        filter_cloud(bad, (0.0, 0.0), PARAMS)


def test_build_grid_rejects_non_finite_points() -> None:
    with pytest.raises(ValueError, match="filter_cloud"):
        build_grid(np.array([[np.nan, 0.0, 0.5]]), (0.0, 0.0), PARAMS)


@pytest.mark.parametrize("center", [(0.0, 0.0), (0.37, -1.12), (12.6, 3.05), (-7.8, -0.124)])
def test_grid_is_snapped_square_and_centred(center: tuple[float, float]) -> None:
    grid = build_grid(np.zeros((0, 3)), center, PARAMS)
    res = PARAMS.resolution_m
    side = round(2 * PARAMS.half_width_m / res)
    assert grid.shape == (side, side)
    for value in grid.origin_xy:
        assert math.isclose(value / res, round(value / res), abs_tol=1e-9)
    x_min, y_min, x_max, y_max = grid.bounds
    assert abs((x_min + x_max) / 2 - center[0]) <= res / 2 + 1e-9
    assert abs((y_min + y_max) / 2 - center[1]) <= res / 2 + 1e-9
    assert grid.contains(center)
    cell = grid.world_to_cell(center)
    assert grid.in_bounds(cell)
    cx, cy = grid.cell_to_world(cell)
    assert cx == pytest.approx(grid.origin_xy[0] + (cell[0] + 0.5) * res)
    assert cy == pytest.approx(grid.origin_xy[1] + (cell[1] + 0.5) * res)
    assert abs(cx - center[0]) <= res / 2 + 1e-9 and abs(cy - center[1]) <= res / 2 + 1e-9
    assert np.all(grid.prob == 0.0)


def test_world_cell_round_trip_and_edges() -> None:
    grid = build_grid(np.zeros((0, 3)), (0.0, 0.0), PARAMS)
    x_min, y_min, x_max, y_max = grid.bounds
    assert grid.contains((x_min, y_min)) and not grid.contains((x_max, 0.0)) and not grid.contains((0.0, y_max))
    for cell in [(0, 0), (39, 0), (17, 23), (39, 39)]:
        assert grid.world_to_cell(grid.cell_to_world(cell)) == cell
    assert not grid.in_bounds(grid.world_to_cell((x_max + 0.01, 0.0)))
    with pytest.raises(ValueError, match="finite"):
        grid.contains((math.nan, 0.0))
    with pytest.raises(ValueError):
        grid.prob[0, 0] = 1.0  # read-only


@pytest.mark.parametrize("bound", [0.05, 0.605, 2.0])
def test_nearest_return_distance_equals_a_kdtree(bound: float) -> None:
    """The compiled per-point loop gives scipy's KD-tree distances from every centre, bit for bit,
    inf at and past the bound; points off the grid still count for the cells near them."""
    rng = np.random.default_rng(3)
    origin, resolution, n = (-5.0, -4.9), 0.1, 100
    points = rng.uniform((-6.0, -6.0), (6.0, 1.0), size=(700, 2))  # the grid's top rows 4 m from any
    index = np.arange(n)
    ix, iy = np.meshgrid(index, index)
    centers = grid_cell_centers(origin, resolution, np.column_stack([ix.ravel(), iy.ravel()]))
    expected, _ = cKDTree(points).query(centers, k=1, distance_upper_bound=bound)
    got = nearest_return_distance(origin, resolution, n, points, bound)
    np.testing.assert_array_equal(got, expected)
    assert np.isfinite(got).any() and np.isinf(got).any()
    np.testing.assert_allclose(
        got[np.isfinite(got)], brute_force_distance(centers, points)[np.isfinite(got)], atol=1e-12
    )
    assert np.all(np.isinf(nearest_return_distance(origin, resolution, n, np.zeros((0, 2)), bound)))
    for bad in (math.inf, math.nan, 0.0):
        with pytest.raises(ValueError, match="upper_bound"):
            nearest_return_distance(origin, resolution, n, points, bad)


@pytest.mark.parametrize(
    ("spread", "k", "reach"),
    [((6.0, 4.0), 5, 1.2), ((6.0, 4.0), 1, 0.3), ((0.5, 0.5), 5, 1.2), ((3000.0, 2.0), 3, 0.7), ((6.0, 4.0), 8, 0.05)],
)
def test_k_nearest_equals_a_kdtree(spread: tuple[float, float], k: int, reach: float) -> None:
    """The compiled square search gives scipy's KD-tree neighbours: the same distances bit for bit,
    inf and n past the reach, the same indices (the points have no equal distances); a cloud
    far wider than the reach (3 km) takes coarser squares, not a table of millions."""
    rng = np.random.default_rng(11)
    lone = np.column_stack([np.arange(5) * 10.0 + 40.0, np.full(5, -30.0)])  # fewer than k neighbours
    points = np.vstack([rng.uniform((0.0, 0.0), spread, size=(900, 2)), rng.normal(2.0, 0.05, size=(100, 2)), lone])
    distance, index = k_nearest(points, k, reach)
    expected_distance, expected_index = cKDTree(points).query(points, k=k, distance_upper_bound=reach)
    expected_distance = expected_distance.reshape(len(points), k)
    np.testing.assert_array_equal(distance, expected_distance)
    np.testing.assert_array_equal(index, np.asarray(expected_index).reshape(len(points), k))
    assert np.isfinite(distance[:, -1]).any() and np.isinf(distance[:, -1]).any() == (k > 1)  # k = 1: itself
    empty_distance, empty_index = k_nearest(np.zeros((0, 2)), k, reach)
    assert empty_distance.shape == empty_index.shape == (0, k)
    for bad_k, bad_reach in ((0, reach), (k, math.inf), (k, 0.0), (k, math.nan)):
        with pytest.raises(ValueError, match="k_nearest"):
            k_nearest(points, bad_k, bad_reach)
    with pytest.raises(ValueError, match="NaN"):
        k_nearest(np.array([[0.0, math.nan]]), k, reach)


def test_grid_probability_equals_brute_force_mapping() -> None:
    rng = np.random.default_rng(4)
    cloud = np.column_stack([rng.uniform(-6, 6, (300, 2)), rng.uniform(0.1, 1.0, 300)])
    grid = build_grid(cloud, (0.3, -0.2), NO_BRIDGES)
    ny, nx = grid.shape
    cols, rows = np.meshgrid(np.arange(nx), np.arange(ny))
    centers = grid.cell_centers(np.column_stack([cols.ravel(), rows.ravel()]))
    distance = brute_force_distance(centers, cloud[:, :2])
    contact = max(PARAMS.inflation_m, PARAMS.resolution_m / math.sqrt(2))
    expected = 2.0 * (1.0 - ndtr(np.maximum(distance - contact, 0.0) / PARAMS.sigma_m))
    np.testing.assert_allclose(grid.prob.ravel(), expected, atol=1e-6)
    assert grid.prob.dtype == np.float32


def test_occupancy_mapping_values() -> None:
    r, sigma = PARAMS.inflation_m, PARAMS.sigma_m
    p = occupancy_from_distance(np.array([0.0, r, r + sigma, r + 2 * sigma, 10.0]), PARAMS)
    np.testing.assert_allclose(p, [1.0, 1.0, 2 * (1 - ndtr(1.0)), 2 * (1 - ndtr(2.0)), 0.0], atol=1e-12)
    # The hard-obstacle radius: r + sigma * Phi^-1(1 - P_thresh / 2) = 0.2378 m with the defaults.
    edge = r + sigma * 0.7554150263604694
    below, above = occupancy_from_distance(np.array([edge - 1e-4, edge + 1e-4]), PARAMS)
    assert below >= PARAMS.p_thresh > above
    # A coarse grid never has a contact radius below half a cell diagonal.
    coarse = GridParams(resolution_m=1.0, inflation_m=0.0)
    assert occupancy_from_distance(np.array([0.7]), coarse)[0] == 1.0


def test_low_obstacle_survives_filter_and_blocks() -> None:
    xs, ys = np.meshgrid(np.linspace(1.9, 2.1, 5), np.linspace(-0.1, 0.1, 5))
    box = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.15)])  # a 0.15 m tall step
    grid = build_grid(filter_cloud(box, (0.0, 0.0), PARAMS), (0.0, 0.0), PARAMS)
    ix, iy = grid.world_to_cell((2.0, 0.0))
    assert grid.blocked[iy, ix]


@pytest.mark.parametrize("angle_deg", [0.0, 17.0, 30.0, 45.0, 60.0, 90.0, 112.0, 135.0])
@pytest.mark.parametrize("offset", [0.0, 0.06, 0.125, 0.19])
def test_thin_wall_is_a_barrier_for_8_connected_astar(angle_deg: float, offset: float) -> None:
    angle = math.radians(angle_deg)
    grid = build_grid(wall_points(angle, offset), (0.0, 0.0), PARAMS)
    left, right = sides_of_wall(grid, angle, offset)
    labels, _ = ndimage.label(~grid.blocked, structure=np.ones((3, 3)))  # 8-connected free space
    assert set(labels[left].tolist()).isdisjoint(labels[right].tolist())
    start = tuple(int(v) for v in np.argwhere(left)[0][::-1])
    goal = tuple(int(v) for v in np.argwhere(right)[-1][::-1])
    assert astar(grid, start, goal, 5.0, PARAMS.p_thresh) is None


def test_paper_mapping_as_printed_lets_astar_through_a_thin_wall() -> None:
    """Why the mapping was changed: 1 - Phi(d / sigma) blocks only cells within 6 mm of a return."""
    angle, offset = math.radians(30.0), 0.06
    grid = build_grid(wall_points(angle, offset), (0.0, 0.0), PARAMS)
    ny, nx = grid.shape
    cols, rows = np.meshgrid(np.arange(nx), np.arange(ny))
    centers = grid.cell_centers(np.column_stack([cols.ravel(), rows.ravel()]))
    distance = brute_force_distance(centers, wall_points(angle, offset)[:, :2])
    paper = (1.0 - ndtr(distance / PARAMS.sigma_m)).reshape(ny, nx).astype(np.float32)
    paper_grid = OccupancyGrid(grid.origin_xy, grid.resolution, paper, PARAMS.p_thresh)
    left, right = sides_of_wall(paper_grid, angle, offset)
    start = tuple(int(v) for v in np.argwhere(left)[0][::-1])
    goal = tuple(int(v) for v in np.argwhere(right)[-1][::-1])
    assert astar(paper_grid, start, goal, 5.0, PARAMS.p_thresh) is not None


def test_segment_cells_matches_dense_sampling() -> None:
    grid = build_grid(np.zeros((0, 3)), (0.0, 0.0), PARAMS)
    rng = np.random.default_rng(5)
    for _ in range(60):
        a, b = rng.uniform(-6.0, 6.0, 2), rng.uniform(-6.0, 6.0, 2)
        if rng.random() < 0.2:
            b[0] = a[0]  # vertical segments
        cells, lengths = grid.segment_cells(a, b)
        t = np.linspace(0.0, 1.0, 20001)
        samples = a + t[:, None] * (b - a)
        sampled = np.floor((samples - grid.origin_xy) / grid.resolution).astype(int)
        inside = np.all((sampled >= 0) & (sampled < grid.shape[0]), axis=1)
        # Every cell the dense samples visit is listed, in the same order of first visit.
        _, first = np.unique(sampled[inside], axis=0, return_index=True)
        ordered = sampled[inside][np.sort(first)]
        listed = [tuple(c) for c in cells[lengths > 1e-3]]
        assert [tuple(c) for c in ordered if tuple(c) in set(listed)] == listed
        assert {tuple(c) for c in ordered} <= {tuple(c) for c in cells}
        assert lengths.sum() == pytest.approx(inside.mean() * np.linalg.norm(b - a), abs=2e-3)


def test_densify_fills_segments_between_near_neighbours_only() -> None:
    # Returns of a grazing wall 0.6 m apart, and a lone return 1.5 m away from everything.
    wall = np.column_stack([np.arange(0.0, 3.01, 0.6), np.zeros(6)])
    lone = np.array([[1.5, 1.5]])
    dense = densify(np.vstack([wall, lone]), max_gap=0.7, step=0.1)
    # Every point of the wall segment is now within half a step of a return; the gap to the lone return is not.
    along = np.column_stack([np.linspace(0, 3, 301), np.zeros(301)])
    assert brute_force_distance(along, dense).max() <= 0.05 + 1e-9
    between = np.array([[1.5, 0.75]])
    assert brute_force_distance(between, dense)[0] > 0.7
    assert np.any(np.all(np.isclose(dense, lone), axis=1))


def test_a_grazing_wall_blocks_the_grid() -> None:
    # Returns 0.6 m apart along a wall: discs of the contact radius alone leave gaps A* would use.
    wall = np.column_stack([np.full(16, 1.0), np.arange(-4.5, 4.51, 0.6), np.full(16, 0.5)])
    thin = GridParams(inflation_m=0.15, bridge_gap_m=0.7)  # hard radius ~0.19 m: 0.6 m apart, the discs leave gaps
    for params, closed in ((thin.model_copy(update={"bridge_gap_m": 0.0, "bridge_max_m": 0.0}), False), (thin, True)):
        grid = build_grid(wall, (0.0, 0.0), params)
        column = grid.blocked[:, grid.world_to_cell((1.0, 0.0))[0]]
        inside = [grid.world_to_cell((1.0, y))[1] for y in (-4.4, 4.4)]
        assert bool(column[inside[0] : inside[1] + 1].all()) is closed


def test_far_grazing_returns_are_joined_by_bearing_but_a_door_face_on_stays_open() -> None:
    # A corridor wall at y = 0.5 seen from the origin, returns 0.8 m apart from x = 2.5 to 4.9 (grazing),
    # and a wall at x = 4 with a 1.0 m door (y in [-2.5, -1.5]) seen face-on, returns 0.1 m apart.
    grazing = np.column_stack([np.arange(2.5, 4.91, 0.8), np.full(4, 0.5)])
    door_wall = np.array(
        [[4.0, y] for y in np.arange(-4.0, -2.49, 0.1)] + [[4.0, y] for y in np.arange(-1.5, 0.01, 0.1)]
    )
    cloud = np.vstack([grazing, door_wall])
    for params, gap_closed in ((GridParams(bridge_max_m=0.0), False), (GridParams(), True)):
        grid = build_grid(cloud, (0.0, 0.0), params)
        wall_row = grid.blocked[grid.world_to_cell((0.0, 0.5))[1]]
        across = [grid.world_to_cell((x, 0.5))[0] for x in (2.6, 4.8)]
        assert bool(wall_row[across[0] : across[1] + 1].all()) is gap_closed
        assert not grid.blocked[grid.world_to_cell((4.0, -2.0))[::-1]]  # the door's centre


def test_recent_returns_keep_what_is_out_of_view_and_forget_what_a_ray_passed_through() -> None:
    memory = RecentReturns(horizon_s=1.0, step_m=0.05, bearing_bin_rad=math.radians(1.0), clear_margin_m=0.3)
    wall = np.column_stack([np.linspace(1.0, 3.0, 21), np.full(21, 1.0)])  # y = 1, x in [1, 3]
    person = np.array([[2.0, 0.0]])
    first = memory.update(0.0, np.vstack([wall, person]), (0.0, 0.0))
    assert len(first) == 22
    # Next scan: the wall returned nothing (edge-on), the person has gone and a ray along the
    # x axis now reaches a wall at x = 4.
    beyond = np.array([[4.0, 0.0]])
    second = memory.update(0.1, beyond, (0.0, 0.0))
    remembered = {tuple(np.round(p, 6)) for p in second}
    assert all(tuple(np.round(p, 6)) in remembered for p in wall)  # the unseen wall is kept
    assert tuple(np.round(person[0], 6)) not in remembered  # seen through: cleared
    assert tuple(np.round(beyond[0], 6)) in remembered
    # Older than the horizon: gone; time going backwards (a new episode): everything forgotten.
    assert len(memory.update(1.05, np.zeros((0, 2)), (0.0, 0.0))) == 1  # only the 0.1 s scan is left
    assert len(memory.update(0.0, np.zeros((0, 2)), (0.0, 0.0))) == 0
    with pytest.raises(ValueError):
        RecentReturns(horizon_s=1.0, step_m=0.0, bearing_bin_rad=0.1, clear_margin_m=0.3)


def test_distance_from_occupancy_inverts_the_mapping() -> None:
    contact = max(PARAMS.inflation_m, PARAMS.resolution_m / math.sqrt(2))
    d = np.linspace(contact + 1e-3, contact + 7.0 * PARAMS.sigma_m, 50)
    p = occupancy_from_distance(d, PARAMS).astype(np.float32)  # as the grid stores it
    np.testing.assert_allclose(distance_from_occupancy(p, PARAMS), d, atol=1e-5)
    assert distance_from_occupancy(np.float32(1.0), PARAMS) == pytest.approx(contact)
    assert distance_from_occupancy(np.float32(0.0), PARAMS) == math.inf


def test_densify_keeps_a_scan_thinned_to_one_point() -> None:
    # Two returns in one half-cell: thinned to a single point, which has no neighbour to join.
    points = np.array([[2.03, 1.03], [2.04, 1.04]])
    out = densify(points, 0.7, 0.125, viewpoint=(0.0, 0.0), max_angle=0.07, angular_max_gap=1.2)
    assert out.shape == (1, 2)
    grid = build_grid(np.column_stack([points, np.full(2, 0.5)]), (0.0, 0.0), PARAMS)
    assert grid.prob.max() > PARAMS.p_thresh


@settings(max_examples=150, deadline=None)
@given(
    cloud=st.lists(st.tuples(st.floats(-6.0, 6.0), st.floats(-6.0, 6.0)), min_size=0, max_size=8).map(
        lambda xy: np.asarray(xy, dtype=float).reshape(-1, 2)
    ),
    duplicates=st.integers(0, 3),
    center=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
)
# Found by this test in CI: a hair below the upper edge 6.0 the point was contained, but
# (x - (-4.0)) / 0.1 rounds to 100.0, a column past the last.
@example(cloud=np.array([[np.nextafter(6.0, 0.0), 0.0]]), duplicates=0, center=(1.0, 0.0))
def test_the_grid_builds_from_any_sparse_cloud(cloud: np.ndarray, duplicates: int, center: tuple[float, float]) -> None:
    """Random sparse clouds, with returns repeated (stacked rings) or a hair apart: never a crash, and
    the cell under each return is blocked (thinning moves a return by less than the contact radius)."""
    near = cloud[:duplicates] + 1e-3
    points = np.vstack([cloud, cloud[:duplicates], near])
    grid = build_grid(np.column_stack([points, np.full(len(points), 0.5)]), center, PARAMS)
    assert grid.prob.shape == grid.shape and np.all(np.isfinite(grid.prob))
    assert np.all((grid.prob >= 0.0) & (grid.prob <= 1.0))
    for xy in points:
        if grid.contains(xy):
            col, row = grid.world_to_cell(xy)
            assert grid.blocked[row, col], f"return {xy} not blocked"
    if len(points) == 0:
        assert not grid.blocked.any()


def brute_force_visible(grid: OccupancyGrid, origin: tuple[float, float]) -> np.ndarray:
    """visible_cells' rule cell by cell: a ray sampled every half cell, its ends' 0.75 cell not judged."""
    ny, nx = grid.shape
    res = grid.resolution
    seen = np.ones((ny, nx), dtype=bool)
    for iy in range(ny):
        for ix in range(nx):
            cx, cy = grid.cell_to_world((ix, iy))
            dx, dy = cx - origin[0], cy - origin[1]
            length = math.hypot(dx, dy)
            s = 0.75 * res
            while s < length - 0.75 * res:
                f = s / length
                jx = min(max(math.floor((origin[0] + f * dx - grid.origin_xy[0]) / res), 0), nx - 1)
                jy = min(max(math.floor((origin[1] + f * dy - grid.origin_xy[1]) / res), 0), ny - 1)
                if grid.blocked[jy, jx]:
                    seen[iy, ix] = False
                    break
                s += 0.5 * res
    return seen


@pytest.mark.parametrize("resolution", [0.25, 0.1])
def test_visible_cells_equals_a_ray_per_cell(resolution: float) -> None:
    """The compiled rays give the brute force's mask on random grids, the robot anywhere in them."""
    rng = np.random.default_rng(7)
    n = round(4.0 / resolution)
    for density in (0.02, 0.06, 0.2):
        prob = (rng.random((n, n)) < density).astype(float)
        grid = OccupancyGrid((-2.0, -2.0), resolution, prob, PARAMS.p_thresh)
        origin = (float(rng.uniform(-1.5, 1.5)), float(rng.uniform(-1.5, 1.5)))
        expected = brute_force_visible(grid, origin)
        assert not expected.all()
        np.testing.assert_array_equal(visible_cells(grid, origin), expected)
