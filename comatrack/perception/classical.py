"""Classical detector: lidar clusters of person/robot width, projected into the views, verified by image cues.

1. The scan is split into clusters at range jumps; a cluster whose chord is at most ``max_width`` and which
   stands in front of at least one neighbour is a candidate body.
2. Its centre (cluster mean pushed back by ``body_radius``) is projected as a person-sized cylinder into
   every view that sees it.
3. A person has skin in its head window; a robot (no skin) is a short blob that contrasts with what is
   above it. Anything else (a wall edge, furniture) is dropped.
A body seen by two cameras yields one detection (the parts are fused by construction).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from comatrack.contract import VIEWS, Detection, Observation
from comatrack.registry import register

from .appearance import _lab, skin_fraction
from .common import check_cameras, check_images, clean_lidar, make_config, require
from .projection import NOMINAL_HEIGHT, cylinder_box, fuse_views


@dataclass(frozen=True)
class LidarCluster:
    """A run of consecutive lidar hits: points (K, 2) m in the robot frame and its ray indices (K,)."""

    points: np.ndarray
    indices: np.ndarray

    @property
    def width(self) -> float:
        return float(np.linalg.norm(self.points[-1] - self.points[0]))


def cluster_scan(ranges: np.ndarray, angles: np.ndarray, valid: np.ndarray, jump: float = 0.3,
                 min_separation: float = 0.2, known: np.ndarray | None = None) -> list[tuple[LidarCluster, bool]]:
    """Clusters of a scan and whether each stands in front of at least one neighbour by ``min_separation``.

    ``valid`` marks rays that hit something; ``known`` (default: all finite rays) marks rays whose reading
    can be trusted at all: a known ray that is not valid read "no return" (far away), an unknown one (NaN)
    is skipped as if absent. In angle order, a cluster breaks at a no-return ray or where consecutive hits
    are more than ``jump`` m apart; the scan is circular, so a cluster may wrap around +-pi.
    """
    known = np.isfinite(ranges) & np.isfinite(angles) if known is None else known
    keep = np.nonzero(known | valid)[0]
    keep = keep[np.argsort(angles[keep])]
    r, a, ok = ranges[keep], angles[keep], valid[keep]
    n = len(r)
    if n == 0 or not np.any(ok):
        return []
    pts = np.column_stack([np.where(ok, r, 0.0) * np.cos(a), np.where(ok, r, 0.0) * np.sin(a)])
    nxt = np.roll(np.arange(n), -1)
    link = ok & ok[nxt] & (np.linalg.norm(pts - pts[nxt], axis=1) <= jump)  # link[i]: ray i joins ray i+1
    if np.all(link):
        return []  # one closed contour (a round room): no object in front of anything
    start = int(np.nonzero(~link)[0][0] + 1) % n  # first ray after a break
    clusters: list[list[int]] = []
    current: list[int] = []
    for k in range(n):
        i = (start + k) % n
        if ok[i]:
            current.append(i)
        if not link[i]:
            if current:
                clusters.append(current)
            current = []
    if current:
        clusters.append(current)
    out = []
    for members in clusters:
        before, after = (members[0] - 1) % n, (members[-1] + 1) % n
        mean_range = float(np.mean(r[members]))
        in_front = any((not ok[j]) or r[j] > mean_range + min_separation for j in (before, after))
        out.append((LidarCluster(pts[members], keep[np.array(members)]), in_front))
    return out


@dataclass(frozen=True)
class ClassicalDetectorConfig:
    """``jump`` (m): range step that splits the scan; ``min_separation`` (m): how far a body stands in front
    of its background; ``max_width`` (m): widest cluster kept; ``body_radius`` (m): person radius used to
    place and draw the body; ``person_height`` (m): nominal height of the projected box; ``skin_threshold``:
    fraction of skin pixels in the head window that makes a person; ``robot_height`` (m) and
    ``robot_contrast`` (Lab units): the robot test; ``robots``: report robots; ``max_range`` (m)."""

    jump: float = 0.3
    min_separation: float = 0.2
    max_width: float = 0.9
    body_radius: float = 0.22
    person_height: float = NOMINAL_HEIGHT
    skin_threshold: float = 0.12
    robot_height: float = 0.45
    robot_contrast: float = 25.0
    robots: bool = True
    max_range: float = 12.0

    def __post_init__(self) -> None:
        for name in ("jump", "min_separation", "max_width", "body_radius", "person_height", "robot_height",
                     "max_range"):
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
        detections: list[Detection] = []
        for cand, (cluster, in_front) in enumerate(cluster_scan(ranges, angles, valid, c.jump, c.min_separation)):
            if not in_front or cluster.width > c.max_width:
                continue
            centre = cluster.points.mean(axis=0)
            distance = float(np.linalg.norm(centre))
            centre = centre * (distance + c.body_radius * 0.8) / max(distance, 1e-6)
            parts = self._verify(observation, centre)
            detections.extend(Detection(view=view, box=box, score=score, label=label, floor_xy=centre.copy(),
                                        floor_cov=np.eye(2) * 0.01, extra={"candidate": cand, "cue": cue})
                              for view, box, score, label, cue in parts)
        return _fuse_candidates(detections)

    def _verify(self, observation: Observation, centre: np.ndarray) -> list[tuple[str, np.ndarray, float, str, float]]:
        c = self.config
        views = []
        for view in VIEWS:
            camera = observation.cameras[view]
            box = cylinder_box(camera, centre, c.body_radius, 0.0, c.person_height)
            if box is None:
                continue
            image = np.asarray(observation.images[view])
            head = cylinder_box(camera, centre, 0.6 * c.body_radius, 0.76 * c.person_height, 1.1 * c.person_height)
            above = cylinder_box(camera, centre, c.body_radius, 1.2 * c.person_height, 1.4 * c.person_height)
            head_visible = head is not None and head[1] > 0.5
            skin = skin_fraction(_crop(image, head)) if head is not None else 0.0
            if above is not None:  # skin-like background (a beige wall) does not count
                skin -= skin_fraction(_crop(image, above))
            views.append((view, box, skin, image, camera, head_visible, self._robot_contrast(image, camera, centre)))
        if not views:
            return []
        skin = max(v[2] for v in views)
        head_seen = any(v[5] for v in views)
        contrast = max((v[6] for v in views if v[6] is not None), default=None)
        if skin >= c.skin_threshold or (not head_seen and contrast is not None and contrast < c.robot_contrast):
            # skin in the head window, or (head above the image) a body that continues above robot height
            return [(v[0], v[1], float(0.5 + 0.5 * min(1.0, max(v[2], 0.0) / 0.4)), "person", v[2]) for v in views]
        if not c.robots:
            return []
        out = []
        for view, _, _, image, camera, _, contrast in views:
            body = cylinder_box(camera, centre, c.body_radius, 0.05, c.robot_height)
            if contrast is not None and contrast >= c.robot_contrast:
                out.append((view, body, float(min(1.0, contrast / (2 * c.robot_contrast))), "robot", contrast))
        return out

    def _robot_contrast(self, image: np.ndarray, camera, centre: np.ndarray) -> float | None:
        """Lab distance between the mean colour of a robot-height body and of the band just above it."""
        c = self.config
        body = cylinder_box(camera, centre, c.body_radius, 0.05, c.robot_height)
        above = cylinder_box(camera, centre, c.body_radius, c.robot_height + 0.08, c.robot_height + 0.28)
        if body is None or above is None:
            return None
        inside, over = _crop(image, body), _crop(image, above)
        if len(inside) == 0 or len(over) == 0:
            return None
        return float(np.linalg.norm(_lab(inside).mean(axis=0) - _lab(over).mean(axis=0)))


def _crop(image: np.ndarray, box: np.ndarray | None) -> np.ndarray:
    """RGB pixels (N, 3) inside a box (rounded outwards, at least one pixel)."""
    if box is None:
        return np.zeros((0, 3), dtype=np.uint8)
    h, w = image.shape[:2]
    x0, y0 = int(np.clip(np.floor(box[0]), 0, w - 1)), int(np.clip(np.floor(box[1]), 0, h - 1))
    x1, y1 = int(np.clip(np.ceil(box[2]), x0 + 1, w)), int(np.clip(np.ceil(box[3]), y0 + 1, h))
    return image[y0:y1, x0:x1].reshape(-1, 3)


def _fuse_candidates(detections: list[Detection]) -> list[Detection]:
    """One detection per lidar candidate (its views are the same body)."""
    groups: dict[int, list[Detection]] = {}
    for det in detections:
        groups.setdefault(int(det.extra["candidate"]), []).append(det)
    return [fuse_views(group, distance=1e9)[0] if len(group) > 1 else fuse_views(group)[0] for group in groups.values()]
