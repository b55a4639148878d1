"""A* on occupancy grids: optimal costs (against scipy's Dijkstra), legal moves, unreachable goals."""

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from comatrack.sim.paths import SearchGrid, astar, segment_clear, segments_clear, smooth
from comatrack.sim.scene import GRID_RESOLUTION, generate_scene

MOVES = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)]


def grid_graph(free: np.ndarray, penalty: np.ndarray) -> csr_matrix:
    """Edges between 8-neighbouring free cells (no corner cutting), weighted step + penalty of the cell entered."""
    rows, cols = free.shape
    src, dst, weight = [], [], []
    for r in range(rows):
        for c in range(cols):
            if not free[r, c]:
                continue
            for dr, dc in MOVES:
                nr, nc = r + dr, c + dc
                if not (0 <= nr < rows and 0 <= nc < cols) or not free[nr, nc]:
                    continue
                if dr and dc and not (free[r + dr, c] and free[r, c + dc]):
                    continue
                src.append(r * cols + c)
                dst.append(nr * cols + nc)
                weight.append((2 ** 0.5 if dr and dc else 1.0) + penalty[nr, nc])
    return csr_matrix((weight, (src, dst)), shape=(free.size, free.size))


def path_cost(path: list[tuple[int, int]], free: np.ndarray, penalty: np.ndarray) -> float:
    cost = 0.0
    for (r, c), (nr, nc) in zip(path, path[1:]):
        dr, dc = nr - r, nc - c
        assert (dr, dc) in MOVES, "cells of a path are 8-neighbours"
        assert free[nr, nc], "a path stays on free cells"
        if dr and dc:
            assert free[r + dr, c] and free[r, c + dc], "no corner cutting"
        cost += (2 ** 0.5 if dr and dc else 1.0) + penalty[nr, nc]
    return cost


@pytest.mark.parametrize("seed", range(6))
def test_paths_are_legal_and_as_cheap_as_dijkstra(seed):
    rng = np.random.default_rng(seed)
    free = rng.random((18, 23)) > 0.3
    penalty = rng.random(free.shape) * (seed % 2)  # odd seeds: a per-cell cost as well
    grid = SearchGrid(free, penalty if seed % 2 else None)
    costs = dijkstra(grid_graph(free, penalty), indices=None)
    cells = np.argwhere(free)
    for _ in range(25):
        start, goal = (tuple(int(v) for v in cells[i]) for i in rng.integers(len(cells), size=2))
        path = grid.path(start, goal)
        best = costs[start[0] * free.shape[1] + start[1], goal[0] * free.shape[1] + goal[1]]
        if np.isinf(best):
            assert path is None
            continue
        assert path[0] == start and path[-1] == goal
        assert path_cost(path, free, penalty) == pytest.approx(best, abs=1e-9)
        assert astar(free, start, goal, penalty if seed % 2 else None) == path


def test_blocked_endpoints_and_walled_off_goals_give_none_and_cells_off_the_grid_raise():
    free = np.ones((5, 7), dtype=bool)
    free[:, 3] = False  # a wall from top to bottom
    grid = SearchGrid(free)
    assert grid.path((2, 0), (2, 6)) is None
    assert grid.path((2, 3), (2, 0)) is None  # start on the wall
    for outside in ((9, 0), (-1, 0), (0, 7)):
        with pytest.raises(ValueError, match="outside the"):
            grid.path((2, 0), outside)
    path = grid.path((0, 0), (4, 2))
    assert len(path) == 5 and path_cost(path, free, np.zeros(free.shape)) == pytest.approx(2 + 2 * 2 ** 0.5)
    assert grid.path((0, 0), (4, 2), max_expansions=2) is None


def test_bad_grids_raise():
    with pytest.raises(ValueError, match="2-D"):
        SearchGrid(np.ones(5, dtype=bool))
    with pytest.raises(ValueError, match="penalty shape"):
        SearchGrid(np.ones((4, 4), dtype=bool), np.zeros((4, 5)))


def test_segments_clear_matches_exact_clearance_of_every_sample():
    scene = generate_scene(3)
    rng = np.random.default_rng(0)
    size = np.array(scene.clearance.shape[::-1]) * GRID_RESOLUTION
    for radius in (0.05, 0.25, 0.4):
        a = rng.uniform(0, size)
        ends = np.vstack([a + rng.normal(0, 2.5, (40, 2)), a])  # and a zero-length segment
        batch = segments_clear(scene, a, ends, radius)
        for end, clear in zip(ends, batch):
            n = max(2, int(np.ceil(np.hypot(*(end - a)) / (GRID_RESOLUTION / 2))) + 1)
            samples = a + (end - a) * np.linspace(0.0, 1.0, n)[:, None]
            # the grid is within half a cell diagonal of the exact clearance, so it never flips a sample
            assert clear == bool(np.all(scene.clearances(samples) > radius))
            assert segment_clear(scene, a, end, radius) == clear
    assert segments_clear(scene, a, np.zeros((0, 2)), 0.2).shape == (0,)


def test_smooth_keeps_the_farthest_clear_point_from_each_kept_one():
    scene = generate_scene(5)
    free = scene.free_mask(0.3)
    cells = np.argwhere(free)
    rng = np.random.default_rng(1)
    for _ in range(10):
        start, goal = (tuple(int(v) for v in cells[i]) for i in rng.integers(len(cells), size=2))
        path = astar(free, start, goal)
        if path is None:
            continue
        points = np.array([scene.cell_center(r, c) for r, c in path])
        out = smooth(scene, points, 0.3)
        kept = [int(np.flatnonzero((points == p).all(axis=1))[0]) for p in out]
        assert kept[0] == 0 and kept[-1] == len(points) - 1 and kept == sorted(kept)
        for i, j in zip(kept, kept[1:]):
            assert j == i + 1 or segment_clear(scene, points[i], points[j], 0.3)
            assert not any(segment_clear(scene, points[i], points[k], 0.3) for k in range(j + 1, len(points)))
