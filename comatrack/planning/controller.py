"""The ``velocity`` controller: the certified plan's first interval as the env's normalised action."""

from __future__ import annotations

from typing import Any

from dataclasses import dataclass

import numpy as np

from comatrack.contract import CONTROL_DT, MAX_ACCEL, MAX_SPEED, CertifiedPlan, RobotState
from comatrack.planning import _checks
from comatrack.registry import make_config, register


@dataclass(frozen=True)
class VelocityControllerConfig:
    """Parameters of the velocity controller."""

    max_speed: tuple[float, float, float] = MAX_SPEED
    """Velocities ``(vx m/s, vy m/s, wz rad/s)`` that map to a normalised action of 1."""
    rate_limit: bool = False
    """Also limit the change from the current velocity to ``max_accel * control_dt`` per step."""
    max_accel: tuple[float, float, float] = MAX_ACCEL
    """Acceleration limits for ``rate_limit`` (m/s^2, m/s^2, rad/s^2)."""
    control_dt: float = CONTROL_DT
    """Control step (s) for ``rate_limit``."""

    def __post_init__(self) -> None:
        _checks.positive_vector("max_speed", self.max_speed, 3)
        _checks.positive_vector("max_accel", self.max_accel, 3)
        _checks.positive("control_dt", self.control_dt)
        if not isinstance(self.rate_limit, bool):
            raise ValueError(f"rate_limit must be a bool, got {self.rate_limit!r}")


@register("controller", "velocity")
class VelocityController:
    """``command(plan, state) -> (3,)`` in [-1, 1]: ``plan.velocities[0] / max_speed``, clipped.

    The plan is re-computed every control step (receding horizon), so only its first interval is executed.
    A non-finite plan or an empty one commands zero velocity.
    """

    def __init__(self, config: VelocityControllerConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(VelocityControllerConfig, config, overrides)

    def command(self, plan: CertifiedPlan, state: RobotState) -> np.ndarray:
        """Normalised body-velocity action ``(vx, vy, wz)`` (3,)."""
        cfg = self.config
        velocities = np.asarray(plan.velocities, dtype=float).reshape(-1, 3)
        if len(velocities) == 0 or not np.all(np.isfinite(velocities[0])):
            return np.zeros(3)
        target = velocities[0]
        if cfg.rate_limit:
            current = np.asarray(state.velocity, dtype=float).reshape(3)
            if np.all(np.isfinite(current)):
                step = np.asarray(cfg.max_accel) * cfg.control_dt
                target = np.clip(target, current - step, current + step)
        return np.clip(target / np.asarray(cfg.max_speed), -1.0, 1.0)
