"""Planar geometry helpers shared by sim and the stages.

Poses are ``(x, y, theta)`` arrays in metres and radians; angles are wrapped to (-pi, pi].
"""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angle(s) in radians to (-pi, pi]."""
    if isinstance(angle, (float, int)):
        return math.pi - (math.pi - angle) % (2.0 * math.pi)
    wrapped = np.pi - np.mod(np.pi - np.asarray(angle, dtype=float), 2.0 * np.pi)
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def norm2(x: float, y: float) -> float:
    """Length of the vector (x, y) as the square root of the dot product, without a numpy call: cheaper
    for the scalar loops of the stages. ``np.linalg.norm`` gives the same, or on CPUs where numpy fuses
    the dot product's multiply-add (FMA), a result one unit in the last place away."""
    return math.sqrt(x * x + y * y)


def rotation(theta: float) -> np.ndarray:
    """2x2 rotation matrix for a counter-clockwise angle ``theta`` (rad)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def world_to_body(points_xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Express world points (..., 2) in the frame of a body at ``pose`` (x, y, theta)."""
    delta = np.asarray(points_xy, dtype=float) - np.asarray(pose[:2], dtype=float)
    return delta @ rotation(float(pose[2]))


def body_to_world(points_xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Express body-frame points (..., 2) of a body at ``pose`` in the world frame."""
    return np.asarray(points_xy, dtype=float) @ rotation(float(pose[2])).T + np.asarray(pose[:2], dtype=float)


def relative_pose(pose: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``pose`` (x, y, theta) expressed in the frame of ``reference`` (x, y, theta)."""
    xy = world_to_body(np.asarray(pose[:2]), reference)
    return np.array([xy[0], xy[1], wrap_angle(float(pose[2]) - float(reference[2]))])


def compose_pose(reference: np.ndarray, relative: np.ndarray) -> np.ndarray:
    """Inverse of :func:`relative_pose`: a pose given in ``reference``'s frame, in the world frame."""
    xy = body_to_world(np.asarray(relative[:2]), reference)
    return np.array([xy[0], xy[1], wrap_angle(float(reference[2]) + float(relative[2]))])


def point_segment_distance(points: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(K, P) distance (m) from each point (P, 2) to each segment ``starts[k] -> ends[k]`` (K, 2)."""
    seg = (ends - starts)[:, None, :]  # (K, 1, 2)
    rel = points[None, :, :] - starts[:, None, :]  # (K, P, 2)
    along = np.clip((rel * seg).sum(axis=-1) / np.maximum((seg * seg).sum(axis=-1), 1e-12), 0.0, 1.0)
    gap = rel - along[..., None] * seg
    return np.hypot(gap[..., 0], gap[..., 1])
