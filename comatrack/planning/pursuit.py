"""The ``pursuit`` proposer: a geometric follower that holds a distance behind the target, and that walks
to a place with a clear view when a wall hides the target (``seek_sight``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from comatrack.contract import N_WAYPOINTS, WAYPOINT_DT, ProposerInput, TargetBelief
from comatrack.geometry import norm2, wrap_angle
from comatrack.planning import _checks
from comatrack.planning.kinematics import hold_waypoints
from comatrack.planning.sight import segments_blocked, wall_segments
from comatrack.registry import is_finite_number, make_config, register


@dataclass(frozen=True)
class PursuitConfig:
    """Parameters of the pursuit proposer (m, s, rad)."""

    follow_distance: float = 1.6
    """Distance kept behind the target along the line of sight (m) while no opponent robot has been seen;
    EVT-Bench's safe zone is 1-3 m. Nearer, a look-alike steps between robot and target less often (the
    flow proposer's single-robot labels use 1.6 m too)."""
    opponent_follow_distance: float | None = 2.25
    """Distance kept (m) once the input has carried an opponent belief in this episode (until ``reset``),
    and over the first ``opponent_watch`` steps: the benchmark expert's 2.25 m, which leaves room for the
    other robot; ``None``: ``follow_distance`` throughout."""
    opponent_watch: int = 10
    """Steps at an episode's start during which ``opponent_follow_distance`` is kept although no opponent
    has been seen yet: the cameras' first look around (the memory confirms a robot after a few
    detections)."""
    max_speed: float = 1.5
    """Largest planar speed of the plan (m/s)."""
    max_yaw_rate: float = 2.0
    """Largest heading rate (rad/s)."""
    use_velocity: bool = True
    """Predict the target forward with its belief velocity."""
    horizon: int = N_WAYPOINTS
    """Waypoints ``H``."""
    dt: float = WAYPOINT_DT
    """Waypoint spacing (s)."""
    seek_sight: bool = True
    """When lidar walls cut the line of sight to the predicted target, head for the nearest reachable
    viewpoint instead: a point ``sight_radii`` from the target with a clear view of it and a straight path
    from the robot that keeps ``path_clearance`` from the walls (see :mod:`comatrack.planning.sight`)."""
    sight_radii: tuple[float, ...] = (1.5, 2.25, 3.0)
    """Distances (m) from the target at which viewpoints are tried."""
    sight_bearings: int = 24
    """Viewpoints per distance, evenly spaced around the target."""
    path_clearance: float = 0.35
    """Clearance (m) of the straight path to a viewpoint from the lidar returns."""
    sight_clearance: float = 0.2
    """Clearance (m) of a viewpoint's sight line from the lidar returns (a view past a wall's edge)."""
    target_radius: float = 0.45
    """Lidar returns within this distance (m) of the predicted target are its own body, not walls (with
    ``body_sweep``, within it of its whole way there from the believed position)."""
    body_sweep: bool = False
    """Leave out the returns along the target's way from its believed position to the predicted one,
    not only those round the predicted point. Off (the shipped presets' behaviour), a target walking
    away from the robot at 0.3 m/s or more hides its own predicted position, so pursuit heads for a
    viewpoint beside its path, and the ``flow`` proposer defers to that plan: on 30-54 % of the steps of
    ``learned`` val episodes, about none in STT with the sweep. The ``learned`` preset with the sweep
    (``flow``'s ``sight``), 40 val episodes each: DT SR 72.5 -> 80.0 (7 gained, 4 lost), AT 57.5 ->
    42.5 (1 gained, 7 lost): the viewpoint plan, which keeps nearer the target than the flow does,
    helps among look-alikes (docs/experiments.md, "Results": the target's own body)."""
    wall_gap: float = 0.6
    """Neighbouring lidar returns at most this far apart (m) are joined into a wall."""

    def __post_init__(self) -> None:
        _checks.non_negative("follow_distance", self.follow_distance)
        if self.opponent_follow_distance is not None:
            _checks.non_negative("opponent_follow_distance", self.opponent_follow_distance)
        _checks.non_negative_int("opponent_watch", self.opponent_watch)
        _checks.positive_int("sight_bearings", self.sight_bearings)
        if not self.sight_radii or not all(is_finite_number(r) and r > 0 for r in self.sight_radii):
            raise ValueError(f"sight_radii must be finite distances > 0, got {self.sight_radii!r}")
        for name in ("path_clearance", "sight_clearance", "target_radius", "wall_gap"):
            _checks.non_negative(name, getattr(self, name))
        _checks.positive("max_speed", self.max_speed)
        _checks.positive("max_yaw_rate", self.max_yaw_rate)
        _checks.positive_int("horizon", self.horizon)
        _checks.positive("dt", self.dt)


def latest_usable(window: tuple[TargetBelief, ...]) -> TargetBelief | None:
    """The newest belief whose position and velocity are finite, or ``None``."""
    for belief in reversed(window):
        pos, vel = np.asarray(belief.position, float), np.asarray(belief.velocity, float)
        if pos.shape[-1:] == (2,) and np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)):
            return belief
    return None


@register("proposer", "pursuit")
class PursuitProposer:
    """Waypoint ``k``: step toward the point the distance of :meth:`advance` short of the predicted target
    on the line from the previous waypoint, at most ``max_speed * dt`` per step, heading turned toward the
    target at most ``max_yaw_rate * dt`` per step. With ``seek_sight``, while lidar walls hide the target
    (predicted ``H * dt`` ahead; its own body counts unless ``body_sweep``) the waypoints step toward the
    nearest viewpoint instead (still turning toward the target). No usable target belief: stand still."""

    def __init__(self, config: PursuitConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(PursuitConfig, config, overrides)
        self.reset()

    def reset(self) -> None:
        """Start an episode: no step seen, no opponent seen."""
        self.steps = 0
        self.opponent_seen = False

    def advance(self, inputs: ProposerInput) -> float:
        """Count one step of ``inputs`` and return the distance (m) to keep behind the target:
        ``opponent_follow_distance`` over the first ``opponent_watch`` steps and from the first input with
        an opponent belief on, else ``follow_distance``. :meth:`propose` and :meth:`sight_plan` call it:
        call one of them once per step."""
        cfg = self.config
        self.steps += 1
        self.opponent_seen = self.opponent_seen or inputs.opponent is not None
        if cfg.opponent_follow_distance is not None and (self.opponent_seen or self.steps <= cfg.opponent_watch):
            return cfg.opponent_follow_distance
        return cfg.follow_distance

    def propose(self, inputs: ProposerInput) -> np.ndarray:
        """Waypoints (H, 3) in the robot frame."""
        aim = self._aim(inputs)
        if aim is None:
            return hold_waypoints(self.config.horizon)
        distance, target, velocity = aim
        viewpoint = self._viewpoint(target, velocity, inputs, distance) if self.config.seek_sight else None
        return self._plan(target, velocity, viewpoint, distance)

    def sight_plan(self, inputs: ProposerInput) -> np.ndarray | None:
        """The plan (H, 3) toward a viewpoint while lidar walls hide the predicted target, or ``None`` when
        the robot sees it (or has no usable belief, or no viewpoint qualifies), whatever ``seek_sight``
        says. Lets other proposers defer to pursuit while the target is hidden."""
        aim = self._aim(inputs)
        if aim is None:
            return None
        distance, target, velocity = aim
        viewpoint = self._viewpoint(target, velocity, inputs, distance)
        return None if viewpoint is None else self._plan(target, velocity, viewpoint, distance)

    def _aim(self, inputs: ProposerInput) -> tuple[float, np.ndarray, np.ndarray] | None:
        """This step's distance to keep (m, see :meth:`advance`) and the target's position (2,) and
        velocity (2,) pursuit predicts with; ``None`` without a usable belief (the step still counts)."""
        distance = self.advance(inputs)
        belief = latest_usable(inputs.window)
        return None if belief is None else (distance, *self._target_motion(belief))

    def _plan(self, target: np.ndarray, velocity: np.ndarray, viewpoint: np.ndarray | None,
              distance: float) -> np.ndarray:
        """Waypoints (H, 3) toward ``distance`` (m) short of the predicted target, or toward ``viewpoint``."""
        cfg = self.config
        out = np.zeros((cfg.horizon, 3))
        # scalar arithmetic on Python floats: five steps of 2-vectors cost more in numpy calls than in maths
        tx, ty, vx, vy = float(target[0]), float(target[1]), float(velocity[0]), float(velocity[1])
        limit, max_turn = cfg.max_speed * cfg.dt, cfg.max_yaw_rate * cfg.dt
        x = y = heading = 0.0
        for k in range(cfg.horizon):
            px, py = tx + vx * (k + 1) * cfg.dt, ty + vy * (k + 1) * cfg.dt  # the predicted target
            dist = norm2(px - x, py - y)
            if dist > 1e-9:
                if viewpoint is None:
                    gx, gy = px - distance * (px - x) / dist, py - distance * (py - y) / dist
                else:
                    gx, gy = float(viewpoint[0]), float(viewpoint[1])
                sx, sy = gx - x, gy - y
                length = norm2(sx, sy)
                if length > limit:
                    sx, sy = sx * (limit / length), sy * (limit / length)
                x, y = x + sx, y + sy
                bearing = math.atan2(py - y, px - x) if norm2(px - x, py - y) > 1e-9 else heading
                heading += min(max(wrap_angle(bearing - heading), -max_turn), max_turn)
            out[k] = (x, y, wrap_angle(heading))
        return out

    def _target_motion(self, belief: TargetBelief) -> tuple[np.ndarray, np.ndarray]:
        """Position (2,) and the velocity (2,) pursuit predicts with (zero without ``use_velocity``)."""
        target = np.asarray(belief.position, float).reshape(2)
        velocity = np.asarray(belief.velocity, float).reshape(2) if self.config.use_velocity else np.zeros(2)
        return target, velocity

    def _viewpoint(self, position: np.ndarray, velocity: np.ndarray, inputs: ProposerInput,
                   follow: float) -> np.ndarray | None:
        """The nearest reachable point (2,) with a clear view of the target predicted ``H * dt`` ahead when
        the robot has none, preferring rings near ``follow`` (m); ``None`` when the robot sees it, or no
        candidate qualifies (then the plain pursuit runs)."""
        cfg = self.config
        target = position + velocity * cfg.horizon * cfg.dt
        lidar, angles = np.asarray(inputs.lidar, float).reshape(-1), np.asarray(inputs.lidar_angles, float).reshape(-1)
        if lidar.size == 0 or lidar.shape != angles.shape:
            return None
        body = np.stack([position, target]) if cfg.body_sweep else target
        walls = wall_segments(lidar, angles, inputs.lidar_max_range, cfg.wall_gap, body, cfg.target_radius)
        distance = float(np.linalg.norm(target))
        if distance <= cfg.target_radius:
            return None
        if not segments_blocked(np.zeros((1, 2)), (target * (1 - cfg.target_radius / distance))[None], walls)[0]:
            return None
        bearings = np.arange(cfg.sight_bearings) * (2 * np.pi / cfg.sight_bearings)
        radii = np.repeat(np.asarray(cfg.sight_radii, float), cfg.sight_bearings)
        ring = np.tile(np.column_stack([np.cos(bearings), np.sin(bearings)]), (len(cfg.sight_radii), 1))
        candidates = target + radii[:, None] * ring
        # the view is checked up to the target's body, not its centre (its own returns are not walls)
        near_target = target + cfg.target_radius * ring
        clear = ~segments_blocked(candidates, near_target, walls, cfg.sight_clearance)
        seen = np.flatnonzero(clear)  # the path check only for candidates that see the target
        clear[seen] = ~segments_blocked(np.zeros((len(seen), 2)), candidates[seen], walls, cfg.path_clearance)
        if not np.any(clear):
            return None
        cost = np.hypot(*candidates.T) + 0.5 * np.abs(radii - follow)
        return candidates[np.flatnonzero(clear)[np.argmin(cost[clear])]]
