"""Kinematic robot-dog base driven by body-frame velocity commands.

A normalised action ``a`` in [-1, 1]^3 asks for the body velocity ``a * MAX_SPEED`` =
``(vx <= 2.0 m/s, vy <= 1.0 m/s, wz <= 2.0 rad/s)``. The base reaches it under the acceleration limits
``MAX_ACCEL`` and integrates its pose in ``substeps`` sub-steps per control step; a sub-step that would
overlap a wall, furniture, a person or the other robot is shortened to a slide along the obstacle or
dropped, and the contact is reported. A robot therefore never passes through anything.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from comatrack.contract import MAX_ACCEL, MAX_SPEED, ROBOT_RADIUS
from comatrack.geometry import rotation, wrap_angle

ContactCheck = Callable[[np.ndarray], "str | None"]
"""Maps a candidate base position (2,) to the kind of thing it would overlap ("wall", "furniture",
"person", "robot") or ``None`` when free."""


@dataclass
class RobotBase:
    """Pose ``(x, y, theta)`` in the world and body velocity ``(vx, vy, wz)``."""

    name: str
    pose: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = ROBOT_RADIUS
    max_speed: np.ndarray = field(default_factory=lambda: np.array(MAX_SPEED))
    max_accel: np.ndarray = field(default_factory=lambda: np.array(MAX_ACCEL))

    def command_velocity(self, action: np.ndarray) -> np.ndarray:
        """Body velocity (3,) a normalised action asks for (clipped to [-1, 1] first)."""
        return np.clip(np.asarray(action, dtype=float), -1.0, 1.0) * self.max_speed

    def step(self, action: np.ndarray, dt: float, substeps: int, contact: ContactCheck) -> set[str]:
        """Move for ``dt`` seconds toward the commanded velocity; returns the contact kinds met."""
        desired = self.command_velocity(action)
        change = np.clip(desired - self.velocity, -self.max_accel * dt, self.max_accel * dt)
        self.velocity = self.velocity + change
        contacts: set[str] = set()
        h = dt / substeps
        for _ in range(substeps):
            yaw = float(self.pose[2])
            move = rotation(yaw) @ self.velocity[:2] * h
            position, hit = self._advance(self.pose[:2], move, contact)
            if hit is not None:
                contacts.add(hit)
            self.pose = np.array([position[0], position[1], wrap_angle(yaw + self.velocity[2] * h)])
        return contacts

    @staticmethod
    def _advance(position: np.ndarray, move: np.ndarray, contact: ContactCheck) -> tuple[np.ndarray, str | None]:
        """Take the whole move if free, else slide along one world axis, else stop at first touch."""
        hit = contact(position + move)
        if hit is None:
            return position + move, None
        for slide in (move * [1.0, 0.0], move * [0.0, 1.0]):
            if np.any(slide) and contact(position + slide) is None:
                return position + slide, hit
        low, high = 0.0, 1.0
        for _ in range(6):
            mid = (low + high) / 2
            if contact(position + mid * move) is None:
                low = mid
            else:
                high = mid
        return position + low * move, hit
