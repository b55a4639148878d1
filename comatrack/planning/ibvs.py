"""The ``ibvs`` proposer: image-based visual servoing on the target's bounding box.

As the EVT-Bench IBVS baseline: the box centre's horizontal offset drives the yaw rate, the box height
relative to a desired height (the size the target has at the follow distance) drives the forward speed;
the constant command is rolled out over the horizon.
"""

from __future__ import annotations

from typing import Any

from dataclasses import dataclass

import numpy as np

from comatrack.contract import N_WAYPOINTS, WAYPOINT_DT, ProposerInput
from comatrack.planning import _checks
from comatrack.planning.kinematics import hold_waypoints, rollout
from comatrack.planning.pursuit import latest_usable
from comatrack.registry import make_config, register

_VIEW_TURN = {"left": 1.0, "rear": 1.0, "right": -1.0}


@dataclass(frozen=True)
class IBVSConfig:
    """Parameters of the visual servo."""

    desired_height: float = 0.35
    """Box height / image height to hold (the target at about the follow distance)."""
    gain_forward: float = 1.5
    """Forward speed per unit of ``log(desired_height / height)`` (m/s)."""
    gain_yaw: float = 1.5
    """Yaw rate per unit of horizontal offset, offset in [-1, 1] from image centre to edge (rad/s)."""
    max_speed: float = 1.5
    """Forward speed bound (m/s); backing up is limited to half of it."""
    max_yaw_rate: float = 2.0
    """Yaw-rate bound (rad/s)."""
    image_size: tuple[int, int] = (640, 480)
    """``(width, height)`` in pixels when ``features`` lacks ``image_size``."""
    horizon: int = N_WAYPOINTS
    """Waypoints ``H``."""
    dt: float = WAYPOINT_DT
    """Waypoint spacing (s)."""

    def __post_init__(self) -> None:
        if not (0.0 < self.desired_height < 1.0):
            raise ValueError(f"desired_height must be in (0, 1), got {self.desired_height!r}")
        for name in ("gain_forward", "gain_yaw", "max_speed", "max_yaw_rate", "dt"):
            _checks.positive(name, getattr(self, name))
        _checks.positive_vector("image_size", self.image_size, 2)
        _checks.positive_int("horizon", self.horizon)


@register("proposer", "ibvs")
class IBVSProposer:
    """``propose`` reads the target box from ``features["box"]`` (x0, y0, x1, y1 px), with
    ``features["view"]`` and ``features["image_size"]`` (w, h), else from the newest belief's ``box`` and
    ``view``. A box in a side or rear view turns the robot toward that view at full yaw rate. Without a
    box it turns toward the belief's bearing; without either it stands still."""

    def __init__(self, config: IBVSConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(IBVSConfig, config, overrides)

    def command(self, inputs: ProposerInput) -> np.ndarray | None:
        """The servo's body velocity (3,) ``(vx, 0, wz)``, or ``None`` when nothing to servo on."""
        cfg = self.config
        features = inputs.features or {}
        belief = inputs.window[-1] if inputs.window else None
        box, view = features.get("box"), features.get("view")
        if box is None and belief is not None and belief.box is not None:
            box, view = belief.box, belief.view
        width, height = (float(v) for v in features.get("image_size", cfg.image_size))
        box = None if box is None else np.asarray(box, dtype=float).reshape(-1)
        if box is not None and box.shape == (4,) and np.all(np.isfinite(box)) and box[3] > box[1]:
            if view not in (None, "front"):
                return np.array([0.0, 0.0, _VIEW_TURN.get(str(view), 1.0) * cfg.max_yaw_rate])
            offset = ((box[0] + box[2]) / 2.0 - width / 2.0) / (width / 2.0)
            size = max((box[3] - box[1]) / height, 1e-3)
            vx = float(np.clip(cfg.gain_forward * np.log(cfg.desired_height / size), -0.5 * cfg.max_speed, cfg.max_speed))
            wz = float(np.clip(-cfg.gain_yaw * offset, -cfg.max_yaw_rate, cfg.max_yaw_rate))
            return np.array([vx, 0.0, wz])
        usable = latest_usable(inputs.window)
        if usable is None:
            return None
        bearing = float(np.arctan2(usable.position[1], usable.position[0]))
        return np.array([0.0, 0.0, float(np.clip(cfg.gain_yaw * bearing, -cfg.max_yaw_rate, cfg.max_yaw_rate))])

    def propose(self, inputs: ProposerInput) -> np.ndarray:
        """Waypoints (H, 3): the servo command held over the horizon."""
        command = self.command(inputs)
        if command is None:
            return hold_waypoints(self.config.horizon)
        return rollout(np.tile(command, (self.config.horizon, 1)), self.config.dt)
