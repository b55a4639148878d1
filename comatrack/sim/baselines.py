"""Privileged baselines that live in sim: EVT-Bench's ground-truth-box visual servo (``gt-servo``).

``GTServo`` reads the target's true box from the front camera's segmentation mask (in ``info``) and
servos on it: yaw rate from the box centre's horizontal offset, forward speed from the box's area
against a desired area. It plans around nothing; when the target is out of view it turns toward the
side where it was last seen.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np


@dataclass(frozen=True)
class GTServoConfig:
    """Gains of the servo; ``desired_area`` is the box area (fraction of the image) to hold."""

    yaw_gain: float = 2.0
    forward_gain: float = 25.0
    desired_area: float = 0.05
    search_yaw: float = 0.5

    def __post_init__(self) -> None:
        if not 0 < self.desired_area < 1:
            raise ValueError(f"desired_area={self.desired_area} must lie in (0, 1)")


def target_box(mask: np.ndarray, seg_id: int) -> np.ndarray | None:
    """The target's box ``(x0, y0, x1, y1)`` in pixels from a segmentation mask, or ``None`` if unseen."""
    rows = np.flatnonzero(np.any(mask == seg_id, axis=1))
    if len(rows) == 0:
        return None
    cols = np.flatnonzero(np.any(mask == seg_id, axis=0))
    return np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], dtype=float)


class GTServo:
    """Policy ``(observation, info) -> action``; needs ``info["segmentation"]`` and ``info["target_seg_id"]``."""

    def __init__(self, config: GTServoConfig | None = None) -> None:
        self.config = config or GTServoConfig()
        self._last_side = 0.0

    def reset(self) -> None:
        self._last_side = 0.0

    def __call__(self, observation: Any, info: Mapping[str, Any]) -> np.ndarray:
        segmentation = info.get("segmentation") or {}
        if "front" not in segmentation:
            raise ValueError("gt-servo needs info['segmentation']['front']: run the env with sensors='all' or 'front'")
        front = np.asarray(segmentation["front"])
        height, width = front.shape
        box = target_box(front, int(info["target_seg_id"]))
        cfg = self.config
        if box is None:
            return np.array([0.0, 0.0, cfg.search_yaw * (self._last_side or 1.0)])
        offset = ((box[0] + box[2]) / 2 - width / 2) / (width / 2)  # +1 at the right edge
        self._last_side = -float(np.sign(offset)) if abs(offset) > 0.05 else self._last_side
        area = (box[2] - box[0]) * (box[3] - box[1]) / (width * height)
        forward = np.clip(cfg.forward_gain * (cfg.desired_area - area), -0.5, 1.0)
        return np.clip(np.array([forward, 0.0, -cfg.yaw_gain * offset]), -1.0, 1.0)
