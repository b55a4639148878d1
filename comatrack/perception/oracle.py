"""Oracle detector: boxes straight from the (privileged) segmentation mask.

It is the upper bound of the detector families and the source of training labels. It reads only the
``Observation`` (ids per the contract's ``SEG_*`` convention), never the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from comatrack.contract import SEG_PERSON_BASE, SEG_ROBOT_BASE, VIEWS, Detection, Observation
from comatrack.registry import register

from .common import PerceptionInputError, check_cameras, clean_lidar, make_config, require
from .projection import NOMINAL_HEIGHT, fuse_views, locate, refiners_by_label


def seg_label(seg_id: int) -> str | None:
    """``"person"``/``"robot"`` for a segmentation id, ``None`` for the scene."""
    if SEG_PERSON_BASE <= seg_id < SEG_ROBOT_BASE:
        return "person"
    if seg_id >= SEG_ROBOT_BASE:
        return "robot"
    return None


def mask_boxes(segmentation: np.ndarray, min_pixels: int = 1) -> list[tuple[int, np.ndarray, int]]:
    """``(seg_id, box (4,) px, pixel count)`` for each person/robot id in an (H, W) mask.

    The box is the bounding box of every pixel of the id: ``(x0, y0, x1, y1)`` with exclusive max.
    """
    seg = np.asarray(segmentation)
    if seg.ndim != 2:
        raise PerceptionInputError(f"segmentation must be (H, W), got shape {seg.shape}")
    out = []
    flat = seg.ravel()
    ids, counts = np.unique(flat[flat >= SEG_PERSON_BASE], return_counts=True)
    for seg_id, count in zip(ids, counts):
        if count < min_pixels:
            continue
        rows, cols = np.nonzero(seg == seg_id)
        out.append((int(seg_id), np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1], dtype=float),
                    int(count)))
    return out


@dataclass(frozen=True)
class OracleDetectorConfig:
    """``min_pixels``: smallest mask kept; ``min_height`` (px): shortest box kept; ``fuse``: merge one
    body seen in several views; ``use_lidar``: refine range with the lidar; ``body_radius`` (m): a
    person's surface-to-centre distance for the lidar refiner; ``robot_body_radius`` (m): a robot's (half
    the width of the robot dog's body, which the lidar mostly strikes from the side);
    ``robot_cluster_gap`` (m): a robot's lidar surface grows past its box while neighbouring returns are
    this close in range (0: only the rays inside the box; see :class:`~.projection.LidarRefiner`); ``pixel_sigma``
    (px): box-edge noise for the floor covariance; ``robots``: report robots; ``robot_height`` (m): used
    to place a robot whose bottom is not visible; ``fuse_distance`` (m): a view's part of a body joins the
    floor point of its largest part only within this distance (a farther part was put on the wrong
    surface, e.g. a sliver at an image edge whose lidar rays pass beside the body); ``skip_unranged``: a view
    in which neither end of a body shows (its top hidden behind another body, its bottom hidden too or cut
    by the image's bottom edge) gives that part no floor point: the box's size then says nothing about the
    range, and the lidar rays through such a sliver beside the body in front mostly strike the wall behind."""

    min_pixels: int = 4
    min_height: float = 0.0
    fuse: bool = True
    use_lidar: bool = True
    skip_unranged: bool = True
    body_radius: float = 0.2
    robot_body_radius: float = 0.15
    robot_cluster_gap: float = 0.2
    pixel_sigma: float = 1.0
    robots: bool = True
    robot_height: float = 0.4
    fuse_distance: float = 0.7

    def __post_init__(self) -> None:
        require(self.robot_height > 0, "robot_height", "must be > 0")
        require(self.fuse_distance > 0, "fuse_distance", "must be > 0")
        require(self.min_pixels >= 1, "min_pixels", "must be >= 1")
        require(self.min_height >= 0, "min_height", "must be >= 0")
        require(self.body_radius >= 0, "body_radius", "must be >= 0")
        require(self.robot_body_radius >= 0, "robot_body_radius", "must be >= 0")
        require(self.robot_cluster_gap >= 0, "robot_cluster_gap", "must be >= 0")
        require(self.pixel_sigma > 0, "pixel_sigma", "must be > 0")


@register("detector", "oracle")
class OracleDetector:
    """Detections from the segmentation mask (raises :class:`PerceptionInputError` without one)."""

    def __init__(self, config: OracleDetectorConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(OracleDetectorConfig, config, overrides)
        self._refiners = refiners_by_label(self.config.body_radius, self.config.robot_body_radius,
                                           self.config.robot_cluster_gap)

    def detect(self, observation: Observation) -> list[Detection]:
        """Per-view boxes of every person/robot id in the mask, fused across views by id."""
        if observation.segmentation is None:
            raise PerceptionInputError("the oracle detector needs an observation with segmentation")
        check_cameras(observation)
        lidar = clean_lidar(observation) if self.config.use_lidar else None
        detections = []
        for view in VIEWS:
            if view not in observation.segmentation:
                raise PerceptionInputError(f"segmentation has no view {view!r}")
            camera = observation.cameras[view]
            seg = np.asarray(observation.segmentation[view])
            if seg.shape != (camera.height, camera.width):
                raise PerceptionInputError(f"segmentation {view!r} has shape {seg.shape}, "
                                           f"expected {(camera.height, camera.width)}")
            for seg_id, box, pixels in mask_boxes(seg, self.config.min_pixels):
                label = seg_label(seg_id)
                if label is None or (label == "robot" and not self.config.robots):
                    continue
                if box[3] - box[1] < self.config.min_height:
                    continue
                height = NOMINAL_HEIGHT if label == "person" else self.config.robot_height
                bottom_occluded = _bottom_occluded(seg, box, seg_id)
                if self.config.skip_unranged and _unranged(seg, box, seg_id, bottom_occluded):
                    xy, cov, refined = None, None, False
                else:
                    xy, cov, refined = locate(camera, box, lidar, self._refiners[label], self.config.pixel_sigma,
                                              height, bottom_visible=not bottom_occluded)
                detections.append(Detection(view=view, box=box, score=1.0, label=label, floor_xy=xy, floor_cov=cov,
                                            extra={"seg_id": seg_id, "pixels": pixels, "lidar": refined}))
        if not self.config.fuse:
            return detections
        return _fuse_by_id(detections, self.config.fuse_distance)


def _bottom_occluded(seg: np.ndarray, box: np.ndarray, seg_id: int) -> bool:
    """True when the row under the box holds another body (the object's feet are hidden behind it)."""
    x0, _, x1, y1 = (int(v) for v in box)
    if y1 >= seg.shape[0]:
        return False
    return _other_body(seg[y1, x0:x1], seg_id)


def _unranged(seg: np.ndarray, box: np.ndarray, seg_id: int, bottom_occluded: bool) -> bool:
    """True when neither end of the body shows in the view: its top is hidden behind another body (the row
    above the box holds one) and its bottom is hidden too or cut by the image's bottom edge."""
    x0, y0, x1, y1 = (int(v) for v in box)
    top_hidden = y0 >= 1 and _other_body(seg[y0 - 1, x0:x1], seg_id)
    return top_hidden and (bottom_occluded or y1 >= seg.shape[0] - 1)


def _other_body(row: np.ndarray, seg_id: int) -> bool:
    """Whether most of a row of segmentation ids (over 30 %) is another person or robot."""
    return bool(np.mean((row >= SEG_PERSON_BASE) & (row != seg_id)) > 0.3)


def _fuse_by_id(detections: list[Detection], distance: float) -> list[Detection]:
    """Merge detections sharing a segmentation id (the oracle knows identity exactly).

    The floor point is the covariance-weighted one of the parts within ``distance`` (m) of the largest
    located part; the other parts (farther, or not put on the floor) join the group's ``parts`` without
    moving it. Weighting two inconsistent, anisotropic estimates would give a point near neither (a
    robot beside ours, 0.7 m away, seen whole in the left view and as a sliver at the front view's edge
    whose rays struck a wall 4 m away, was put 3.7 m ahead: duel-competitive test episode 28)."""
    by_id: dict[int, list[Detection]] = {}
    for det in detections:
        by_id.setdefault(int(det.extra["seg_id"]), []).append(det)
    fused = []
    for group in by_id.values():
        located = [d for d in group if d.floor_xy is not None]
        main = max(located or group, key=_area)
        kept = [d for d in located
                if d is main or float(np.linalg.norm(d.floor_xy - main.floor_xy)) < distance] or [main]
        merged = fuse_views(kept, distance=1e9)[0]
        extra_parts = tuple((d.view, d.box) for d in group if not any(d is k for k in kept))
        fused.append(replace(merged, extra={**merged.extra, "parts": merged.extra["parts"] + extra_parts}))
    return fused


def _area(det: Detection) -> float:
    return float((det.box[2] - det.box[0]) * (det.box[3] - det.box[1]))
