"""Classical detector: lidar clusters of person/robot width, projected into the views, verified by image cues.

1. The scan is split into clusters at range jumps; a cluster whose chord is at most ``max_width`` and which
   stands in front of at least one neighbour is a candidate body.
2. Its centre (cluster mean pushed back by ``body_radius``) is projected as a person-sized cylinder into
   every view that sees it; a robot's centre is pushed back by ``robot_body_radius`` instead.
3. A person has skin in its head window; a robot (no skin) is a short blob that contrasts with what is
   above it. Anything else (a wall edge, furniture) is dropped.
A body seen by two cameras yields one detection (the parts are fused by construction).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import cv2
import numpy as np

from comatrack.contract import VIEWS, CameraInfo, Detection, Observation
from comatrack.geometry import norm2
from comatrack.registry import register

from .appearance import skin_image
from .common import check_cameras, check_images, clean_lidar, make_config, require
from .projection import LidarRefiner, box_bearings, fuse_views, ray_plane_point


@dataclass(frozen=True)
class LidarCluster:
    """A run of consecutive lidar hits: points (K, 2) m in the robot frame and its ray indices (K,)
    (read-only views when made by :func:`cluster_scan`)."""

    points: np.ndarray
    indices: np.ndarray

    @property
    def width(self) -> float:
        (x0, y0), (x1, y1) = self.points[0].tolist(), self.points[-1].tolist()
        return norm2(x1 - x0, y1 - y0)


def cluster_scan(ranges: np.ndarray, angles: np.ndarray, valid: np.ndarray, jump: float = 0.3,
                 min_separation: float = 0.2, known: np.ndarray | None = None,
                 both_sides: bool = False, range_jump: float | None = None) -> list[tuple[LidarCluster, bool]]:
    """Clusters of a scan and whether each stands in front of its neighbours by ``min_separation``: of at
    least one (default) or, with ``both_sides``, of both, where a neighbour much nearer (an occluder,
    ``3 * min_separation``) also counts, since the body is then only half visible.

    ``valid`` marks rays that hit something; ``known`` (default: all finite rays) marks rays whose reading
    can be trusted at all: a known ray that is not valid read "no return" (far away), an unknown one (NaN)
    is skipped as if absent. In angle order, a cluster breaks at a no-return ray or where consecutive hits
    are more than ``jump`` m apart (with ``range_jump``, where their ranges differ by more than that, m,
    however far apart the rays are across); the scan is circular, so a cluster may wrap around +-pi.
    """
    known = np.isfinite(ranges) & np.isfinite(angles) if known is None else known
    keep = np.nonzero(known | valid)[0]
    keep = keep[np.argsort(angles[keep])]
    r, a, ok = ranges[keep], angles[keep], valid[keep]
    n = len(r)
    if n == 0 or not np.any(ok):
        return []
    pts = np.column_stack([np.where(ok, r, 0.0) * np.cos(a), np.where(ok, r, 0.0) * np.sin(a)])
    if range_jump is None:
        gap = pts - np.concatenate([pts[1:], pts[:1]])  # to the next ray, wrapping round
        near = np.sqrt(gap[:, 0] ** 2 + gap[:, 1] ** 2) <= jump
    else:
        near = np.abs(r - np.concatenate([r[1:], r[:1]])) <= range_jump
    link = ok & np.concatenate([ok[1:], ok[:1]]) & near  # i joins i+1
    if np.all(link):
        return []  # one closed contour (a round room): no object in front of anything
    start = int(np.nonzero(~link)[0][0] + 1) % n  # first ray after a break
    order = (start + np.arange(n)) % n  # rays from there round the circle; the last one is a break
    cluster_of = np.concatenate([[0], np.cumsum(~link[order])[:-1]])  # breaks before each position
    members = order[ok[order]]  # hit rays in cluster order
    ids = cluster_of[ok[order]]
    first = np.flatnonzero(np.concatenate([[True], ids[1:] != ids[:-1]]))
    last = np.concatenate([first[1:], [len(ids)]]) - 1
    mean_range = np.add.reduceat(r[members], first) / (last - first + 1)
    before, after = (members[first] - 1) % n, (members[last] + 1) % n
    behind = np.stack([~ok[j] | (r[j] > mean_range + min_separation) for j in (before, after)])
    if both_sides:
        occluder = np.stack([ok[j] & (r[j] < mean_range - 3 * min_separation) for j in (before, after)])
        in_front = np.all(behind | occluder, axis=0) & np.any(behind, axis=0)
    else:
        in_front = np.any(behind, axis=0)
    # gathered once: each cluster is a (read-only) slice of the hit rays in cluster order
    points, indices = pts[members], keep[members]
    points.setflags(write=False)
    indices.setflags(write=False)
    return [(LidarCluster(points[f:l + 1], indices[f:l + 1]), front)
            for f, l, front in zip(first.tolist(), last.tolist(), in_front.tolist())]


_PROJECTIONS: dict[bytes, tuple[list[list[float]], np.ndarray, np.ndarray]] = {}


def _projection(camera: CameraInfo) -> tuple[list[list[float]], np.ndarray, np.ndarray]:
    """A camera's robot-to-pixel matrix (3, 4) as nested lists, its floor position (2,) m and its optical
    axis on the floor (2,), unit; cached by calibration (the cameras stay fixed within an episode)."""
    key = camera.intrinsics.tobytes() + camera.extrinsics.tobytes()
    found = _PROJECTIONS.get(key)
    if found is None:
        if len(_PROJECTIONS) >= 64:
            _PROJECTIONS.clear()
        inverse = np.linalg.inv(camera.extrinsics)
        axis = camera.extrinsics[:2, 2] / max(float(np.hypot(*camera.extrinsics[:2, 2])), 1e-9)
        found = _PROJECTIONS[key] = ((camera.intrinsics @ inverse[:3]).tolist(), camera.position[:2].copy(), axis)
    return found


class _ViewCues:
    """One view's cues: the integral image of a skin mask (computed when first needed, and only as far down
    the view as the queries reach: a view no candidate falls in costs nothing), mean Lab colours of boxes,
    and a fast projection of robot-frame cylinders to clipped pixel boxes."""

    def __init__(self, image: np.ndarray, camera, skin_tolerance: float) -> None:
        self.image = np.ascontiguousarray(image)
        self._skin_tolerance = skin_tolerance
        self.camera = camera
        self._p, self.position, self.axis = _projection(camera)
        self._px, self._py = float(self.position[0]), float(self.position[1])
        self.width, self.height = camera.width, camera.height
        self._skin_ii: np.ndarray | None = None

    @cached_property
    def skin_mask(self) -> np.ndarray:
        """Skin mask (H, W) uint8 of the view (computed on first use)."""
        return self._skin_rows(self.height)

    def _skin_rows(self, rows: int) -> np.ndarray:
        """Skin mask (rows, W) uint8 of the view's top ``rows`` rows."""
        return skin_image(self.image[:rows], self._skin_tolerance).astype(np.uint8)

    def skin_integral(self, rows: int) -> np.ndarray:
        """Integral image of the skin mask's top rows, at least ``rows`` of them (``rows + 1`` rows of
        sums). The first query converts only the view's top part, down to a little below the query
        (the skin cues, heads and the bands beside and above them, lie above the horizon); a query
        lower down converts the whole view. A prefix sum, so the rows two such images share are equal."""
        ii = self._skin_ii
        if ii is None or rows >= ii.shape[0]:
            band = self.height if ii is not None else min(self.height, max(rows + 8, self.height // 2))
            mask = self.skin_mask if band >= self.height else self._skin_rows(band)
            ii = self._skin_ii = cv2.integral(mask)
        return ii

    def sees(self, xy: np.ndarray, half_angle: float = np.radians(60.0)) -> bool:
        """Whether ``xy`` lies within ``half_angle`` of the optical axis (a cheap pre-test)."""
        d = xy - self.position
        norm = float(np.hypot(d[0], d[1]))
        return norm > 1e-6 and (d[0] * self.axis[0] + d[1] * self.axis[1]) / norm >= np.cos(half_angle)

    def box(self, xy: np.ndarray, radius: float, z0: float, z1: float, lateral: float = 0.0) -> np.ndarray | None:
        """Clipped pixel box of a cylinder at ``xy`` (moved ``lateral`` m sideways as seen from the camera)."""
        dx, dy = float(xy[0]) - self._px, float(xy[1]) - self._py
        dist = (dx * dx + dy * dy) ** 0.5  # pow, not norm2's sqrt: they differ in the last bit, and so would boxes
        if dist < 1e-6:
            return None
        nx, ny = -dy / dist, dx / dist
        cx, cy = float(xy[0]) + lateral * nx, float(xy[1]) + lateral * ny
        (a0, a1, a2, a3), (b0, b1, b2, b3), (c0, c1, c2, c3) = self._p
        us, vs = [], []
        for sx, sy in ((cx + radius * nx, cy + radius * ny), (cx - radius * nx, cy - radius * ny)):
            u_side, v_side, w_side = a0 * sx + a1 * sy, b0 * sx + b1 * sy, c0 * sx + c1 * sy
            for z in (z0, z1):
                w = w_side + c2 * z + c3
                if w < 0.1:
                    return None
                us.append((u_side + a2 * z + a3) / w)
                vs.append((v_side + b2 * z + b3) / w)
        x0, x1 = min(max(min(us), 0.0), self.width), min(max(max(us), 0.0), self.width)
        y0, y1 = min(max(min(vs), 0.0), self.height), min(max(max(vs), 0.0), self.height)
        if x1 - x0 < 1.0 or y1 - y0 < 1.0:
            return None
        return np.array([x0, y0, x1, y1])

    def _bounds(self, box: np.ndarray) -> tuple[int, int, int, int]:
        """Pixel bounds ``x0, y0, x1, y1`` (end exclusive, at least one pixel) of a box."""
        x0, y0 = math.floor(box[0]), math.floor(box[1])
        x1, y1 = max(math.ceil(box[2]), x0 + 1), max(math.ceil(box[3]), y0 + 1)
        return x0, y0, min(x1, self.width), min(y1, self.height)

    def skin_fraction(self, box: np.ndarray | None) -> float:
        if box is None:
            return 0.0
        x0, y0, x1, y1 = self._bounds(box)
        ii = self.skin_integral(y1)
        total = ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0]
        return float(total) / max((x1 - x0) * (y1 - y0), 1)

    def mean_lab(self, box: np.ndarray | None) -> np.ndarray | None:
        """Mean OpenCV 8-bit Lab colour (3,) of the pixels in a box (converted per box: a few small boxes
        per view cost less than the whole image)."""
        if box is None:
            return None
        x0, y0, x1, y1 = self._bounds(box)
        if x1 <= x0 or y1 <= y0:  # a box on the image's far edge holds no pixel
            return np.zeros(3)
        crop = np.ascontiguousarray(self.image[y0:y1, x0:x1])
        total = cv2.cvtColor(crop, cv2.COLOR_RGB2LAB).reshape(-1, 3).sum(axis=0)
        return np.asarray(total, dtype=float) / ((x1 - x0) * (y1 - y0))


@dataclass(frozen=True)
class ClassicalDetectorConfig:
    """``jump`` (m): range step that splits the scan; ``min_separation`` (m): how far a body stands in front
    of its background; ``max_width`` (m): widest cluster kept; ``body_radius`` (m): lidar surface to body
    centre of a person; ``robot_body_radius`` (m): of a robot (half the robot dog's width, the side the
    lidar mostly strikes); ``box_radius`` (m): half-width of the drawn person box; ``person_height`` (m):
    height of the drawn person box; ``skin_threshold``: head-window skin fraction above the background's that makes a
    person; ``skin_tolerance``: chromaticity distance to a skin tone; ``robot_height`` (m) and ``robot_contrast`` (Lab units): the
    robot test; ``robots``: report robots; ``max_range`` (m) of lidar candidates; ``image_candidates``: also
    look for people the lidar misses (too far, hidden behind something low) from skin-coloured head blobs,
    placed where the blob's ray meets the plane ``z = head_height`` (m); ``max_head_px``: largest blob;
    ``unverified_range`` (m): within it (or anywhere on the seam between two views) a body whose head no
    camera can see is a person when it is narrow and continues above robot height."""

    jump: float = 0.3
    min_separation: float = 0.3
    max_width: float = 0.8
    body_radius: float = 0.18
    robot_body_radius: float = 0.15
    box_radius: float = 0.21
    person_height: float = 1.62
    skin_threshold: float = 0.06
    skin_tolerance: float = 0.022
    robot_height: float = 0.47
    robot_contrast: float = 25.0
    robots: bool = True
    max_range: float = 12.0
    image_candidates: bool = False
    head_height: float = 1.5
    max_head_px: int = 14
    unverified_range: float = 2.5

    def __post_init__(self) -> None:
        require(self.max_head_px >= 2, "max_head_px", "must be >= 2")
        for name in ("jump", "min_separation", "max_width", "body_radius", "robot_body_radius", "box_radius", "person_height",
                     "robot_height", "max_range", "skin_tolerance", "head_height", "unverified_range"):
            require(getattr(self, name) > 0, name, "must be > 0")
        require(0.0 < self.skin_threshold <= 1.0, "skin_threshold", "must be in (0, 1]")
        require(self.robot_contrast >= 0, "robot_contrast", "must be >= 0")


@register("detector", "classical")
@register("detector", "hsv")
class ClassicalDetector:
    """Lidar-cluster candidates verified in the images (see the module docstring)."""

    def __init__(self, config: ClassicalDetectorConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(ClassicalDetectorConfig, config, overrides)

    def detect(self, observation: Observation) -> list[Detection]:
        """Fused person/robot detections; empty when the lidar sees nothing person-sized."""
        check_cameras(observation)
        check_images(observation)
        c = self.config
        ranges, angles, valid = clean_lidar(observation)
        valid = valid & (ranges <= c.max_range)
        known = np.isfinite(ranges) & np.isfinite(angles)
        candidates = [cl for cl, in_front in cluster_scan(ranges, angles, valid, c.jump, c.min_separation, known,
                                                          both_sides=True)
                      if in_front and cl.width <= c.max_width]
        if not candidates and not c.image_candidates:
            return []
        cues = {view: _ViewCues(np.asarray(observation.images[view]), observation.cameras[view], c.skin_tolerance)
                for view in VIEWS}
        detections: list[Detection] = []
        for cand, cluster in enumerate(candidates):
            surface = cluster.points.mean(axis=0)
            distance = max(norm2(*surface.tolist()), 1e-6)
            centre = surface * (distance + c.body_radius) / distance
            for view, box, score, label, cue in self._verify(cues, centre):
                xy = centre if label == "person" else surface * (distance + c.robot_body_radius) / distance
                detections.append(Detection(view=view, box=box, score=score, label=label, floor_xy=xy.copy(),
                                            floor_cov=np.eye(2) * 0.01, extra={"candidate": cand, "cue": cue}))
        fused = _fuse_candidates(detections)
        if c.image_candidates:
            lidar = (ranges, angles, valid)
            fused = fuse_views(fused + self._head_candidates(cues, fused, lidar, len(candidates)), 0.8)
        return fused

    def _head_candidates(self, cues: dict[str, _ViewCues], found: list[Detection], lidar, first_id: int) -> list[Detection]:
        """People from skin blobs that no lidar candidate explains (one detection per blob)."""
        c = self.config
        h = c.person_height
        refiner = LidarRefiner(body_radius=c.body_radius)
        boxes = [(view, b) for d in found if d.label == "person" for view, b in d.extra["parts"]]
        out: list[Detection] = []
        for view, cue in cues.items():
            n, _, stats, centroids = cv2.connectedComponentsWithStats(cue.skin_mask, connectivity=8)
            for k in range(1, n):
                x, y, w, hh, area = stats[k]
                if area < 2 or w > c.max_head_px or hh > c.max_head_px or y + hh >= cue.height - 1:
                    continue
                u, v = centroids[k]
                if any(bv == view and b[0] <= u <= b[2] and b[1] <= v <= b[3] for bv, b in boxes):
                    continue
                point = ray_plane_point(cue.camera, np.array([[u, v]]), c.head_height)[0]
                if not np.all(np.isfinite(point)):
                    continue
                xy = point[:2]
                box = cue.box(xy, c.box_radius, 0.0, h)
                if box is None or box[3] - box[1] < 4:
                    continue
                head = cue.box(xy, 0.12, 0.78 * h, 1.08 * h)
                sides = max(cue.skin_fraction(cue.box(xy, 0.12, 0.78 * h, 1.08 * h, side)) for side in (-0.45, 0.45))
                torso = cue.skin_fraction(cue.box(xy, 0.15, 0.5 * h, 0.72 * h))
                skin = cue.skin_fraction(head) - max(sides, torso)
                if skin < c.skin_threshold:
                    continue
                distance = float(np.linalg.norm(xy))
                cov = np.eye(2) * (0.1 * distance) ** 2
                xy, cov, refined = refiner.refine(xy, cov, box_bearings(cue.camera, box, distance), *lidar)
                if refined:
                    box = cue.box(xy, c.box_radius, 0.0, h)
                    if box is None:
                        continue
                boxes.append((view, box))
                out.append(Detection(view=view, box=box, score=float(0.3 + 0.4 * min(1.0, skin / 0.3)), label="person",
                                     floor_xy=xy, floor_cov=cov,
                                     extra={"candidate": first_id + len(out), "cue": skin, "source": "head",
                                            "parts": ((view, box),)}))
        return out

    def _verify(self, cues: dict[str, _ViewCues], centre: np.ndarray) -> list[tuple[str, np.ndarray, float, str, float]]:
        c = self.config
        h = c.person_height
        views = []
        for view, cue in cues.items():
            box = cue.box(centre, c.box_radius, 0.0, h) if cue.sees(centre) else None
            if box is None:
                continue
            head = cue.box(centre, 0.12, 0.78 * h, 1.08 * h)
            if head is not None and (head[2] - head[0] < 2.0 or head[3] < 3.0):
                head = None  # head above the image (very close) or on the seam between two views
            background = max(cue.skin_fraction(cue.box(centre, 0.12, 0.78 * h, 1.08 * h, side))
                             for side in (-0.45, 0.45))
            above = cue.box(centre, 0.12, 1.2 * h, 1.35 * h)
            if above is not None:
                background = max(background, cue.skin_fraction(above))
            skin = cue.skin_fraction(head) - background if head is not None else -1.0
            views.append((view, box, skin, cue, head is not None))
        if not views:
            return []
        skin = max(v[2] for v in views)
        if skin >= c.skin_threshold:
            return [(v[0], v[1], float(0.5 + 0.5 * min(1.0, max(v[2], 0.0) / 0.3)), "person", v[2]) for v in views]
        contrasts = [(v[0], cue_box, contrast) for v in views
                     for cue_box, contrast in [self._robot_contrast(v[3], centre)] if contrast is not None]
        near = norm2(*centre.tolist()) <= c.unverified_range or len(views) >= 2  # close, or on a seam
        if (near and not any(v[4] for v in views) and contrasts and max(k for _, _, k in contrasts) < c.robot_contrast
                and max(self._side_contrast(v[3], centre) for v in views) >= c.robot_contrast):
            # head unverifiable (above the image, or on a seam): a body that continues above robot height
            return [(v[0], v[1], 0.5, "person", 0.0) for v in views]
        if not c.robots:
            return []
        return [(view, body, float(min(1.0, k / (2 * c.robot_contrast))), "robot", k)
                for view, body, k in contrasts if k >= c.robot_contrast]

    def _side_contrast(self, cue: _ViewCues, centre: np.ndarray) -> float:
        """Largest Lab distance between the body's torso-height column and the columns beside it (a person
        is narrow; a cabinet or wall is not); 0 when nothing is visible."""
        h = self.config.person_height
        body = cue.mean_lab(cue.box(centre, 0.1, 0.55 * h, 0.75 * h))
        if body is None:
            body = cue.mean_lab(cue.box(centre, self.config.box_radius, 0.55 * h, 0.75 * h))
        if body is None:
            return 0.0
        sides = [cue.mean_lab(cue.box(centre, 0.1, 0.55 * h, 0.75 * h, lateral)) for lateral in (-0.45, 0.45)]
        return max((float(np.linalg.norm(body - side)) for side in sides if side is not None), default=0.0)

    def _robot_contrast(self, cue: _ViewCues, centre: np.ndarray) -> tuple[np.ndarray | None, float | None]:
        """Robot-sized box and the Lab distance between its mean colour and the band just above it."""
        c = self.config
        body = cue.box(centre, 0.3, 0.0, c.robot_height)
        if body is None:  # the robot-sized box falls outside this view
            return None, None
        radius = 0.1 if cue.box(centre, 0.1, 0.1, c.robot_height) is not None else c.box_radius  # seam: edges
        inside = cue.mean_lab(cue.box(centre, radius, 0.1, c.robot_height - 0.05))  # central columns
        over = cue.mean_lab(cue.box(centre, radius, c.robot_height + 0.1, c.robot_height + 0.35))
        if inside is None or over is None:
            return body, None
        return body, float(np.linalg.norm(inside - over))


def _fuse_candidates(detections: list[Detection]) -> list[Detection]:
    """One detection per lidar candidate (its views are the same body)."""
    groups: dict[int, list[Detection]] = {}
    for det in detections:
        groups.setdefault(int(det.extra["candidate"]), []).append(det)
    return [fuse_views(group, distance=1e9)[0] if len(group) > 1 else fuse_views(group)[0] for group in groups.values()]
