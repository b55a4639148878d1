"""The ``pursuit`` proposer: a geometric follower that holds a distance behind the target."""

from __future__ import annotations

from typing import Any

from dataclasses import dataclass

import numpy as np

from comatrack.contract import N_WAYPOINTS, WAYPOINT_DT, ProposerInput, TargetBelief
from comatrack.geometry import wrap_angle
from comatrack.planning import _checks
from comatrack.planning.kinematics import hold_waypoints
from comatrack.registry import make_config, register


@dataclass(frozen=True)
class PursuitConfig:
    """Parameters of the pursuit proposer (m, s, rad)."""

    follow_distance: float = 2.25
    """Distance kept behind the target along the line of sight (m); EVT-Bench's safe zone is 1-3 m."""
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

    def __post_init__(self) -> None:
        _checks.non_negative("follow_distance", self.follow_distance)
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
    """Waypoint ``k``: step toward the point ``follow_distance`` short of the predicted target on the line
    from the previous waypoint, at most ``max_speed * dt`` per step, heading turned toward the target at
    most ``max_yaw_rate * dt`` per step. No usable target belief: stand still."""

    def __init__(self, config: PursuitConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(PursuitConfig, config, overrides)

    def propose(self, inputs: ProposerInput) -> np.ndarray:
        """Waypoints (H, 3) in the robot frame."""
        cfg = self.config
        belief = latest_usable(inputs.window)
        if belief is None:
            return hold_waypoints(cfg.horizon)
        target = np.asarray(belief.position, float).reshape(2)
        velocity = np.asarray(belief.velocity, float).reshape(2) if cfg.use_velocity else np.zeros(2)
        out = np.zeros((cfg.horizon, 3))
        pos, heading = np.zeros(2), 0.0
        for k in range(cfg.horizon):
            predicted = target + velocity * (k + 1) * cfg.dt
            sight = predicted - pos
            dist = float(np.linalg.norm(sight))
            if dist > 1e-9:
                goal = predicted - cfg.follow_distance * sight / dist
                step = goal - pos
                length = float(np.linalg.norm(step))
                limit = cfg.max_speed * cfg.dt
                pos = pos + (step if length <= limit else step * (limit / length))
                bearing = np.arctan2(*(predicted - pos)[::-1]) if np.linalg.norm(predicted - pos) > 1e-9 else heading
                turn = float(np.clip(wrap_angle(bearing - heading), -cfg.max_yaw_rate * cfg.dt, cfg.max_yaw_rate * cfg.dt))
                heading += turn
            out[k] = (pos[0], pos[1], wrap_angle(heading))
        return out
