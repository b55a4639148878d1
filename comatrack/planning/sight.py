"""Line of sight and free straight paths from a planar lidar scan (robot frame, metres).

The scan's returns, taken in ray order, are joined into wall segments wherever two neighbouring returns
lie at most ``max_gap`` apart, so a wall blocks a sight line even between two rays. Used by the
``pursuit`` proposer to find a place from which a target hidden behind a corner is in view again;
:func:`~comatrack.geometry.point_segment_distance` (re-exported here) also serves the ``mpc`` filter.
"""

from __future__ import annotations

import numpy as np

from comatrack.geometry import point_segment_distance

__all__ = ["point_segment_distance", "segments_blocked", "wall_end_points", "wall_segments"]


def wall_segments(ranges: np.ndarray, angles: np.ndarray, max_range: float, max_gap: float = 0.6,
                  ignore: np.ndarray | None = None, ignore_radius: float = 0.0) -> np.ndarray:
    """Wall segments (S, 2, 2) joining neighbouring lidar returns (in ray order, wrapping around).

    Rays that hit nothing (``>= max_range`` or not finite) break the chain, as do returns within
    ``ignore_radius`` of ``ignore``: a point (2,), or a segment (2, 2) from one point to another (e.g. the
    target's own body, over the path it walks from where it is to where it is predicted)."""
    r = np.asarray(ranges, dtype=float).reshape(-1)
    a = np.asarray(angles, dtype=float).reshape(-1)
    if r.shape != a.shape:
        raise ValueError(f"lidar ranges {r.shape} and angles {a.shape} differ in length")
    if len(r) < 2:
        return np.zeros((0, 2, 2))
    hit = np.isfinite(r) & np.isfinite(a) & (r >= 0) & (r < max_range)
    points = np.column_stack([np.where(hit, r, 0.0) * np.cos(a), np.where(hit, r, 0.0) * np.sin(a)])
    if ignore is not None and ignore_radius > 0:
        ends = np.asarray(ignore, float)
        if ends.shape not in ((2,), (2, 2)):
            raise ValueError(f"ignore must be a point (2,) or a segment (2, 2), got shape {ends.shape}")
        if ends.ndim == 1:  # a point (per step in pursuit's sight check: the plain distance, no projection)
            hit &= np.hypot(*(points - ends.reshape(1, 2)).T) > ignore_radius
        else:
            hit &= point_segment_distance(points, ends[:1], ends[1:])[0] > ignore_radius
    order = np.argsort(a, kind="stable")
    points, hit = points[order], hit[order]
    nxt = np.roll(np.arange(len(points)), -1)
    joined = hit & hit[nxt] & (np.hypot(*(points - points[nxt]).T) <= max_gap)
    return np.stack([points[joined], points[nxt][joined]], axis=1)


def segments_blocked(starts: np.ndarray, ends: np.ndarray, walls: np.ndarray, clearance: float = 0.0) -> np.ndarray:
    """(K,) bool: whether the segment ``starts[k] -> ends[k]`` (K, 2) crosses a wall (S, 2, 2) or passes
    within ``clearance`` (m) of a wall segment's end points."""
    starts, ends = np.asarray(starts, float).reshape(-1, 2), np.asarray(ends, float).reshape(-1, 2)
    if len(walls) and len(starts):  # a wall outside the segments' bounding box (plus clearance) meets none
        low = np.minimum(starts, ends).min(axis=0) - clearance
        high = np.maximum(starts, ends).max(axis=0) + clearance
        walls = walls[np.all((walls.max(axis=1) >= low) & (walls.min(axis=1) <= high), axis=1)]
    if len(walls) == 0:
        return np.zeros(len(starts), dtype=bool)
    p, r = starts[:, None, :], (ends - starts)[:, None, :]  # (K, 1, 2)
    q, s = walls[None, :, 0, :], (walls[:, 1] - walls[:, 0])[None]  # (1, S, 2)
    cross = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]  # (K, S)
    qp = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / cross
        u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / cross
    crossing = (np.abs(cross) > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    blocked = crossing.any(axis=1)
    open_rows = np.flatnonzero(~blocked)
    if clearance > 0 and len(open_rows):  # only segments no wall crosses
        gaps = point_segment_distance(wall_end_points(walls), starts[open_rows], ends[open_rows])
        blocked[open_rows] = gaps.min(axis=1) < clearance
    return blocked


def wall_end_points(walls: np.ndarray) -> np.ndarray:
    """The end points (P, 2) of wall segments (S, 2, 2): every start, and every end that is not the next
    segment's start (the joints of a chain of :func:`wall_segments`, which wraps around, listed once).
    Every end point is there, so a minimum distance over them is that over all end points; ``np.unique``
    on rows would cost several times more."""
    starts, ends = walls[:, 0], walls[:, 1]
    shared = (ends == np.roll(starts, -1, axis=0)).all(axis=1)
    return np.concatenate([starts, ends[~shared]])
