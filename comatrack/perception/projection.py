"""Camera geometry for perception: pixel -> floor, lidar range refinement and multi-view fusion.

All points are in the robot frame (m); boxes are ``(x0, y0, x1, y1)`` pixels. The floor is the plane
z = 0; the lidar is assumed to sit at the robot-frame origin (its rays are bearings about z).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from comatrack.contract import CameraInfo, Detection
from comatrack.geometry import wrap_angle

from .common import l2_normalise, require

NOMINAL_HEIGHT: float = 1.75
"""Nominal person height (m) used when the feet are cut off by the image's bottom edge."""


def ray_plane_point(camera: CameraInfo, pixels: np.ndarray, z: float = 0.0) -> np.ndarray:
    """Robot-frame points (N, 3) where pixel rays (N, 2) cross the plane at height ``z`` (m).

    Rays that do not reach the plane in front of the camera give NaN rows.
    """
    rays = camera.pixel_rays(pixels)
    origin = camera.position
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (z - origin[2]) / rays[:, 2]
    t = np.where(np.isfinite(t) & (t > 0), t, np.nan)
    return origin[None, :] + t[:, None] * rays


def floor_point(camera: CameraInfo, pixel: np.ndarray) -> np.ndarray | None:
    """Floor point (2,) in the robot frame under pixel (2,), or ``None`` when the ray misses the floor."""
    point = ray_plane_point(camera, np.asarray(pixel, dtype=float).reshape(1, 2))[0]
    return None if not np.all(np.isfinite(point)) else point[:2]


def box_floor_point(camera: CameraInfo, box: np.ndarray, pixel_sigma: float = 1.0,
                    height: float = NOMINAL_HEIGHT, bottom_visible: bool = True) -> tuple[np.ndarray, np.ndarray] | None:
    """Floor point (2,) and covariance (2, 2) (m^2) of the object in ``box``.

    Uses the box's bottom centre on the floor; when the bottom touches the image's bottom edge (feet cut
    off) or ``bottom_visible`` is False (feet occluded) it uses the top centre on the plane ``z = height``
    instead. The covariance propagates a
    ``pixel_sigma`` (px) error on that pixel through the projection (finite differences). ``None`` when
    neither ray reaches its plane.
    """
    x0, y0, x1, y1 = (float(v) for v in box)
    u = 0.5 * (x0 + x1)
    truncated = (y1 >= camera.height - 1.0 or not bottom_visible) and y0 > 1.0
    pixel, z = ((u, y0), height) if truncated else ((u, y1), 0.0)
    pixels = np.array([pixel, (pixel[0] + pixel_sigma, pixel[1]), (pixel[0], pixel[1] + pixel_sigma)])
    points = ray_plane_point(camera, pixels, z)[:, :2]
    if not np.all(np.isfinite(points[0])):
        return None
    jac = np.column_stack([points[1] - points[0], points[2] - points[0]])
    if not np.all(np.isfinite(jac)):  # perturbed ray went over the horizon: fall back to a large spread
        spread = max(1.0, float(np.linalg.norm(points[0])))
        return points[0], np.eye(2) * spread ** 2
    cov = jac @ jac.T + np.eye(2) * 1e-4
    return points[0], cov


def feet_hidden(box: np.ndarray, occluders: Sequence[np.ndarray], tolerance: float = 1.0) -> bool:
    """Whether the bottom centre of ``box`` (4,) px lies inside one of the ``occluders`` boxes (each (4,)
    px, within ``tolerance`` px) that reaches lower in the image, i.e. stands nearer on the floor: the
    object's feet are hidden behind it, and the box's bottom edge is the occluder's outline, not the
    floor (pass ``bottom_visible=False`` to :func:`box_floor_point`)."""
    x0, _, x1, y1 = (float(v) for v in box)
    u = 0.5 * (x0 + x1)
    return any(o[0] - tolerance <= u <= o[2] + tolerance and o[1] - tolerance <= y1 <= o[3] + tolerance
               and o[3] > y1 + tolerance for o in occluders)


def box_bearings(camera: CameraInfo, box: np.ndarray, distance: float | None = None) -> tuple[float, float]:
    """Bearing interval (rad, robot frame, about the origin, where the lidar's bearings are taken) spanned
    by the box's left and right edges, as ``(centre, half_width)``, from the pixel rays at the box's mid height.

    A camera off the origin sees an object at another bearing than the lidar does, by up to
    ``asin(offset / distance)``. Given ``distance`` (m from the origin, e.g. the box's floor point's), each
    ray is followed in the floor plane until it is that far from the origin, and the bearing of the point
    reached is taken. Without it, with the camera above the origin, or when a ray cannot get that far, the
    rays' own directions are used; so they are for a box cut by the image's left or right edge, where only
    a sliver of the body shows: followed to the body's distance, its rays land on the body's flank, where
    lidar rays graze it (docs/experiments.md, ``benchmarks/floor_error.py``).
    """
    x0, y0, x1, y1 = (float(v) for v in box)
    v = 0.5 * (y0 + y1)
    directions = camera.pixel_rays(np.array([[x0, v], [x1, v], [0.5 * (x0 + x1), v]]))[:, :2]
    offset = camera.position[:2]
    cut = x0 <= 1.0 or x1 >= camera.width - 1.0
    if distance is not None and np.any(offset != 0.0) and not cut:
        directions = _reached(offset, directions, float(distance))
    angles = np.arctan2(directions[:, 1], directions[:, 0])
    half = 0.5 * abs(float(wrap_angle(angles[0] - angles[1])))
    return float(angles[2]), half


def _reached(origin: np.ndarray, directions: np.ndarray, distance: float) -> np.ndarray:
    """Points (N, 2) where the rays ``origin + t * directions`` (t > 0) are ``distance`` (m) from (0, 0), or
    ``directions`` themselves when a ray has no horizontal part or some ray never gets that far."""
    norms = np.linalg.norm(directions, axis=1, keepdims=True)
    if not np.all(norms > 1e-9):
        return directions
    unit = directions / norms
    along = unit @ origin
    discriminant = along * along - float(origin @ origin) + distance * distance
    if not np.all(discriminant >= 0.0):
        return directions
    t = -along + np.sqrt(discriminant)
    return origin[None, :] + t[:, None] * unit if np.all(t > 0.0) else directions


@dataclass(frozen=True)
class LidarRefiner:
    """Replaces an image-based floor point by the lidar's when a ray hits the object: the body centre
    ``body_radius`` behind the struck surface's mean range, at the surface's mean bearing (its range and
    its bearing both come from the lidar, so a body only partly struck is placed toward the struck part).

    The returns inside the box's bearing and within ``window`` of the image estimate are split into
    surfaces at range gaps wider than a body (``2 body_radius``). The body is the nearest surface, unless
    its centre (nearest return + ``body_radius``) is more than 3 sigma of the image estimate from it while
    another surface's centre is within 3 sigma: then the surface nearest the image estimate. A box's edge
    rays often pass beside a person and strike something nearer that the camera sees next to it, not in
    front of it (AT val episode 7: a corner 1.3 m away pulled a person at 2.4 m to 1.5 m); a vague image
    estimate (a robot's low box) keeps the nearest surface, as a wall behind it would otherwise win.

    ``body_radius`` (m): distance from the struck surface to the body centre; ``window`` (m): how far the
    lidar range may differ from the image estimate (the larger of this and 3 sigma); ``range_sigma`` (m):
    radial standard deviation of the refined point.

    ``cluster_gap`` (m, 0 = off): the surface grows ray by ray beyond the box's bearing while neighbouring
    returns differ in range by at most this, up to ``cluster_extent`` (m) end to end. A body cut by the
    image's side edge, or wider than its box (a robot dog seen from the side, 0.6 m long), is then
    located from all of its returns rather than from the part inside the box, which puts its centre
    too far toward the box.
    """

    body_radius: float = 0.2
    window: float = 1.0
    range_sigma: float = 0.05
    cluster_gap: float = 0.0
    cluster_extent: float = 0.7

    def __post_init__(self) -> None:
        require(self.body_radius >= 0, "body_radius", "must be >= 0")
        require(self.window > 0, "window", "must be > 0")
        require(self.range_sigma > 0, "range_sigma", "must be > 0")
        require(self.cluster_gap >= 0, "cluster_gap", "must be >= 0")
        require(self.cluster_extent > 0, "cluster_extent", "must be > 0")

    def refine(self, floor_xy: np.ndarray, floor_cov: np.ndarray, bearing: tuple[float, float],
               ranges: np.ndarray, angles: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """``(floor_xy (2,), floor_cov (2, 2), refined)`` using lidar rays (N,) inside ``bearing``."""
        surface = self.surface(floor_xy, floor_cov, bearing, ranges, angles, valid)
        if surface is None:
            return floor_xy, floor_cov, False
        return (*self.surface_point(surface, bearing[1], ranges, angles, valid), True)

    def surface_point(self, surface: np.ndarray, half_width: float, ranges: np.ndarray, angles: np.ndarray,
                      valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centre (2,) and covariance (2, 2) of the body whose :meth:`surface` (N,) bool is given, for a box
        ``half_width`` (rad) wide."""
        if self.cluster_gap > 0:
            # the centre comes from the whole body, so its spread stays the box's: a sigma from the grown
            # span would inflate the MPC's keep-out disc around a robot it already locates well
            surface = self._grow(surface, ranges, angles, valid)
        return self.body_point(ranges[surface], angles[surface], half_width)

    def surface(self, floor_xy: np.ndarray, floor_cov: np.ndarray, bearing: tuple[float, float],
                ranges: np.ndarray, angles: np.ndarray, valid: np.ndarray) -> np.ndarray | None:
        """Mask (N,) of the rays that strike the object's surface (see the class docstring), or ``None``
        when no valid ray inside ``bearing`` lies within the window of the image estimate."""
        centre, half = bearing
        inside = valid & (np.abs(wrap_angle(angles - centre)) <= max(half, 1e-3))
        if not np.any(inside):
            return None
        expected = float(np.linalg.norm(floor_xy))
        radial_sigma = float(np.sqrt(max(np.trace(floor_cov), 1e-6)))
        window = max(self.window, 3.0 * radial_sigma)
        candidates = inside & (np.abs(ranges - expected) <= window)
        if not np.any(candidates):
            return None
        depth = 2.0 * self.body_radius
        order = np.flatnonzero(candidates)
        order = order[np.argsort(ranges[order])]
        surfaces = np.split(order, np.flatnonzero(np.diff(ranges[order]) > depth) + 1)  # nearest first
        miss = [abs(float(ranges[rays[0]]) + self.body_radius - expected) for rays in surfaces]
        body = surfaces[0]
        if miss[0] > 3.0 * radial_sigma and min(miss) <= 3.0 * radial_sigma:
            body = surfaces[int(np.argmin(miss))]  # the nearest surface contradicts a confident image estimate
        surface = np.zeros_like(candidates)
        surface[body[ranges[body] <= ranges[body[0]] + depth]] = True
        return surface

    def body_point(self, ranges: np.ndarray, angles: np.ndarray, half_width: float) -> tuple[np.ndarray, np.ndarray]:
        """Centre (2,) and covariance (2, 2) of a body whose surface the rays (K,) strike: ``body_radius``
        behind their mean range, at their mean bearing; tangential spread from the box's ``half_width`` (rad)."""
        angle = mean_bearing(angles)
        distance = float(np.mean(ranges)) + self.body_radius
        direction = np.array([np.cos(angle), np.sin(angle)])
        normal = np.array([-direction[1], direction[0]])
        tangential_sigma = max(distance * max(half_width, 0.01) * 0.5, 0.02)
        cov = (self.range_sigma ** 2) * np.outer(direction, direction) + tangential_sigma ** 2 * np.outer(normal, normal)
        return distance * direction, cov

    def _grow(self, surface: np.ndarray, ranges: np.ndarray, angles: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """The surface (N,) bool extended outward in bearing, one neighbouring ray at a time on alternate
        sides, while each new return lies within ``cluster_gap`` in range of the last one on its side and
        the whole stays within ``cluster_extent`` end to end."""
        # rays in order of bearing about the surface
        order = np.argsort(wrap_angle(angles - mean_bearing(angles[surface])), kind="stable")
        inside = np.flatnonzero(surface[order])
        ends = [int(inside[0]), int(inside[-1])]
        points = ranges[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
        grown = surface.copy()
        open_sides = [True, True]
        while any(open_sides):
            for side, step in ((0, -1), (1, 1)):
                if not open_sides[side]:
                    continue
                nxt = ends[side] + step
                if not 0 <= nxt < len(order):
                    open_sides[side] = False
                    continue
                ray, last, other = order[nxt], order[ends[side]], order[ends[1 - side]]
                if (not valid[ray] or abs(ranges[ray] - ranges[last]) > self.cluster_gap
                        or np.linalg.norm(points[ray] - points[other]) > self.cluster_extent):
                    open_sides[side] = False
                    continue
                grown[ray] = True
                ends[side] = nxt
        return grown


def mean_bearing(angles: np.ndarray) -> float:
    """Circular mean (rad) of bearings (N,) rad."""
    return float(np.arctan2(np.mean(np.sin(angles)), np.mean(np.cos(angles))))


def refiners_by_label(person_radius: float, robot_radius: float, robot_cluster_gap: float = 0.0
                      ) -> dict[str, LidarRefiner]:
    """One :class:`LidarRefiner` per detection label: a person's body and a robot's differ in how far
    their centre lies behind the surface the lidar strikes (m); ``robot_cluster_gap`` (m) lets a robot's
    surface grow past its box (see :class:`LidarRefiner`)."""
    return {"person": LidarRefiner(body_radius=person_radius),
            "robot": LidarRefiner(body_radius=robot_radius, cluster_gap=robot_cluster_gap)}


def fuse_views(detections: Sequence[Detection], distance: float = 0.6) -> list[Detection]:
    """Merge detections of one object seen in different views into one detection.

    Two detections merge when they carry the same label, come from different views and their floor points
    are within ``distance`` (m). The merged detection keeps the view and box of its largest member, the top
    score, the covariance-weighted floor point, the mean (re-normalised) embedding, and lists every member's
    ``(view, box)`` in ``extra["parts"]``. Detections without a floor point pass through unchanged (with
    ``parts``). Greedy, highest score first.
    """
    require(distance > 0, "distance", "must be > 0")
    order = sorted(range(len(detections)), key=lambda i: -detections[i].score)
    groups: list[list[int]] = []
    for i in order:
        det = detections[i]
        placed = False
        if det.floor_xy is not None:
            for group in groups:
                head = detections[group[0]]
                if (head.floor_xy is not None and head.label == det.label
                        and det.view not in {detections[j].view for j in group}
                        and float(np.linalg.norm(head.floor_xy - det.floor_xy)) < distance):
                    group.append(i)
                    placed = True
                    break
        if not placed:
            groups.append([i])
    return [_merge([detections[i] for i in group]) for group in groups]


def _merge(members: list[Detection]) -> Detection:
    parts = tuple(part for det in members for part in det.extra.get("parts", ((det.view, np.asarray(det.box)),)))
    if len(members) == 1:
        det = members[0]
        return replace(det, extra={**det.extra, "parts": parts})
    areas = [float((d.box[2] - d.box[0]) * (d.box[3] - d.box[1])) for d in members]
    main = members[int(np.argmax(areas))]
    infos = [np.linalg.inv(d.floor_cov if d.floor_cov is not None else np.eye(2)) for d in members]
    cov = np.linalg.inv(sum(infos))
    xy = cov @ sum(info @ d.floor_xy for info, d in zip(infos, members))
    embeddings = [d.embedding for d in members if d.embedding is not None]
    embedding = l2_normalise(np.mean(embeddings, axis=0)) if embeddings else None
    return replace(main, score=max(d.score for d in members), floor_xy=xy, floor_cov=cov,
                   embedding=embedding, extra={**main.extra, "parts": parts})


def locate(camera: CameraInfo, box: np.ndarray, lidar: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
           refiner: LidarRefiner | None, pixel_sigma: float = 1.0, height: float = NOMINAL_HEIGHT,
           bottom_visible: bool = True) -> tuple[np.ndarray | None, np.ndarray | None, bool]:
    """Floor point (2,), covariance (2, 2) and whether lidar refined it, for an object in ``box``
    (``height`` m tall; see :func:`box_floor_point` for ``bottom_visible``).

    ``lidar`` is ``(ranges, angles, valid)`` from :func:`comatrack.perception.common.clean_lidar`;
    ``(None, None, False)`` when the box cannot be put on the floor.
    """
    located = box_floor_point(camera, box, pixel_sigma, height, bottom_visible)
    if located is None:
        return None, None, False
    xy, cov = located
    if lidar is None or refiner is None:
        return xy, cov, False
    return refiner.refine(xy, cov, box_bearings(camera, box, float(np.linalg.norm(xy))), *lidar)


def cylinder_silhouette(camera: CameraInfo, xy: np.ndarray, radius: float, z0: float, z1: float) -> np.ndarray | None:
    """Pixels (4, 2) of the corners of a vertical cylinder's silhouette at floor point ``xy`` (m) between
    heights ``z0``..``z1`` (not clipped); ``None`` when it is behind the camera."""
    centre = np.asarray(xy, dtype=float)
    d = centre - camera.position[:2]
    dist = float(np.linalg.norm(d))
    if dist < 1e-6:
        return None
    n = np.array([-d[1], d[0]]) / dist * radius
    pts = np.array([[*(centre + n), z0], [*(centre - n), z0], [*(centre + n), z1], [*(centre - n), z1]])
    uv, depth = camera.project(pts)
    return None if np.any(depth < 0.1) else uv


def cylinder_box(camera: CameraInfo, xy: np.ndarray, radius: float, z0: float, z1: float) -> np.ndarray | None:
    """Pixel box (4,) of a vertical cylinder at floor point ``xy`` (m) between heights ``z0``..``z1``,
    clipped to the image; ``None`` when it is behind the camera or outside the image."""
    uv = cylinder_silhouette(camera, xy, radius, z0, z1)
    if uv is None:
        return None
    x0, y0 = np.clip(uv.min(axis=0), 0, [camera.width, camera.height])
    x1, y1 = np.clip(uv.max(axis=0), 0, [camera.width, camera.height])
    if x1 - x0 < 1.0 or y1 - y0 < 1.0:
        return None
    return np.array([x0, y0, x1, y1])
