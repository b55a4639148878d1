"""Shortest paths on a scene's occupancy grid (A*, 8-connected) and path smoothing."""

from __future__ import annotations

import heapq
import math

import numpy as np

from comatrack.sim.scene import GRID_RESOLUTION, Scene

_MOVES = [(-1, 0, 1.0), (1, 0, 1.0), (0, -1, 1.0), (0, 1, 1.0),
          (-1, -1, 2 ** 0.5), (-1, 1, 2 ** 0.5), (1, -1, 2 ** 0.5), (1, 1, 2 ** 0.5)]


class SearchGrid:
    """An occupancy grid prepared for repeated A* searches (8-connected, no corner cutting).

    ``free`` (rows, cols) bool: passable cells; ``penalty`` (same shape, >= 0) an extra cost per cell
    entered, e.g. to keep paths away from walls, summed in float64 (whatever its dtype). Preparing it
    takes about as long as a short search (the grid padded with one blocked cell all round, as flat
    Python lists: scalar numpy indexing dominated the search's time), so build one per grid and reuse it.
    """

    def __init__(self, free: np.ndarray, penalty: np.ndarray | None = None) -> None:
        free = np.asarray(free, dtype=bool)
        if free.ndim != 2:
            raise ValueError(f"free must be a 2-D grid, got shape {free.shape}")
        if penalty is not None and np.shape(penalty) != free.shape:
            raise ValueError(f"penalty shape {np.shape(penalty)} does not match free {free.shape}")
        self.shape = free.shape
        self._width = free.shape[1] + 2
        self._free = np.pad(free, 1, constant_values=False).ravel().tolist()
        self._extra = (np.pad(np.asarray(penalty, dtype=float), 1).ravel().tolist() if penalty is not None
                       else [0.0] * len(self._free))
        self._moves = [(dr * self._width + dc, dr, dc, step, (dr * self._width, dc) if dr and dc else None)
                       for dr, dc, step in _MOVES]

    def path(self, start: tuple[int, int], goal: tuple[int, int],
             max_expansions: int = 200_000) -> list[tuple[int, int]] | None:
        """Cells (row, col) from ``start`` to ``goal``, or ``None`` if either is blocked or the goal is
        unreachable within ``max_expansions``; ``ValueError`` for a cell outside the grid. Ties in the open
        list break by (row, col), as flat indices order them."""
        for name, cell in (("start", start), ("goal", goal)):
            if not (0 <= int(cell[0]) < self.shape[0] and 0 <= int(cell[1]) < self.shape[1]):
                raise ValueError(f"{name} cell {tuple(int(v) for v in cell)} is outside the {self.shape} grid")
        width, is_free, extra = self._width, self._free, self._extra
        start_index = (int(start[0]) + 1) * width + int(start[1]) + 1
        gr, gc = int(goal[0]), int(goal[1])
        goal_index = (gr + 1) * width + gc + 1
        if not (is_free[start_index] and is_free[goal_index]):
            return None
        diagonal = 2 ** 0.5 - 2
        dr, dc = abs(int(start[0]) - gr), abs(int(start[1]) - gc)
        g = [math.inf] * len(is_free)  # best cost found so far per cell
        g[start_index] = 0.0
        came: dict[int, int] = {}
        heap = [((dr + dc) + diagonal * min(dr, dc), 0.0, start_index)]
        closed = bytearray(len(is_free))
        expanded = 0
        while heap and expanded < max_expansions:
            _, cost, node = heapq.heappop(heap)
            if node == goal_index:
                path = [node]
                while node in came:
                    node = came[node]
                    path.append(node)
                return [(index // width - 1, index % width - 1) for index in reversed(path)]
            if closed[node]:
                continue
            closed[node] = 1
            expanded += 1
            r, c = divmod(node, width)
            for offset, mr, mc, step, corner in self._moves:
                nxt = node + offset
                if not is_free[nxt]:
                    continue
                if corner is not None and not (is_free[node + corner[0]] and is_free[node + corner[1]]):
                    continue  # no corner cutting
                new_cost = cost + step + extra[nxt]
                if new_cost < g[nxt]:
                    g[nxt] = new_cost
                    came[nxt] = node
                    dr, dc = abs(r + mr - 1 - gr), abs(c + mc - 1 - gc)
                    heapq.heappush(heap, (new_cost + ((dr + dc) + diagonal * min(dr, dc)), new_cost, nxt))
        return None


def astar(free: np.ndarray, start: tuple[int, int], goal: tuple[int, int],
          penalty: np.ndarray | None = None, max_expansions: int = 200_000) -> list[tuple[int, int]] | None:
    """Cells from ``start`` to ``goal`` (row, col) through ``free`` cells, or ``None`` if unreachable.

    ``penalty`` (same shape, >= 0) adds a per-cell cost, e.g. to keep paths away from walls. One search
    (see :meth:`SearchGrid.path`); for many on one grid prepare a :class:`SearchGrid` once.
    """
    return SearchGrid(free, penalty).path(start, goal, max_expansions)


def keep_away_penalty(scene: Scene, keep_away: float) -> np.ndarray | None:
    """Per-cell cost (ny, nx) that pushes paths toward open space: rising from 0 at ``keep_away`` (m) from
    the nearest block to 4 on it; ``None`` for ``keep_away`` <= 0."""
    if keep_away <= 0:
        return None
    return np.clip(keep_away - scene.clearance, 0.0, None) * (4.0 / max(keep_away, 1e-9))


def segment_clear(scene: Scene, a: np.ndarray, b: np.ndarray, radius: float) -> bool:
    """True when a disc of ``radius`` (m) can slide from ``a`` to ``b`` without touching a block."""
    return bool(segments_clear(scene, a, np.asarray(b, dtype=float)[None], radius)[0])


def segments_clear(scene: Scene, a: np.ndarray, ends: np.ndarray, radius: float) -> np.ndarray:
    """Per end point of ``ends`` (K, 2), whether a disc of ``radius`` (m) slides from ``a`` to it clear of
    every block: (K,) bool. Each segment is sampled every half grid cell; the grid decides where its
    clearance is more than half a cell diagonal from ``radius`` and the exact box distances elsewhere."""
    a = np.asarray(a, dtype=float)
    ends = np.asarray(ends, dtype=float).reshape(-1, 2)
    if len(ends) == 0:
        return np.zeros(0, dtype=bool)
    offsets = ends - a  # (K, 2)
    counts = np.maximum(2, np.ceil(np.hypot(offsets[:, 0], offsets[:, 1]) / (GRID_RESOLUTION / 2)).astype(int) + 1)
    first = np.r_[0, np.cumsum(counts)[:-1]]  # each segment's first sample
    index = np.arange(int(counts.sum())) - np.repeat(first, counts)  # sample index within its segment
    fractions = index * np.repeat(1.0 / (counts - 1), counts)  # np.linspace(0, 1, count)'s arithmetic
    fractions[first + counts - 1] = 1.0
    points = a + np.repeat(offsets, counts, axis=0) * fractions[:, None]
    rows = np.clip((points[:, 1] / GRID_RESOLUTION).astype(int), 0, scene.clearance.shape[0] - 1)
    cols = np.clip((points[:, 0] / GRID_RESOLUTION).astype(int), 0, scene.clearance.shape[1] - 1)
    grid = scene.clearance[rows, cols]
    blocked = np.logical_or.reduceat(grid < radius - 0.1, first)
    unsure = (grid <= radius + 0.1) & np.repeat(~blocked, counts)
    touching = np.zeros(len(points), dtype=bool)
    if np.any(unsure):
        touching[unsure] = scene.clearances(points[unsure]) <= radius
    return ~blocked & ~np.logical_or.reduceat(touching, first)


def smooth(scene: Scene, points: np.ndarray, radius: float) -> np.ndarray:
    """Shortcut a polyline (N, 2) greedily wherever the straight segment stays ``radius`` clear: from each
    kept point to the farthest later point it sees clear (the next point when it sees none)."""
    points = np.asarray(points, dtype=float)
    if len(points) <= 2:
        return points
    out = [points[0]]
    i = 0
    while i < len(points) - 1:
        j, end, size = i + 1, len(points), 1  # candidates [i + 2, end), tested farthest first, in doubling blocks
        while end > i + 2:
            begin = max(i + 2, end - size)
            clear = np.flatnonzero(segments_clear(scene, points[i], points[begin:end], radius))
            if clear.size:
                j = begin + int(clear[-1])
                break
            end, size = begin, 2 * size
        out.append(points[j])
        i = j
    return np.array(out)


def plan_path(scene: Scene, start: np.ndarray, goal: np.ndarray, radius: float,
              keep_away: float = 0.0, free: np.ndarray | None = None,
              grid: SearchGrid | None = None) -> np.ndarray | None:
    """A smoothed collision-free polyline (N, 2) in metres from ``start`` to ``goal`` for a disc of
    ``radius``, or ``None``. ``keep_away`` (m) adds a cost that pushes the path toward open space.
    ``grid``: a :class:`SearchGrid` of ``free`` (default ``scene.free_mask(radius)``) and
    :func:`keep_away_penalty`, prepared once for many plans; it stands in for ``free`` and ``keep_away``."""
    if grid is None:
        grid = SearchGrid(scene.free_mask(radius) if free is None else free, keep_away_penalty(scene, keep_away))
    cells = grid.path(scene.cell(start), scene.cell(goal))
    if cells is None:
        return None
    points = np.array([scene.cell_center(r, c) for r, c in cells])
    points[0], points[-1] = start, goal
    return smooth(scene, points, radius)


def path_length(points: np.ndarray) -> float:
    """Length (m) of a polyline (N, 2)."""
    return float(np.linalg.norm(np.diff(np.asarray(points), axis=0), axis=1).sum()) if len(points) > 1 else 0.0
