"""People: appearance attributes and a kinematic walker that follows grid paths and avoids others."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from comatrack.geometry import wrap_angle
from comatrack.sim.paths import SearchGrid, plan_path
from comatrack.sim.scene import Scene

PERSON_RADIUS = 0.18
"""Collision radius of a person (m); with the robot's 0.3 m a bump puts the bases 0.48 m apart."""
PEOPLE_KEEP_AWAY = 0.6
"""Metres from walls that people's paths keep where they can (:func:`~comatrack.sim.paths.keep_away_penalty`)."""

COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.10, 0.10),
    "blue": (0.12, 0.25, 0.85),
    "green": (0.10, 0.60, 0.15),
    "yellow": (0.95, 0.85, 0.10),
    "white": (0.95, 0.95, 0.95),
    "black": (0.06, 0.06, 0.06),
    "orange": (0.95, 0.50, 0.05),
    "purple": (0.50, 0.15, 0.65),
    "grey": (0.50, 0.50, 0.50),
    "pink": (0.95, 0.55, 0.70),
    "brown": (0.45, 0.28, 0.12),
}
SKIN_TONES = ((0.96, 0.80, 0.69), (0.87, 0.67, 0.52), (0.68, 0.48, 0.34), (0.45, 0.31, 0.22))


@dataclass(frozen=True)
class Appearance:
    """Named appearance attributes; colours are keys of :data:`COLOURS`, ``None`` means no accessory."""

    shirt: str
    trousers: str
    hat: str | None = None
    backpack: str | None = None
    height: float = 1.75
    skin: int = 0

    def __post_init__(self) -> None:
        for name in ("shirt", "trousers", "hat", "backpack"):
            value = getattr(self, name)
            if value is not None and value not in COLOURS:
                raise ValueError(f"Appearance.{name}={value!r} is not one of {sorted(COLOURS)}")
        if not 1.4 <= self.height <= 2.1:
            raise ValueError(f"Appearance.height={self.height} must lie in [1.4, 2.1] m")
        if not 0 <= self.skin < len(SKIN_TONES):
            raise ValueError(f"Appearance.skin={self.skin} must index one of {len(SKIN_TONES)} skin tones")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Walker:
    """A person walking a route of waypoints along grid shortest paths.

    ``route`` (K, 2) waypoints (m); ``speed`` preferred walking speed (m/s). The target (``loop=False``)
    walks its route once, waits ``wait_steps`` control steps and then stops; distractors (``loop=True``)
    walk their route back and forth for the whole episode. The step on which the target finds its route
    done does not count towards ``wait_steps``: it stands still for ``wait_steps + 1`` steps before it is
    stopped (DESIGN's "waits 5-15 steps" is 6-16 standing steps; the packaged episodes' reference lengths
    were made so, and counting that step would change every episode).
    """

    name: str
    appearance: Appearance
    position: np.ndarray
    yaw: float
    route: np.ndarray
    speed: float
    wait_steps: int = 0
    loop: bool = False
    radius: float = PERSON_RADIUS
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    leg: int = 0
    path_index: int = 1
    state: str = "walking"
    waited: int = 0
    blocked_steps: int = 0
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    _paths: dict = field(default_factory=dict, repr=False)

    @property
    def stopped(self) -> bool:
        return self.state == "stopped"

    def plan_leg(self, scene: Scene, grid: SearchGrid) -> bool:
        """Plan the path to route point ``leg`` on ``grid`` (the people's free cells and keep-away cost, see
        :func:`~comatrack.sim.paths.plan_path`); False if it is unreachable. Paths between two route
        points are cached, so a looping walker plans each leg once."""
        goal = self.route[self.leg]
        key = (tuple(np.round(self.position, 1)), tuple(np.round(goal, 1)))
        path = self._paths.get(key)
        if path is None:
            path = plan_path(scene, self.position, goal, self.radius + 0.05, grid=grid)
            if path is None:
                return False
            self._paths[key] = path
            self._paths[key[::-1]] = path[::-1].copy()
        self.path, self.path_index = path, 1
        return True

    def step(self, dt: float, scene: Scene, grid: SearchGrid, others: list[tuple[np.ndarray, float, bool]]) -> None:
        """Advance one control step. ``others``: (position, radius, has_priority) of every other body."""
        self.velocity = np.zeros(2)
        if self.state == "stopped":
            return
        if self.state == "waiting":
            self.waited += 1
            if self.waited >= self.wait_steps:
                self.state = "stopped"
            return
        if self.path_index >= len(self.path):
            self._next_leg(scene, grid)
            if self.state != "walking" or self.path_index >= len(self.path):
                return
        target = self.path[self.path_index]
        delta = target - self.position
        distance = math.hypot(delta[0], delta[1])
        if distance < 1e-6:
            self.path_index += 1
            return
        direction = delta / distance
        desired_yaw = math.atan2(direction[1], direction[0])
        heading_error = abs(wrap_angle(desired_yaw - self.yaw))
        speed = self.speed * min(max(math.cos(heading_error), 0.3), 1.0)
        speed *= self._crowding_factor(direction, others)
        step = min(speed * dt, distance)
        candidate = self.position + direction * step
        if not self._clear(candidate, scene, others):
            candidate = self._sidestep(direction, step, scene, others)
        if candidate is None:
            self.blocked_steps += 1
        else:
            self.blocked_steps = 0
            self.velocity = (candidate - self.position) / dt
            self.position = candidate
            if math.hypot(*(target - self.position)) < 0.15:
                self.path_index += 1
        turn = min(max(wrap_angle(desired_yaw - self.yaw), -4.0 * dt), 4.0 * dt)
        self.yaw = wrap_angle(self.yaw + turn)

    def _next_leg(self, scene: Scene, grid: SearchGrid) -> None:
        if self.leg + 1 < len(self.route):
            self.leg += 1
        elif self.loop:
            self.route = self.route[::-1].copy()
            self.leg = 1 if len(self.route) > 1 else 0
        else:
            self.state = "waiting" if self.wait_steps > 0 else "stopped"
            return
        if not self.plan_leg(scene, grid):
            self.state = "waiting" if not self.loop else "walking"
            self.path, self.path_index = np.array([self.position]), 1

    def _crowding_factor(self, direction: np.ndarray, others: list[tuple[np.ndarray, float, bool]]) -> float:
        factor = 1.0
        x, y = float(self.position[0]), float(self.position[1])
        for position, radius, priority in others:
            gap = math.hypot(position[0] - x, position[1] - y) - radius - self.radius
            if gap > 1.0:  # most bodies: decided without building the offset vector
                continue
            offset = position - self.position
            ahead = float(offset @ direction)
            reach = 1.0 if self.loop else 0.5  # the target walks on; others make way for it
            if ahead > 0 and gap < reach and ahead > 0.7 * (gap + radius + self.radius):
                factor = min(factor, 0.35 if priority else 0.6 if self.loop else 0.8)
        return factor

    def _clear(self, candidate: np.ndarray, scene: Scene, others: list[tuple[np.ndarray, float, bool]]) -> bool:
        if not scene.is_clear(candidate, self.radius):
            return False
        x, y = float(candidate[0]), float(candidate[1])
        for position, radius, _ in others:
            new = math.hypot(position[0] - x, position[1] - y)
            if new < radius + self.radius + 0.05 and new <= math.hypot(*(position - self.position)):
                return False
        return True

    def _sidestep(self, direction: np.ndarray, step: float, scene: Scene,
                  others: list[tuple[np.ndarray, float, bool]]) -> np.ndarray | None:
        normal = np.array([-direction[1], direction[0]])
        for forward, lateral in ((0.5, 0.6), (0.5, -0.6), (0.0, 1.0), (0.0, -1.0), (-0.4, 0.8), (-0.4, -0.8)):
            candidate = self.position + max(step, 0.03) * (forward * direction + lateral * normal)
            if self._clear(candidate, scene, others):
                return candidate
        return None
