"""Procedural clutter worlds (shared.worlds.clutter) and the footprint configuration space (shared.worlds.cspace).

The route proof is checked against an independent brute-force footprint check: the solids sampled
as dense point sets (posts exactly, box and wall outlines every 5 mm) and the rectangle's signed
distance to them (shared.footprint), on a dense pose grid and all along the proven route.
"""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from shared.footprint import Footprint
from shared.worlds import WorldError, clutter, cspace, family_worlds, load_world, parse_world, select_tasks
from shared.worlds.cspace import Cspace, Lattice, Solids

FP = Footprint()
SAMPLE_M = 0.005  # [m] outline sampling of the brute-force check: it overestimates by at most half
REPO = Path(__file__).resolve().parents[1]


def outline(centre: tuple[float, float], size: tuple[float, float], step: float = SAMPLE_M) -> np.ndarray:
    """Points every ``step`` along the outline of an axis-aligned rectangle."""
    (cx, cy), (sx, sy) = centre, size
    xs = np.linspace(cx - sx / 2, cx + sx / 2, max(2, math.ceil(sx / step) + 1))
    ys = np.linspace(cy - sy / 2, cy + sy / 2, max(2, math.ceil(sy / step) + 1))
    return np.vstack(
        [
            np.c_[xs, np.full_like(xs, ys[0])],
            np.c_[xs, np.full_like(xs, ys[-1])],
            np.c_[np.full_like(ys, xs[0]), ys],
            np.c_[np.full_like(ys, xs[-1]), ys],
        ]
    )


def brute_clearance(layout: clutter.Layout, poses: np.ndarray) -> np.ndarray:
    """Least distance (m,) from the rectangle at each pose to posts, boxes and walls, by sampling."""
    posts = layout.posts
    boxes = [outline((x, y), (clutter.LATTICE_M, clutter.LATTICE_M)) for x, y in layout.boxes]
    walls = [outline(c, s, 0.01) for c, s in clutter.wall_boxes()]
    points = np.vstack([*boxes, *walls]) if boxes or walls else np.zeros((0, 2))
    out = np.empty(len(poses))
    order = np.argsort(poses[:, 0], kind="stable")  # chunks of nearby poses
    for start in range(0, len(poses), 500):
        index = order[start : start + 500]
        chunk = poses[index]
        best = np.full(len(chunk), np.inf)
        if len(posts):
            best = FP.clearances(chunk, posts) - clutter.POST_RADIUS_M
        # only outline points that can matter: within the chunk's box grown by the body and a metre
        lo, hi = chunk[:, :2].min(axis=0) - 1.5, chunk[:, :2].max(axis=0) + 1.5
        near = points[np.all((points >= lo) & (points <= hi), axis=1)]
        if len(near):
            best = np.minimum(best, FP.clearances(chunk, near))
        out[index] = best
    return out


def proof_space(layout: clutter.Layout) -> Cspace:
    """The proof's configuration space, built as prove_route builds it."""
    lattice = clutter.proof_lattice()
    half = clutter.LATTICE_M / 2.0
    solids = [
        Solids(
            clutter._raster(lattice, layout.posts),
            lambda fp, yaw, v: fp.distance((0.0, 0.0, yaw), v) - clutter.POST_RADIUS_M,
            clutter.POST_RADIUS_M,
        ),
        Solids(
            clutter._raster(lattice, layout.boxes),
            lambda fp, yaw, v: clutter.square_distance(fp, yaw, v, half),
            math.sqrt(2.0) * half,
        ),
    ]
    return Cspace(
        lattice,
        solids,
        FP,
        clutter.CLEARANCE_M,
        clutter.PROOF_HEADINGS,
        inside=lambda poses: clutter.corridor_distance(FP, poses),
    )


# --- geometry against brute force ----------------------------------------------------------------


def test_square_distance_matches_dense_sampling() -> None:
    rng = np.random.default_rng(3)
    half = 0.075
    offsets = rng.uniform(-0.8, 0.8, (300, 2))
    for yaw in rng.uniform(-math.pi, math.pi, 6):
        exact = clutter.square_distance(FP, yaw, offsets, half)
        for v, d in zip(offsets, exact, strict=True):
            square = outline((v[0], v[1]), (2 * half, 2 * half), 0.002)
            inside = np.all(np.abs(FP.corners((0, 0, yaw)) - v) < half, axis=1).any()
            sampled = FP.clearance((0, 0, yaw), square)
            if sampled > 0 and not inside:
                assert d == pytest.approx(sampled, abs=0.0011)
            else:  # overlapping: both must say so
                assert d <= 1e-9


def test_corridor_distance_matches_sampled_walls() -> None:
    rng = np.random.default_rng(4)
    xmin, ymin, xmax, ymax = clutter.CORRIDOR
    poses = np.c_[
        rng.uniform(xmin + 0.4, xmax - 0.4, 200),
        rng.uniform(ymin + 0.4, ymax - 0.4, 200),
        rng.uniform(-math.pi, math.pi, 200),
    ]
    walls = np.vstack([outline(c, s, 0.004) for c, s in clutter.wall_boxes()])
    exact = clutter.corridor_distance(FP, poses)
    sampled = FP.clearances(poses, walls)
    assert np.allclose(exact, sampled, atol=0.0021)


def test_cspace_route_in_an_empty_corridor_is_the_octile_distance() -> None:
    layout = clutter.Layout(np.zeros((0, 2)), np.zeros((0, 2)))
    route = clutter.prove_route(layout, FP)
    assert route is not None
    space = proof_space(layout)
    (i0, j0), (i1, j1) = space.lattice.cell(*clutter.START[:2]), space.lattice.cell(*clutter.GOAL)
    di, dj = abs(i1 - i0), abs(j1 - j0)
    octile = space.lattice.res * (max(di, dj) + (math.sqrt(2) - 1) * min(di, dj))
    assert route.length_m == pytest.approx(octile, abs=1e-9)


def test_cspace_shortest_route_matches_networkx_on_the_same_free_poses() -> None:
    """Dijkstra on a small random space against networkx on a graph built here, edge by edge."""
    rng = np.random.default_rng(5)
    lattice = Lattice.over((0.0, 0.0, 1.6, 1.2), 0.05)
    small = Footprint(length_m=0.2, width_m=0.1)
    at = rng.random(lattice.shape) < 0.03
    at[:4, :4] = at[-4:, -4:] = False
    posts = Solids(at, lambda fp, yaw, v: fp.distance((0.0, 0.0, yaw), v) - 0.02, 0.02)
    space = Cspace(lattice, [posts], small, 0.0, 6)
    start, goal = (0.06, 0.06, 0.0), (1.52, 1.12)
    route = space.route(start, goal)
    graph = nx.Graph()
    kk, hh, ww = space.free.shape
    for k, i, j in zip(*np.nonzero(space.free), strict=True):
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                if (di or dj) and 0 <= i + di < hh and 0 <= j + dj < ww and space.free[k, i + di, j + dj]:
                    graph.add_edge((k, i, j), (k, i + di, j + dj), weight=0.05 * math.hypot(di, dj))
        if space.free[(k + 1) % kk, i, j]:
            graph.add_edge((k, i, j), ((k + 1) % kk, i, j), weight=1e-3)
    s = (space.heading_index(0.0), *lattice.cell(*start[:2]))
    gi, gj = lattice.cell(*goal)
    lengths = nx.single_source_dijkstra_path_length(graph, s, weight="weight")
    best = min((lengths[(k, gi, gj)] for k in range(kk) if (k, gi, gj) in lengths), default=None)
    if best is None:
        assert route is None
    else:
        assert route is not None
        turns = np.count_nonzero(np.abs(np.diff(route.poses[:, 2])) > 1e-9)
        assert route.length_m + 1e-3 * turns == pytest.approx(best, abs=1e-9)
    assert space.connected(start, goal) == (route is not None)


def test_cspace_fft_correlation_equals_stamping_and_scipy_signal(monkeypatch: pytest.MonkeyPatch) -> None:
    """A group of more than STAMP_MAX solids is correlated by FFT: the same free poses as stamping
    the kernel around each solid, and the same values as ``scipy.signal.fftconvolve``."""
    from scipy.signal import fftconvolve

    rng = np.random.default_rng(9)
    lattice = Lattice.over((0.0, 0.0, 6.0, 4.0), 0.05)
    at = rng.random(lattice.shape) < 0.05
    assert at.sum() > cspace.STAMP_MAX
    posts = Solids(at, lambda fp, yaw, v: fp.distance((0.0, 0.0, yaw), v) - 0.02, 0.02)
    small = Footprint(length_m=0.2, width_m=0.1)
    by_fft = Cspace(lattice, [posts], small, 0.0, 4).free
    monkeypatch.setattr(cspace, "STAMP_MAX", at.size)
    by_stamps = Cspace(lattice, [posts], small, 0.0, 4).free
    np.testing.assert_array_equal(by_fft, by_stamps)
    assert by_fft.any() and not by_fft.all()
    kernel = (rng.random((31, 24)) < 0.5).astype(float)
    image = at.astype(float)
    np.testing.assert_array_equal(cspace._convolved_same(image, kernel), fftconvolve(image, kernel, mode="same"))


# --- the route proof against an independent footprint check --------------------------------------


@pytest.mark.parametrize("seed", [3, 8, 16])
def test_proof_agrees_with_brute_force_on_a_dense_pose_grid(seed: int) -> None:
    generated = clutter.generate(seed)
    space = proof_space(generated.layout)
    xs, ys = space.lattice.centres()
    cols = np.flatnonzero((xs > clutter.FIELD_X[0] - 0.5) & (xs < clutter.FIELD_X[1] + 0.5))[::2]
    rows = np.arange(len(ys))[::2]
    headings = np.arange(0, clutter.PROOF_HEADINGS, 3)
    k, i, j = (a.ravel() for a in np.meshgrid(headings, rows, cols, indexing="ij"))
    poses = np.c_[xs[j], ys[i], k * space.theta_step]
    brute = brute_clearance(generated.layout, poses)
    free = space.free[k, i, j]
    need = space.node_clearance_m
    assert free.any() and (~free).any()
    assert np.all(brute[free] >= need - 1e-9)  # sampling only overestimates: a free pose is truly clear
    assert np.all(brute[~free] < need + SAMPLE_M)  # and nothing clear is called blocked


@pytest.mark.parametrize("seed", [3, 8, 16])
def test_proven_route_keeps_the_clearance_all_along(seed: int) -> None:
    generated = clutter.generate(seed)
    poses = generated.route.poses
    dense = []
    for a, b in zip(poses[:-1], poses[1:], strict=True):
        steps = max(2, math.ceil(max(np.linalg.norm(b[:2] - a[:2]) / 0.005, abs(b[2] - a[2]) / 0.005)))
        dense.append(a + np.linspace(0.0, 1.0, steps, endpoint=False)[:, None] * (b - a))
    dense.append(poses[-1:])
    along = brute_clearance(generated.layout, np.vstack(dense))
    assert along.min() >= clutter.CLEARANCE_M - SAMPLE_M / 2
    assert np.linalg.norm(poses[0, :2] - clutter.START[:2]) < 0.05
    assert np.linalg.norm(poses[-1, :2] - clutter.GOAL) < 0.05


def test_a_field_with_no_route_is_rejected() -> None:
    xs = clutter.lattice_centres()
    wall_of_posts = xs[np.isclose(xs[:, 0], xs[:, 0].min() + 10 * clutter.LATTICE_M)]
    layout = clutter.Layout(wall_of_posts, np.zeros((0, 2)))
    assert clutter.prove_route(layout, FP) is None
    # one post out: a 0.20 m gap, wide enough for a disc of the body's half width, not for the body
    assert clutter.prove_route(clutter.Layout(np.delete(wall_of_posts, 16, axis=0), layout.boxes), FP) is None
    # four posts out: a 0.65 m gap, room for the rectangle (0.31 m) and 0.10 m each side
    assert clutter.prove_route(clutter.Layout(np.delete(wall_of_posts, [15, 16, 17, 18], axis=0), layout.boxes), FP)
    with pytest.raises(clutter.ClutterError, match="no layout"):
        clutter.generate(3, density=0.5, max_attempts=3)


def test_rejected_attempts_are_regenerated() -> None:
    seeds = [s for s in range(30) if clutter.generate(s).attempt > 0]
    assert seeds, "some dense seeds need more than one attempt"
    seed = seeds[0]
    generated = clutter.generate(seed)
    for attempt in range(generated.attempt):
        assert clutter.prove_route(clutter.draw_layout(seed, attempt, generated.density), FP) is None


# --- worlds, suites and the command line ---------------------------------------------------------


def test_generation_is_deterministic_and_spans_the_difficulty_range() -> None:
    a, b = clutter.generate(11), clutter.generate(11)
    assert np.array_equal(a.layout.posts, b.layout.posts) and a.route.length_m == b.route.length_m
    densities = sorted(clutter.seed_density(s) for s in range(20))
    assert densities[0] < clutter.DENSITY_MIN + 0.01 and densities[-1] > clutter.DENSITY_MAX - 0.01
    assert max(np.diff(densities)) < 0.01  # the first 20 seeds cover the range evenly


def test_clutter_worlds_load_by_name_with_their_route_length_and_suites() -> None:
    world = load_world("clutter-3")
    (task,) = world.tasks
    assert world.suites["clutter"] == (task.name,) and task.kind == "clutter"
    assert task.reference_route_m == pytest.approx(clutter.generate(3).route.length_m, abs=1e-4)
    assert task.reference_route_m >= task.d0
    assert load_world("clutter-150").suites["clutter-train"] == (task.name,)
    assert family_worlds("clutter", "clutter") == [f"clutter-{s}" for s in range(100)]
    assert family_worlds("clutter", "all") == family_worlds("clutter", "clutter")
    assert family_worlds("clutter", "clutter-train") == [f"clutter-{s}" for s in range(100, 200)]
    assert family_worlds("clutter", "clutter:3") == ["clutter-0", "clutter-1", "clutter-2"]
    assert family_worlds("E2", "all") is None
    assert [w.name for w, _ in select_tasks("clutter", "clutter-train:2")] == ["clutter-100", "clutter-101"]
    with pytest.raises(WorldError, match="no clutter suite"):
        family_worlds("clutter", "train")
    assert clutter.is_evaluation_world("clutter-99") and not clutter.is_evaluation_world("clutter-100")


def test_the_tuner_refuses_the_evaluation_seeds_and_takes_the_training_ones() -> None:
    from services.tuner.farm import FarmError
    from services.tuner.tuner import suite_scenarios

    with pytest.raises(FarmError, match="clutter-0: the clutter evaluation seeds are never tuned on"):
        suite_scenarios("clutter", "smoke")
    (scenario,) = suite_scenarios("clutter", "clutter-train:1")
    assert (scenario.world, scenario.task) == ("clutter-100", clutter.TASK_NAME)


def test_navstack_world_generate_writes_a_world_that_loads(tmp_path: Path) -> None:
    out = tmp_path / "c5.toml"
    cmd = [sys.executable, "-m", "navstack.cli", "world", "generate", "clutter", "--seed", "5", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert "reference route" in done.stdout
    from_file = load_world(out)
    by_name = load_world("clutter-5")
    assert from_file.model_dump(exclude={"source"}) == by_name.model_dump(exclude={"source"})
    parse_world(tomllib.loads(out.read_text()), str(out))
    bad = subprocess.run(
        [*cmd[:-4], "--seed", "5", "--density", "2"], capture_output=True, text=True, timeout=60, cwd=REPO
    )
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1
