"""The privileged expert: A* on the occupancy grid toward a goal on the target's trail.

The goal lies ``follow_distance`` metres (2.25 m by default; 1.25 m for a competing opponent) behind
the target along its trail. The expert drives straight there when the segment is clear, else along an
A* path on the grid with people and the other robot stamped in as obstacles. It faces the target and
eases its speed toward the goal. Besides the velocity command it returns the ``N_WAYPOINTS``-waypoint
``(x, y, theta)`` label in the robot frame (waypoint k at ``k * WAYPOINT_DT`` s), which SFT learns from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from comatrack.contract import MAX_SPEED, ROBOT_RADIUS, N_WAYPOINTS, WAYPOINT_DT
from comatrack.geometry import point_segment_distance, relative_pose, rotation, wrap_angle
from comatrack.sim.paths import astar, segment_clear, smooth
from comatrack.sim.scene import GRID_RESOLUTION
from comatrack.sim.tracking import TRACKER, TrackingSim


ROOM: float = 2 * ROBOT_RADIUS + 0.5
"""Distance (m) a goal keeps from the other robot."""
VIEW_TURNS: tuple[float, ...] = (0.5, -0.5, 1.0, -1.0)
"""Turns (rad) of the trail goal about the target that ``ExpertConfig.view_goals`` tries, in order."""


@dataclass(frozen=True)
class ExpertConfig:
    """Gains and margins of the expert (distances in m, speeds in m/s, gains in 1/s)."""

    follow_distance: float = 2.25
    clearance: float = 0.4
    obstacle_margin: float = 0.75
    position_gain: float = 1.6
    yaw_gain: float = 4.0
    lookahead: float = 0.6
    replan_every: int = 3
    view_goals: bool = False
    """Also keep people out of the goal's line of sight to the target, and when no goal on the trail has
    such a view, stand beside the target instead (the trail goal turned 0.5 or 1.0 rad about it). On the
    test splits it raised SR and TR on all six suites (docs/experiments.md, "Results"); off by default, because the
    episodes' reference lengths were measured without it."""

    def __post_init__(self) -> None:
        if self.follow_distance <= 0.6:
            raise ValueError(f"follow_distance={self.follow_distance} m must exceed 0.6 m")
        if self.clearance < 0.3:
            raise ValueError(f"clearance={self.clearance} m must be at least the robot radius 0.3 m")


@dataclass(frozen=True)
class ExpertAction:
    """The expert's normalised action (3,), its waypoint label (5, 3) and the goal (2,) in the world."""

    action: np.ndarray
    waypoints: np.ndarray
    goal: np.ndarray


class Expert:
    """Privileged expert for one robot of a :class:`TrackingSim`."""

    def __init__(self, sim: TrackingSim, robot: str = TRACKER, config: ExpertConfig | None = None) -> None:
        self.sim = sim
        self.robot = robot
        self.config = config or ExpertConfig()
        self.reset()

    def reset(self) -> None:
        """Forget the cached path and free-space grid. Optional: :meth:`act` also resets by itself when the
        sim has loaded another episode (or restarted one) since its last call."""
        self._path: np.ndarray | None = None
        self._age = 0
        self._free_static: np.ndarray | None = None
        self._episode = self.sim.episode
        self._step = self.sim.step_count

    def _follow_episode(self) -> None:
        """Reset when the sim's episode changed or its step count went back (a new or restarted episode):
        the cached grid belongs to the previous scene."""
        if self.sim.episode is not self._episode or self.sim.step_count < self._step:
            self.reset()
        self._step = self.sim.step_count

    def __call__(self, observation=None, info=None) -> np.ndarray:
        """Policy interface ``(observation, info) -> action``; the expert reads the sim directly."""
        return self.act().action

    # -- goal -----------------------------------------------------------------------------------
    def goal(self) -> np.ndarray:
        """Where to stand: ``follow_distance`` behind the target along its trail, or closer along the trail
        when a wall hides the target from there or the other robot stands there; on the line of sight
        when the trail folds back on itself."""
        target_xy = self.sim.target.position
        robots = [r.pose[:2] for name, r in self.sim.robots.items() if name != self.robot]
        follow = self.config.follow_distance
        candidates = []
        for behind in (follow, 0.7 * follow, 0.5 * follow):
            goal = self._trail_point(behind)
            if np.linalg.norm(goal - target_xy) < max(0.9, 0.45 * behind):
                los = self._line_of_sight_point()  # the trail folds back: stand off on the line of sight
                goal = los if self.sim.scene.clearance_at(los) > self.config.clearance else goal
            visible, room = self._sees_target(goal), self._room(goal, robots)
            candidates.append((visible, min(room, ROOM), -behind, goal))
            if visible and room > ROOM:
                return goal
        if self.config.view_goals and not any(c[0] for c in candidates):
            for angle in VIEW_TURNS:  # no view from the trail: beside the target
                goal = target_xy + rotation(angle) @ (candidates[0][3] - target_xy)
                if (self.sim.scene.clearance_at(goal) > self.config.clearance and self._sees_target(goal)
                        and self._room(goal, robots) > ROOM):
                    return goal
        return max(candidates, key=lambda c: c[:3])[3]

    def _sees_target(self, point: np.ndarray) -> bool:
        """Whether walls (and with ``view_goals`` other people) leave the line from ``point`` to the target
        clear."""
        target_xy = self.sim.target.position
        if not segment_clear(self.sim.scene, point, target_xy, 0.05):
            return False
        if not self.config.view_goals:
            return True
        others = [walker for walker in self.sim.walkers if walker is not self.sim.target]
        if not others:
            return True
        gaps = point_segment_distance(np.array([w.position for w in others]), point[None], target_xy[None])[0]
        return bool(np.all(gaps >= np.array([w.radius for w in others]) + 0.1))

    @staticmethod
    def _room(goal: np.ndarray, robots: list[np.ndarray]) -> float:
        """Distance (m) from ``goal`` to the nearest other robot (inf without one)."""
        return min((float(np.linalg.norm(goal - other)) for other in robots), default=np.inf)

    def _line_of_sight_point(self) -> np.ndarray:
        robot_xy = self.sim.robots[self.robot].pose[:2]
        target_xy = self.sim.target.position
        offset = robot_xy - target_xy
        distance = float(np.linalg.norm(offset))
        if distance < 1e-6:
            return robot_xy.copy()
        return target_xy + offset / distance * self.config.follow_distance

    def _trail_point(self, behind: float) -> np.ndarray:
        """The point ``behind`` metres back along the target's trail (the line-of-sight point if shorter)."""
        trail = self.sim.trails["target"]
        remaining = behind
        point = trail[-1]
        for previous in reversed(trail[:-1]):
            segment = float(np.linalg.norm(point - previous))
            if segment >= remaining:
                return point + (previous - point) * (remaining / max(segment, 1e-9))
            remaining -= segment
            point = previous
        return self._line_of_sight_point()

    # -- acting ---------------------------------------------------------------------------------
    def act(self) -> ExpertAction:
        self._follow_episode()
        sim, cfg = self.sim, self.config
        robot = sim.robots[self.robot]
        pose = robot.pose
        target_xy = sim.target.position
        goal = self.goal()
        obstacles = self._dynamic_obstacles()
        path = self._path_to(pose[:2], goal, obstacles)
        # speed along the path: proportional to the remaining length, plus the target's speed
        remaining = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0
        target_speed = float(np.linalg.norm(sim.target.velocity))
        speed = min(cfg.position_gain * remaining + (target_speed if remaining > 0.15 else 0.0), MAX_SPEED[0])
        aim = self._lookahead(path, cfg.lookahead)
        direction = aim - pose[:2]
        norm = float(np.linalg.norm(direction))
        world_velocity = direction / norm * speed if norm > 1e-6 and remaining > 0.05 else np.zeros(2)
        # back off if closer than the safe distance to the target
        to_target = target_xy - pose[:2]
        distance = float(np.linalg.norm(to_target))
        if distance < 1.3:
            world_velocity = world_velocity - to_target / max(distance, 1e-6) * (1.3 - distance) * 2.0
        # keep clear of what is near, judged from where the robot will be a quarter second from now
        ahead = pose[:2] + rotation(float(pose[2])) @ robot.velocity[:2] * 0.25
        world_velocity = self._keep_clear(ahead, world_velocity, self._nearby_blocks(pose[:2]))
        people = [(w.position, w.radius) for w in sim.walkers]
        robots = [(r.pose[:2], r.radius) for name, r in sim.robots.items() if name != self.robot]
        world_velocity = self._keep_clear(ahead, world_velocity, people)
        world_velocity = self._keep_clear(ahead, world_velocity, robots, margin=0.7)
        body_velocity = rotation(float(pose[2])).T @ world_velocity
        bearing = wrap_angle(np.arctan2(to_target[1], to_target[0]) - pose[2])
        yaw_rate = cfg.yaw_gain * bearing
        action = np.clip(np.r_[body_velocity, yaw_rate] / np.array(MAX_SPEED), -1.0, 1.0)
        return ExpertAction(action=action, waypoints=self._label(pose, path, speed, target_xy), goal=goal)

    def _label(self, pose: np.ndarray, path: np.ndarray, speed: float, target_xy: np.ndarray) -> np.ndarray:
        """Waypoints k = 1..5 along the path at ``speed``, each facing the target's predicted position."""
        waypoints = np.zeros((N_WAYPOINTS, 3))
        velocity = self.sim.target.velocity
        for k in range(1, N_WAYPOINTS + 1):
            t = k * WAYPOINT_DT
            point = self._lookahead(path, speed * t, from_start=True)
            future_target = target_xy + velocity * t
            heading = float(np.arctan2(*(future_target - point)[::-1]))
            waypoints[k - 1] = relative_pose(np.r_[point, heading], pose)
        return waypoints

    @staticmethod
    def _lookahead(path: np.ndarray, distance: float, from_start: bool = True) -> np.ndarray:
        """The point ``distance`` metres along ``path`` (its end if shorter)."""
        remaining = distance
        for a, b in zip(path[:-1], path[1:]):
            segment = float(np.linalg.norm(b - a))
            if segment >= remaining:
                return a + (b - a) * (remaining / max(segment, 1e-9))
            remaining -= segment
        return path[-1].copy()

    def _dynamic_obstacles(self) -> list[tuple[np.ndarray, float]]:
        sim = self.sim
        obstacles = [(w.position, w.radius) for w in sim.walkers]
        obstacles += [(r.pose[:2], r.radius) for name, r in sim.robots.items() if name != self.robot]
        return obstacles

    def _nearby_blocks(self, position: np.ndarray, reach: float = 1.0) -> list[tuple[np.ndarray, float]]:
        """Nearest points (as zero-radius obstacles) of the walls and furniture within ``reach`` (m)."""
        scene = self.sim.scene
        nearest = np.clip(position, scene._centers - scene._halves, scene._centers + scene._halves)
        close = np.linalg.norm(nearest - position, axis=1) < reach
        return [(point, 0.0) for point in nearest[close]]

    @staticmethod
    def _keep_clear(position: np.ndarray, velocity: np.ndarray, obstacles: list[tuple[np.ndarray, float]],
                    margin: float = 0.4) -> np.ndarray:
        """Remove the velocity component toward any obstacle closer than ``margin`` (m) of free gap."""
        for centre, r in obstacles:
            offset = centre - position
            distance = float(np.linalg.norm(offset))
            gap = distance - r - ROBOT_RADIUS
            if gap >= margin or distance < 1e-6:
                continue
            normal = offset / distance
            approach = float(velocity @ normal)
            if approach > 0:
                velocity = velocity - normal * approach * min(1.0, (margin - gap) / (margin - 0.2))
        return velocity

    def _path_to(self, start: np.ndarray, goal: np.ndarray, obstacles: list[tuple[np.ndarray, float]]) -> np.ndarray:
        sim, cfg = self.sim, self.config
        radius = cfg.clearance
        if self._segment_free(start, goal, obstacles):
            self._path = None
            return np.array([start, goal])
        self._age += 1
        if self._path is not None and self._age < cfg.replan_every:
            # reuse the cached path from the point nearest to the robot
            nearest = int(np.argmin(np.linalg.norm(self._path - start, axis=1)))
            return np.vstack([start, self._path[nearest + 1:]]) if nearest + 1 < len(self._path) else np.array([start, goal])
        self._age = 0
        if self._free_static is None:
            self._free_static = sim.scene.free_mask(ROBOT_RADIUS + 0.02)
            self._penalty = np.clip(cfg.obstacle_margin - sim.scene.clearance, 0.0, None) * (3.0 / cfg.obstacle_margin)
        free = self._free_static.copy()
        penalty = self._penalty.copy()
        for position, r in obstacles:
            if np.linalg.norm(position - goal) < 0.3:
                continue
            hard = r + ROBOT_RADIUS + (0.25 if r >= ROBOT_RADIUS else 0.02)  # give robots a wider berth
            window, distance = self._disc(position, hard + 0.5)
            free[window] &= distance > hard
            penalty[window] += 3.0 * (distance <= hard + 0.5)
        start_cell, goal_cell = sim.scene.cell(start), sim.scene.cell(goal)
        free[start_cell] = True
        if not free[goal_cell]:
            goal_cell = self._nearest_free(free, goal_cell)
        cells = astar(free, start_cell, goal_cell, penalty) if goal_cell is not None else None
        if cells is None:  # people block the way: plan through them, _keep_clear still avoids contact
            free = self._free_static.copy()
            free[start_cell] = True
            goal_cell = sim.scene.cell(goal) if free[sim.scene.cell(goal)] else self._nearest_free(free, sim.scene.cell(goal))
            cells = astar(free, start_cell, goal_cell, self._penalty) if goal_cell is not None else None
        if cells is None:
            self._path = None
            return np.array([start, start])  # no way through right now: hold position
        points = np.array([sim.scene.cell_center(r, c) for r, c in cells])
        points[0] = start
        self._path = smooth(sim.scene, points, radius)
        return self._path

    def _disc(self, centre: np.ndarray, radius: float) -> tuple[tuple[slice, slice], np.ndarray]:
        """The grid window around ``centre`` (m) reaching ``radius`` and its cells' distances to it (m)."""
        scene = self.sim.scene
        reach = int(np.ceil(radius / GRID_RESOLUTION)) + 1
        row, col = scene.cell(centre)
        r0, c0 = max(row - reach, 0), max(col - reach, 0)
        r1, c1 = min(row + reach + 1, scene.occupancy.shape[0]), min(col + reach + 1, scene.occupancy.shape[1])
        rows, cols = np.mgrid[r0:r1, c0:c1]
        distance = np.hypot((cols + 0.5) * GRID_RESOLUTION - centre[0], (rows + 0.5) * GRID_RESOLUTION - centre[1])
        return (slice(r0, r1), slice(c0, c1)), distance

    def _segment_free(self, a: np.ndarray, b: np.ndarray, obstacles: list[tuple[np.ndarray, float]]) -> bool:
        if not segment_clear(self.sim.scene, a, b, self.config.clearance):
            return False
        for position, r in obstacles:
            gap = float(point_segment_distance(position[None], a[None], b[None])[0, 0])
            if gap < r + self.config.clearance and np.linalg.norm(position - b) > 0.3:
                return False
        return True

    @staticmethod
    def _nearest_free(free: np.ndarray, cell: tuple[int, int]) -> tuple[int, int] | None:
        candidates = np.argwhere(free)
        if len(candidates) == 0:
            return None
        nearest = candidates[int(np.argmin(((candidates - np.array(cell)) ** 2).sum(axis=1)))]
        return int(nearest[0]), int(nearest[1])
