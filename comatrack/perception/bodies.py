"""Telling apart, with the lidar, two people whom one box covers.

A centre-heatmap detector gives one box between two people who touch: a look-alike stepping out from
behind the target, seen from the robot, is one blob until they part (docs/experiments.md, "Results":
where the identity goes in closed loop). The lidar still sees two bodies: their surfaces differ in
range where one hides the other, and side by side their returns run twice a body wide.
:class:`BodySplitter` cuts the scan into person-sized bodies and gives a box one floor point per body
inside it, where :class:`~.projection.LidarRefiner` would give one point between them.

Ranges (m) and bearings (rad) are the lidar's, in the robot frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from comatrack.contract import CameraInfo, Detection
from comatrack.geometry import wrap_angle

from .classical import cluster_scan
from .common import require
from .projection import (NOMINAL_HEIGHT, LidarRefiner, box_bearings, box_floor_point, cylinder_box, locate,
                         mean_bearing)


@dataclass(frozen=True)
class ScanBodies:
    """The bodies of one scan: ray indices of each (bearing order) and the body of each ray (N,) int
    (-1: none)."""

    rays: list[np.ndarray]
    body_of: np.ndarray


@dataclass(frozen=True)
class BodySplitter:
    """Splits a person's lidar surface into the bodies it strikes.

    ``jump`` (m): a range step between neighbouring rays this large ends a body (one person half behind
    another is 0.2-0.3 m farther); ``split_width`` (m): a run of returns wider than this end to end (a
    person's visible arc is at most ~0.4 m) holds two people side by side and is cut in two, at its
    largest range step (in the middle when no step exceeds a third of ``jump``); ``structure_width``
    (m): runs wider than this are walls or furniture and never split a box; ``reach``: a body counts as
    inside a box when its mean bearing is within ``reach`` times the box's half-width of the box's
    centre; ``duplicate_distance`` (m): a person detection this close to a higher-scoring one of the
    same view is the same body and is dropped; ``depth`` (m, 0 = off): bodies the box's rays strike up
    to this much farther than the surface's nearest return count too (someone 0.5 m behind another,
    showing beside them), not only those of the surface.
    """

    jump: float = 0.15
    split_width: float = 0.5
    structure_width: float = 1.1
    reach: float = 1.5
    duplicate_distance: float = 0.25
    depth: float = 0.0

    def __post_init__(self) -> None:
        require(self.jump > 0, "jump", "must be > 0")
        require(self.split_width > 0, "split_width", "must be > 0")
        require(self.structure_width > self.split_width, "structure_width", "must be > split_width")
        require(self.reach > 0, "reach", "must be > 0")
        require(self.duplicate_distance >= 0, "duplicate_distance", "must be >= 0")
        require(self.depth >= 0, "depth", "must be >= 0")

    def bodies(self, ranges: np.ndarray, angles: np.ndarray, valid: np.ndarray) -> ScanBodies:
        """The person-sized bodies of a scan (N,), walls and furniture left out."""
        found = []
        for cluster, _ in cluster_scan(ranges, angles, valid, range_jump=self.jump):
            width = cluster.width
            if width > self.structure_width:
                continue
            rays = cluster.indices  # in bearing order
            if width > self.split_width and len(rays) >= 4:
                steps = np.abs(np.diff(ranges[rays]))
                cut = int(np.argmax(steps)) + 1 if steps.max() > self.jump / 3 else len(rays) // 2
                found += [rays[:cut], rays[cut:]]
            else:
                found.append(rays)
        body_of = np.full(len(ranges), -1)
        for index, rays in enumerate(found):
            body_of[rays] = index
        return ScanBodies(found, body_of)

    def split(self, refiner: LidarRefiner, surface: np.ndarray, bearing: tuple[float, float],
              lidar: tuple[np.ndarray, np.ndarray, np.ndarray], bodies: ScanBodies
              ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Floor point (2,) and covariance (2, 2) of each body inside the box when its ``surface`` (N,)
        bool (:meth:`~.projection.LidarRefiner.surface`; with ``depth``, and the rays behind it) strikes
        two or more; ``[]`` otherwise."""
        ranges, angles, valid = lidar
        centre, half = bearing
        if self.depth > 0:
            in_box = valid & (np.abs(wrap_angle(angles - centre)) <= half)
            surface = surface | (in_box & (ranges <= float(ranges[surface].min()) + self.depth))
        struck = np.unique(bodies.body_of[surface])
        if np.sum(struck >= 0) < 2:
            return []
        inside = [rays for rays in (bodies.rays[k] for k in struck if k >= 0)
                  if abs(float(wrap_angle(mean_bearing(angles[rays]) - centre))) <= self.reach * half]
        if len(inside) < 2:
            return []
        return [refiner.body_point(ranges[rays], angles[rays], half) for rays in inside]

    def drop_duplicates(self, detections: Sequence[Detection]) -> list[Detection]:
        """``detections`` of one view, highest score first, without the people within
        ``duplicate_distance`` of one kept before them: two people cannot stand that close, so it is the
        same body twice (a split-off point, or a second box nested in the first)."""
        kept: list[Detection] = []
        for det in sorted(detections, key=lambda d: -d.score):
            if det.label == "person" and det.floor_xy is not None and any(
                    other.label == "person" and other.floor_xy is not None
                    and float(np.linalg.norm(other.floor_xy - det.floor_xy)) < self.duplicate_distance
                    for other in kept):
                continue
            kept.append(det)
        return kept


def locate_bodies(camera: CameraInfo, box: np.ndarray, lidar: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
                  refiner: LidarRefiner | None, splitter: BodySplitter | None = None,
                  bodies: ScanBodies | None = None, pixel_sigma: float = 1.0, height: float = NOMINAL_HEIGHT,
                  bottom_visible: bool = True
                  ) -> list[tuple[np.ndarray, np.ndarray | None, np.ndarray | None, bool, bool]]:
    """``(box, floor_xy, floor_cov, refined, split)`` of each body in ``box``: one per body that
    ``splitter`` finds among ``bodies`` (:meth:`BodySplitter.bodies` of the same ``lidar``), ``split``
    True, its box the columns its silhouette fills and ``box``'s rows; otherwise ``box`` with the point
    :func:`~.projection.locate` gives (``bottom_visible`` as there)."""
    if splitter is None or bodies is None or lidar is None or refiner is None:
        return [(box, *locate(camera, box, lidar, refiner, pixel_sigma, height, bottom_visible), False)]
    located = box_floor_point(camera, box, pixel_sigma, height, bottom_visible)
    if located is None:
        return [(box, None, None, False, False)]
    xy, cov = located
    bearing = box_bearings(camera, box, float(np.linalg.norm(xy)))
    surface = refiner.surface(xy, cov, bearing, *lidar)
    if surface is None:
        return [(box, xy, cov, False, False)]
    parts = splitter.split(refiner, surface, bearing, lidar, bodies)
    if not parts:
        return [(box, *refiner.surface_point(surface, bearing[1], *lidar), True, False)]
    return [(_body_box(camera, box, part_xy, refiner.body_radius, height), part_xy, part_cov, True, True)
            for part_xy, part_cov in parts]


def _body_box(camera: CameraInfo, box: np.ndarray, xy: np.ndarray, radius: float, height: float) -> np.ndarray:
    """Box (4,) px of a body at floor point ``xy`` (m), ``2 radius`` (m) wide: the columns its silhouette
    fills, the rows of the ``box`` it was split from (``box`` itself when the silhouette is off the image)."""
    silhouette = cylinder_box(camera, xy, radius, 0.0, height)
    if silhouette is None:
        return np.asarray(box, dtype=float)
    return np.array([silhouette[0], box[1], silhouette[2], box[3]], dtype=float)
