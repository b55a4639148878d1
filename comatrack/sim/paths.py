"""Shortest paths on a scene's occupancy grid (A*, 8-connected) and path smoothing."""

from __future__ import annotations

import heapq

import numpy as np

from comatrack.sim.scene import GRID_RESOLUTION, Scene

_MOVES = [(-1, 0, 1.0), (1, 0, 1.0), (0, -1, 1.0), (0, 1, 1.0),
          (-1, -1, 2 ** 0.5), (-1, 1, 2 ** 0.5), (1, -1, 2 ** 0.5), (1, 1, 2 ** 0.5)]


def astar(free: np.ndarray, start: tuple[int, int], goal: tuple[int, int],
          penalty: np.ndarray | None = None, max_expansions: int = 200_000) -> list[tuple[int, int]] | None:
    """Cells from ``start`` to ``goal`` (row, col) through ``free`` cells, or ``None`` if unreachable.

    ``penalty`` (same shape, >= 0) adds a per-cell cost, e.g. to keep paths away from walls.
    """
    rows, cols = free.shape
    if not (free[start] and free[goal]):
        return None
    g = {start: 0.0}
    came: dict[tuple[int, int], tuple[int, int]] = {}
    gr, gc = goal

    def h(r: int, c: int) -> float:
        dr, dc = abs(r - gr), abs(c - gc)
        return (dr + dc) + (2 ** 0.5 - 2) * min(dr, dc)

    heap = [(h(*start), 0.0, start)]
    closed: set[tuple[int, int]] = set()
    while heap and len(closed) < max_expansions:
        _, cost, node = heapq.heappop(heap)
        if node == goal:
            path = [node]
            while node in came:
                node = came[node]
                path.append(node)
            return path[::-1]
        if node in closed:
            continue
        closed.add(node)
        r, c = node
        for dr, dc, step in _MOVES:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < rows and 0 <= nc < cols) or not free[nr, nc]:
                continue
            if dr and dc and not (free[r + dr, c] and free[r, c + dc]):
                continue  # no corner cutting
            new_cost = cost + step + (penalty[nr, nc] if penalty is not None else 0.0)
            nxt = (nr, nc)
            if new_cost < g.get(nxt, np.inf):
                g[nxt] = new_cost
                came[nxt] = node
                heapq.heappush(heap, (new_cost + h(nr, nc), new_cost, nxt))
    return None


def segment_clear(scene: Scene, a: np.ndarray, b: np.ndarray, radius: float) -> bool:
    """True when a disc of ``radius`` (m) can slide from ``a`` to ``b`` without touching a block."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    length = float(np.hypot(*(b - a)))
    n = max(2, int(np.ceil(length / (GRID_RESOLUTION / 2))) + 1)
    points = a + (b - a) * np.linspace(0.0, 1.0, n)[:, None]
    rows = np.clip((points[:, 1] / GRID_RESOLUTION).astype(int), 0, scene.clearance.shape[0] - 1)
    cols = np.clip((points[:, 0] / GRID_RESOLUTION).astype(int), 0, scene.clearance.shape[1] - 1)
    grid = scene.clearance[rows, cols]
    if np.any(grid < radius - 0.1):
        return False
    unsure = grid <= radius + 0.1  # the grid is within half a cell diagonal of the exact distance
    return bool(not np.any(unsure) or np.all(scene.clearances(points[unsure]) > radius))


def smooth(scene: Scene, points: np.ndarray, radius: float) -> np.ndarray:
    """Shortcut a polyline (N, 2) greedily wherever the straight segment stays ``radius`` clear."""
    points = np.asarray(points, dtype=float)
    if len(points) <= 2:
        return points
    out = [points[0]]
    i = 0
    while i < len(points) - 1:
        j = len(points) - 1
        while j > i + 1 and not segment_clear(scene, points[i], points[j], radius):
            j -= 1
        out.append(points[j])
        i = j
    return np.array(out)


def plan_path(scene: Scene, start: np.ndarray, goal: np.ndarray, radius: float,
              keep_away: float = 0.0, free: np.ndarray | None = None) -> np.ndarray | None:
    """A smoothed collision-free polyline (N, 2) in metres from ``start`` to ``goal`` for a disc of
    ``radius``, or ``None``. ``keep_away`` (m) adds a cost that pushes the path toward open space."""
    if free is None:
        free = scene.free_mask(radius)
    s, g = scene.cell(start), scene.cell(goal)
    penalty = None
    if keep_away > 0:
        penalty = np.clip(keep_away - scene.clearance, 0.0, None) * (4.0 / max(keep_away, 1e-9))
    cells = astar(free, s, g, penalty)
    if cells is None:
        return None
    points = np.array([scene.cell_center(r, c) for r, c in cells])
    points[0], points[-1] = start, goal
    return smooth(scene, points, radius)


def path_length(points: np.ndarray) -> float:
    """Length (m) of a polyline (N, 2)."""
    return float(np.linalg.norm(np.diff(np.asarray(points), axis=0), axis=1).sum()) if len(points) > 1 else 0.0
