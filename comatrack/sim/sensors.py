"""Robot sensors: four pinhole cameras (front, left, rear, right) and a planar lidar."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from comatrack.contract import VIEWS, CameraInfo

VIEW_YAWS = {"front": 0.0, "left": np.pi / 2, "rear": np.pi, "right": -np.pi / 2}


@dataclass(frozen=True)
class CameraConfig:
    """Camera rig: image size (pixels), horizontal field of view (rad), mount height (m), clip planes (m)."""

    width: int = 128
    height: int = 96
    hfov: float = np.pi / 2
    mount_height: float = 0.5
    near: float = 0.05
    far: float = 25.0

    def __post_init__(self) -> None:
        if not (16 <= self.width <= 640 and 16 <= self.height <= 480):
            raise ValueError(f"camera size {self.width}x{self.height} must lie within 16x16 and 640x480")
        if not 0.1 < self.hfov < np.pi:
            raise ValueError(f"camera hfov={self.hfov} rad must lie in (0.1, pi)")


@dataclass(frozen=True)
class LidarConfig:
    """Planar lidar: ``rays`` evenly spaced over 360 degrees from angle 0 (forward), ``max_range`` (m),
    mount ``height`` (m); rays start ``min_range`` (m) from the centre, outside the robot's body."""

    rays: int = 120
    max_range: float = 8.0
    height: float = 0.3
    min_range: float = 0.32

    def __post_init__(self) -> None:
        if self.rays < 4 or self.max_range <= self.min_range:
            raise ValueError("LidarConfig needs rays >= 4 and max_range > min_range")

    @property
    def angles(self) -> np.ndarray:
        """Ray directions (rays,) in the robot frame (rad), wrapped to (-pi, pi]."""
        angles = np.arange(self.rays) * (2 * np.pi / self.rays)
        return np.where(angles > np.pi, angles - 2 * np.pi, angles)


def camera_infos(config: CameraConfig) -> dict[str, CameraInfo]:
    """Intrinsics and extrinsics of the four views. Pixel ``(u, v)`` spans ``[u, u+1) x [v, v+1)``."""
    f = (config.width / 2) / np.tan(config.hfov / 2)
    k = np.array([[f, 0, config.width / 2], [0, f, config.height / 2], [0, 0, 1.0]])
    infos = {}
    for view in VIEWS:
        yaw = VIEW_YAWS[view]
        forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        extrinsics = np.eye(4)
        extrinsics[:3, :3] = np.column_stack([right, down, forward])  # camera axes in the robot frame
        extrinsics[:3, 3] = [0.0, 0.0, config.mount_height]
        infos[view] = CameraInfo(view, config.width, config.height, k, extrinsics)
    return infos


def projection_matrix(config: CameraConfig) -> list[float]:
    """OpenGL projection (column-major, 16) matching :func:`camera_infos`' intrinsics."""
    aspect = config.width / config.height
    top = config.near * np.tan(config.hfov / 2) / aspect
    right = config.near * np.tan(config.hfov / 2)
    n, fa = config.near, config.far
    m = np.zeros((4, 4))
    m[0, 0] = n / right
    m[1, 1] = n / top
    m[2, 2] = -(fa + n) / (fa - n)
    m[2, 3] = -2 * fa * n / (fa - n)
    m[3, 2] = -1.0
    return m.T.ravel().tolist()


def view_matrix(robot_pose: np.ndarray, view: str, config: CameraConfig) -> list[float]:
    """OpenGL view matrix (column-major, 16) of ``view`` on a robot at world pose (x, y, theta)."""
    yaw = float(robot_pose[2]) + VIEW_YAWS[view]
    eye = np.array([robot_pose[0], robot_pose[1], config.mount_height])
    forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    side = np.cross(forward, up)
    rot = np.stack([side, up, -forward])  # world -> camera (OpenGL: x right, y up, z back)
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = -rot @ eye
    return m.T.ravel().tolist()


def lidar_rays(robot_pose: np.ndarray, config: LidarConfig) -> tuple[np.ndarray, np.ndarray]:
    """World-frame ray starts and ends (rays, 3) for a robot at (x, y, theta)."""
    angles = config.angles + float(robot_pose[2])
    directions = np.column_stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)])
    origin = np.array([robot_pose[0], robot_pose[1], config.height])
    return origin + config.min_range * directions, origin + config.max_range * directions
