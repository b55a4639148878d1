"""Ego-motion compensation: moving points, covariances and (x, y, vx, vy) states between the robot frame
and the odometry frame given the odometry pose (x, y, theta)."""

from __future__ import annotations

import numpy as np

from comatrack.geometry import rotation


class Frame:
    """The robot frame at one step, seen from the odometry frame (pose (3,) x, y m, theta rad)."""

    __slots__ = ("pose", "rot", "origin", "rot4")

    def __init__(self, pose: np.ndarray) -> None:
        pose = np.asarray(pose, dtype=float).reshape(3)
        if not np.all(np.isfinite(pose)):
            raise ValueError(f"odometry must be a finite (3,) pose, got {pose!r}")
        self.pose = pose
        self.rot = rotation(float(pose[2]))
        self.origin = pose[:2].copy()
        self.rot4 = np.zeros((4, 4))
        self.rot4[:2, :2] = self.rot
        self.rot4[2:, 2:] = self.rot

    def points_to_odom(self, xy: np.ndarray) -> np.ndarray:
        """Robot-frame points (..., 2) -> odometry frame (..., 2)."""
        return xy @ self.rot.T + self.origin

    def points_to_robot(self, xy: np.ndarray) -> np.ndarray:
        """Odometry-frame points (..., 2) -> robot frame (..., 2)."""
        return (xy - self.origin) @ self.rot

    def cov_to_odom(self, cov: np.ndarray) -> np.ndarray:
        """Robot-frame covariances (..., 2, 2) -> odometry frame."""
        return self.rot @ cov @ self.rot.T

    def state_to_robot(self, x: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Odometry-frame states (..., 4) and covariances (..., 4, 4) -> robot-frame positions (..., 2),
        velocities (..., 2) and covariances (..., 4, 4). A velocity is the ground velocity expressed on the
        robot's axes."""
        # as stacks of row vectors, so that a batch of states gives the same bits as one state at a time
        position = self.points_to_robot(x[..., None, :2])[..., 0, :]
        velocity = (x[..., None, 2:] @ self.rot)[..., 0, :]
        cov = self.rot4.T @ P @ self.rot4
        return position, velocity, cov
