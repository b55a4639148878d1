"""The ``none`` safety filter: converts the proposal to velocities and vouches for nothing else."""

from __future__ import annotations

from typing import Any

from dataclasses import dataclass

import numpy as np

from comatrack.contract import N_WAYPOINTS, WAYPOINT_DT, CertifiedPlan, Obstacles, RobotState
from comatrack.planning import _checks
from comatrack.planning.kinematics import brake_velocities, rollout, waypoints_to_velocities
from comatrack.registry import make_config, register


@dataclass(frozen=True)
class PassthroughConfig:
    """Parameters of the pass-through filter."""

    horizon: int = N_WAYPOINTS
    """Plan intervals ``H``."""
    dt: float = WAYPOINT_DT
    """Interval length (s)."""

    def __post_init__(self) -> None:
        _checks.positive_int("horizon", self.horizon)
        _checks.positive("dt", self.dt)


@register("safety", "none")
class PassthroughFilter:
    """``certify`` returns the proposal's exact-inverse velocities (``source="passthrough"``, success);
    a malformed or non-finite proposal gives a brake with ``success=False``. Never raises."""

    def __init__(self, config: PassthroughConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(PassthroughConfig, config, overrides)

    def reset(self) -> None:
        """Nothing to forget."""

    def certify(self, waypoints: np.ndarray, state: RobotState, obstacles: Obstacles) -> CertifiedPlan:
        """Pass the plan (H, 3) through; ``obstacles`` are ignored."""
        cfg = self.config
        try:
            w = np.asarray(waypoints, dtype=float)
            if w.shape == (cfg.horizon, 3) and np.all(np.isfinite(w)):
                return CertifiedPlan(waypoints_to_velocities(w, cfg.dt), w.copy(), True, 0.0, 0.0, "passthrough")
        except (TypeError, ValueError):
            pass
        u = brake_velocities(np.asarray(state.velocity, dtype=float).reshape(-1)[:3], cfg.horizon, cfg.dt)
        return CertifiedPlan(u, rollout(u, cfg.dt), False, 0.0, 0.0, "brake")
