"""Procedural indoor scenes: rooms on a grid, a corridor, doorways, furniture and an occupancy grid.

A scene is a pure function of ``(seed, SceneParams)``; episodes store both, so the world rebuilds the
same floor plan anywhere. All geometry is axis-aligned boxes extruded from the floor.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import ndimage

WALL_THICKNESS = 0.15
WALL_HEIGHT = 2.5
GRID_RESOLUTION = 0.1
"""Occupancy-grid cell size (m)."""

WALL_COLOURS = ((0.82, 0.78, 0.70), (0.70, 0.76, 0.82), (0.85, 0.85, 0.82), (0.62, 0.66, 0.60),
                (0.80, 0.70, 0.62), (0.74, 0.70, 0.80))
FLOOR_COLOURS = ((0.45, 0.40, 0.35), (0.55, 0.55, 0.55), (0.38, 0.42, 0.48), (0.50, 0.45, 0.38),
                 (0.60, 0.58, 0.52))
FURNITURE_KINDS = {
    # name: (size_x, size_y, height, colour)
    "table": (1.2, 0.8, 0.75, (0.55, 0.36, 0.20)),
    "sofa": (1.8, 0.8, 0.85, (0.30, 0.32, 0.45)),
    "shelf": (1.0, 0.4, 1.9, (0.45, 0.30, 0.18)),
    "cabinet": (0.8, 0.6, 1.2, (0.70, 0.70, 0.66)),
    "plant": (0.45, 0.45, 1.3, (0.20, 0.45, 0.22)),
    "crate": (0.6, 0.6, 0.6, (0.60, 0.50, 0.30)),
}


@dataclass(frozen=True)
class SceneParams:
    """Knobs of the floor-plan generator (ranges are sampled per scene)."""

    rooms_x: tuple[int, int] = (2, 3)
    rooms_y: tuple[int, int] = (2, 3)
    room_size: tuple[float, float] = (4.5, 6.5)
    corridor_width: tuple[float, float] = (2.2, 2.8)
    corridor_probability: float = 0.5
    door_width: tuple[float, float] = (1.2, 1.6)
    extra_door_probability: float = 0.35
    furniture_per_room: tuple[int, int] = (1, 4)

    def __post_init__(self) -> None:
        for name in ("rooms_x", "rooms_y", "room_size", "corridor_width", "door_width", "furniture_per_room"):
            low, high = getattr(self, name)
            if low > high or low < 0:
                raise ValueError(f"SceneParams.{name} must be a (low, high) range with 0 <= low <= high")
        if self.rooms_x[0] < 1 or self.rooms_y[0] < 1:
            raise ValueError("SceneParams.rooms_x and rooms_y need at least one room")
        if self.door_width[0] < 0.9:
            raise ValueError("SceneParams.door_width must be at least 0.9 m so robots fit through")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict) -> "SceneParams":
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


@dataclass(frozen=True)
class Block:
    """An axis-aligned box on the floor: centre (x, y), half extents (hx, hy), height (m), colour."""

    name: str
    kind: str
    center: tuple[float, float]
    half_extents: tuple[float, float]
    height: float
    colour: tuple[float, float, float]


@dataclass
class Scene:
    """A generated floor plan. ``occupancy`` (ny, nx) is True where walls or furniture stand;
    ``clearance`` (ny, nx) is the distance (m) from each cell centre to the nearest occupied cell."""

    seed: int
    params: SceneParams
    size: tuple[float, float]
    rooms: list[tuple[float, float, float, float]]
    blocks: list[Block]
    wall_colour: tuple[float, float, float]
    floor_colour: tuple[float, float, float]
    occupancy: np.ndarray = field(repr=False)
    clearance: np.ndarray = field(repr=False)

    def cell(self, xy: np.ndarray) -> tuple[int, int]:
        """Grid index ``(row, col)`` of a world point, clipped to the grid."""
        col = int(np.clip(xy[0] / GRID_RESOLUTION, 0, self.occupancy.shape[1] - 1))
        row = int(np.clip(xy[1] / GRID_RESOLUTION, 0, self.occupancy.shape[0] - 1))
        return row, col

    def cell_center(self, row: int, col: int) -> np.ndarray:
        return np.array([(col + 0.5) * GRID_RESOLUTION, (row + 0.5) * GRID_RESOLUTION])

    def clearance_at(self, xy: np.ndarray) -> float:
        """Exact distance (m) from a point to the nearest wall or furniture box."""
        return float(self.clearances(np.asarray(xy, dtype=float)[None])[0])

    def is_clear(self, xy: np.ndarray, radius: float) -> bool:
        """Whether a disc of ``radius`` (m) at ``xy`` touches no block."""
        return self.touching(xy, radius) is None

    def touching(self, xy: np.ndarray, radius: float) -> int | None:
        """Index of a block a disc of ``radius`` (m) at ``xy`` overlaps (the nearest), or ``None``.

        The grid answers when it can (its cell-centre clearance is within half a cell diagonal of the
        exact distance); otherwise the exact box distances decide."""
        col, row = int(xy[0] / GRID_RESOLUTION), int(xy[1] / GRID_RESOLUTION)
        if 0 <= row < self.clearance.shape[0] and 0 <= col < self.clearance.shape[1]:
            if self.clearance[row, col] > radius + 0.1:
                return None
        d = np.abs(np.asarray(xy, dtype=float) - self._centers) - self._halves
        exact = np.sqrt((np.maximum(d, 0.0) ** 2).sum(axis=1)) + np.minimum(d.max(axis=1), 0.0)
        index = int(np.argmin(exact))
        return index if exact[index] <= radius else None

    def clearances(self, points: np.ndarray) -> np.ndarray:
        """Exact distances (N,) from points (N, 2) to the nearest block (m); negative inside one."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        d = np.abs(points[:, None, :] - self._centers[None]) - self._halves[None]
        outside = np.linalg.norm(np.maximum(d, 0.0), axis=2)
        inside = np.minimum(d.max(axis=2), 0.0)
        return (outside + inside).min(axis=1)

    def free_mask(self, radius: float) -> np.ndarray:
        """Cells whose centre keeps at least ``radius`` (m) from every block."""
        return self.clearance > radius

    def __post_init__(self) -> None:
        self._centers = np.array([b.center for b in self.blocks], dtype=float)
        self._halves = np.array([b.half_extents for b in self.blocks], dtype=float)


def _room_sizes(count: int, rng: np.random.Generator, params: SceneParams) -> list[float]:
    """Widths (or depths) of ``count`` rooms side by side (m)."""
    return [float(rng.uniform(*params.room_size)) for _ in range(count)]


def generate_scene(seed: int, params: SceneParams | None = None) -> Scene:
    """Build the floor plan for ``seed``: a grid of rooms (one row may be a corridor) joined by doorways
    along a random spanning tree plus extra doors, with furniture that never blocks a doorway."""
    params = params or SceneParams()
    rng = np.random.default_rng([int(seed), 0x5CE4E])
    nx = int(rng.integers(params.rooms_x[0], params.rooms_x[1] + 1))
    ny = int(rng.integers(params.rooms_y[0], params.rooms_y[1] + 1))
    widths = _room_sizes(nx, rng, params)
    heights = _room_sizes(ny, rng, params)
    corridor_row = -1
    if ny >= 2 and rng.random() < params.corridor_probability:
        corridor_row = int(rng.integers(ny))
        heights[corridor_row] = float(rng.uniform(*params.corridor_width))
    xs = np.concatenate([[0.0], np.cumsum(widths)])
    ys = np.concatenate([[0.0], np.cumsum(heights)])
    size = (float(xs[-1]), float(ys[-1]))
    wall_colour = WALL_COLOURS[int(rng.integers(len(WALL_COLOURS)))]
    floor_colour = FLOOR_COLOURS[int(rng.integers(len(FLOOR_COLOURS)))]
    wall_colour = tuple(float(np.clip(c + rng.uniform(-0.05, 0.05), 0, 1)) for c in wall_colour)

    # Which neighbouring cells are joined: a random spanning tree (so every room is reachable) plus extras.
    edges = [((i, j), (i + 1, j)) for i in range(nx - 1) for j in range(ny)]
    edges += [((i, j), (i, j + 1)) for i in range(nx) for j in range(ny - 1)]
    order = rng.permutation(len(edges))
    parent = {(i, j): (i, j) for i in range(nx) for j in range(ny)}

    def find(c):
        while parent[c] != c:
            c = parent[c]
        return c

    doors: set[int] = set()
    for k in order:
        a, b = edges[k]
        if find(a) != find(b):
            parent[find(a)] = find(b)
            doors.add(int(k))
        elif rng.random() < params.extra_door_probability:
            doors.add(int(k))

    blocks: list[Block] = []
    t = WALL_THICKNESS / 2

    def wall(name: str, x0: float, y0: float, x1: float, y1: float) -> None:
        if x1 - x0 < 1e-6 or y1 - y0 < 1e-6:
            return
        blocks.append(Block(name, "wall", ((x0 + x1) / 2, (y0 + y1) / 2), ((x1 - x0) / 2, (y1 - y0) / 2),
                            WALL_HEIGHT, wall_colour))

    wall("wall_south", -t, -t, size[0] + t, t)
    wall("wall_north", -t, size[1] - t, size[0] + t, size[1] + t)
    wall("wall_west", -t, -t, t, size[1] + t)
    wall("wall_east", size[0] - t, -t, size[0] + t, size[1] + t)
    door_zones: list[tuple[float, float]] = []
    for k, ((i, j), (i2, j2)) in enumerate(edges):
        in_corridor = j == corridor_row and j2 == corridor_row
        if in_corridor:
            continue  # the corridor row is one open space
        vertical = i2 == i + 1  # a wall at x = xs[i+1] across row j, else at y = ys[j+1] across column i
        at, lo, hi = (xs[i + 1], ys[j], ys[j + 1]) if vertical else (ys[j + 1], xs[i], xs[i + 1])

        def segment(a: float, b: float, name: str) -> None:
            if vertical:
                wall(name, at - t, a, at + t, b)
            else:
                wall(name, a, at - t, b, at + t)

        name = f"wall_{i}_{j}_{i2}_{j2}"
        if k in doors:
            width = float(rng.uniform(*params.door_width))
            start = float(rng.uniform(lo + 0.4, hi - 0.4 - width))
            segment(lo, start, name + "_a")
            segment(start + width, hi, name + "_b")
            mid = start + width / 2
            door_zones.append((at, mid) if vertical else (mid, at))
        else:
            segment(lo, hi, name)

    rooms = [(float(xs[i]), float(ys[j]), float(xs[i + 1]), float(ys[j + 1])) for j in range(ny) for i in range(nx)]
    grid_shape = (int(np.ceil(size[1] / GRID_RESOLUTION)), int(np.ceil(size[0] / GRID_RESOLUTION)))
    occupancy = _rasterize(blocks, grid_shape)
    furniture_count = 0
    for j in range(ny):
        for i in range(nx):
            if j == corridor_row:
                continue
            x0, y0, x1, y1 = xs[i], ys[j], xs[i + 1], ys[j + 1]
            for _ in range(int(rng.integers(params.furniture_per_room[0], params.furniture_per_room[1] + 1))):
                kind = list(FURNITURE_KINDS)[int(rng.integers(len(FURNITURE_KINDS)))]
                sx, sy, height, colour = FURNITURE_KINDS[kind]
                if rng.random() < 0.5:
                    sx, sy = sy, sx
                against_wall = rng.random() < 0.6
                for _attempt in range(10):
                    if against_wall:
                        side = int(rng.integers(4))
                        cx = rng.uniform(x0 + t + sx / 2, x1 - t - sx / 2)
                        cy = rng.uniform(y0 + t + sy / 2, y1 - t - sy / 2)
                        cx = [x0 + t + sx / 2 + 0.02, x1 - t - sx / 2 - 0.02, cx, cx][side]
                        cy = [cy, cy, y0 + t + sy / 2 + 0.02, y1 - t - sy / 2 - 0.02][side]
                    else:
                        cx = rng.uniform(x0 + 1.2 + sx / 2, x1 - 1.2 - sx / 2) if x1 - x0 > 2.4 + sx else (x0 + x1) / 2
                        cy = rng.uniform(y0 + 1.2 + sy / 2, y1 - 1.2 - sy / 2) if y1 - y0 > 2.4 + sy else (y0 + y1) / 2
                    if any(abs(cx - dx) < sx / 2 + 1.3 and abs(cy - dy) < sy / 2 + 1.3 for dx, dy in door_zones):
                        continue
                    shade = float(rng.uniform(0.85, 1.15))
                    block = Block(f"furniture_{furniture_count}", kind, (float(cx), float(cy)), (sx / 2, sy / 2),
                                  height, tuple(float(np.clip(c * shade, 0, 1)) for c in colour))
                    trial = occupancy | _rasterize([block], grid_shape)
                    if _connected(trial, rooms, grid_shape):
                        blocks.append(block)
                        occupancy = trial
                        furniture_count += 1
                        break
    clearance = ndimage.distance_transform_edt(~occupancy) * GRID_RESOLUTION
    return Scene(int(seed), params, size, rooms, blocks, wall_colour, floor_colour, occupancy, clearance)


def _rasterize(blocks: list[Block], shape: tuple[int, int]) -> np.ndarray:
    grid = np.zeros(shape, dtype=bool)
    for b in blocks:
        (cx, cy), (hx, hy) = b.center, b.half_extents
        c0, c1 = int(np.floor((cx - hx) / GRID_RESOLUTION)), int(np.ceil((cx + hx) / GRID_RESOLUTION))
        r0, r1 = int(np.floor((cy - hy) / GRID_RESOLUTION)), int(np.ceil((cy + hy) / GRID_RESOLUTION))
        grid[max(r0, 0):max(r1, 0), max(c0, 0):max(c1, 0)] = True
    return grid


def _connected(occupancy: np.ndarray, rooms: list, shape: tuple[int, int]) -> bool:
    """True when every room's free space (with robot clearance) is one connected component."""
    clearance = ndimage.distance_transform_edt(~occupancy) * GRID_RESOLUTION
    free = clearance > 0.45
    labels, count = ndimage.label(free)
    if count == 0:
        return False
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    main = int(np.argmax(sizes))
    # each room must keep most of its free area in the main component
    for x0, y0, x1, y1 in rooms:
        r0, r1 = int(y0 / GRID_RESOLUTION), int(y1 / GRID_RESOLUTION)
        c0, c1 = int(x0 / GRID_RESOLUTION), int(x1 / GRID_RESOLUTION)
        room = labels[r0:r1, c0:c1]
        free_cells = np.count_nonzero(room)
        if free_cells == 0 or np.count_nonzero(room == main) < 0.95 * free_cells:
            return False
    return True
