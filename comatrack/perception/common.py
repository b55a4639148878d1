"""Shared helpers for perception stages: input checks, config building, small array utilities."""

from __future__ import annotations

import numpy as np

from comatrack.contract import VIEWS, Observation
from comatrack.registry import make_config  # noqa: F401  (re-exported for the stages)


class PerceptionInputError(ValueError):
    """Raised when an observation cannot be perceived (missing view, wrong image shape, ...)."""


def require(condition: bool, name: str, message: str) -> None:
    """Raise ``ValueError`` naming parameter ``name`` unless ``condition``."""
    if not condition:
        raise ValueError(f"{name} {message}")


def check_images(observation: Observation, views: tuple[str, ...] = VIEWS) -> None:
    """Check that every view has an (H, W, 3) uint8 image matching its camera; raise otherwise."""
    for view in views:
        if view not in observation.cameras:
            raise PerceptionInputError(f"observation has no camera {view!r} (has {sorted(observation.cameras)})")
        if view not in observation.images:
            raise PerceptionInputError(f"observation has no image for view {view!r} (has {sorted(observation.images)})")
        image = np.asarray(observation.images[view])
        camera = observation.cameras[view]
        expected = (camera.height, camera.width, 3)
        if image.shape != expected:
            raise PerceptionInputError(f"image {view!r} has shape {image.shape}, expected {expected} (H, W, 3)")
        if image.dtype != np.uint8:
            raise PerceptionInputError(f"image {view!r} has dtype {image.dtype}, expected uint8")


def check_cameras(observation: Observation, views: tuple[str, ...] = VIEWS) -> None:
    """Check that every view has a camera with a (3, 3) K and (4, 4) finite extrinsics."""
    for view in views:
        if view not in observation.cameras:
            raise PerceptionInputError(f"observation has no camera {view!r} (has {sorted(observation.cameras)})")
        camera = observation.cameras[view]
        if np.shape(camera.intrinsics) != (3, 3) or np.shape(camera.extrinsics) != (4, 4):
            raise PerceptionInputError(f"camera {view!r} needs (3, 3) intrinsics and (4, 4) extrinsics")
        if not (np.all(np.isfinite(camera.intrinsics)) and np.all(np.isfinite(camera.extrinsics))):
            raise PerceptionInputError(f"camera {view!r} has non-finite calibration")


def clean_lidar(observation: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lidar as ``(ranges (N,), angles (N,), valid (N,) bool)``.

    A ray is valid when its range and angle are finite, positive and below ``lidar_max_range``;
    NaN/inf readings are marked invalid rather than raising. Mismatched shapes raise.
    """
    ranges = np.asarray(observation.lidar, dtype=float).ravel()
    angles = np.asarray(observation.lidar_angles, dtype=float).ravel()
    if ranges.shape != angles.shape:
        raise PerceptionInputError(f"lidar has {ranges.size} ranges but {angles.size} angles")
    with np.errstate(invalid="ignore"):
        valid = (np.isfinite(ranges) & np.isfinite(angles) & (ranges > 0.0)
                 & (ranges < float(observation.lidar_max_range) - 1e-6))
    return ranges, angles, valid


def l2_normalise(vectors: np.ndarray, axis: int = -1) -> np.ndarray:
    """Vectors scaled to unit L2 norm along ``axis`` (zero vectors stay zero)."""
    vectors = np.asarray(vectors, dtype=np.float32)
    norm = np.linalg.norm(vectors, axis=axis, keepdims=True)
    return vectors / np.maximum(norm, 1e-12)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix (N, M) between boxes ``a`` (N, 4) and ``b`` (M, 4) in ``(x0, y0, x1, y1)``."""
    a = np.asarray(a, dtype=float).reshape(-1, 4)
    b = np.asarray(b, dtype=float).reshape(-1, 4)
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def detection_image(observation: Observation, view: str) -> np.ndarray:
    """The (H, W, 3) uint8 image of ``view`` a detection came from; raises :class:`PerceptionInputError`."""
    image = observation.images.get(view)
    if image is None:
        raise PerceptionInputError(f"no image for view {view!r} to embed a detection from")
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise PerceptionInputError(f"image {view!r} must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    return image
