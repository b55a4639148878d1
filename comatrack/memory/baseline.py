"""The ``none`` memory: no tracking, no persistence — each step's best-grounded detection is the target."""

from __future__ import annotations

from collections import deque
from typing import Any, Sequence

import numpy as np

from comatrack.contract import Detection, MemoryOutput, OpponentBelief, TargetBelief
from comatrack.memory.config import NoneMemoryConfig
from comatrack.memory.frames import Frame
from comatrack.memory.selection import bearing, grounding_scores
from comatrack.registry import make_config, register


@register("memory", "none")
class NoneMemory:
    """Baseline: the detection with the highest grounder score (ties within ``grounding_tie_tol`` go to the
    one nearest the front axis) is the target, with identity confidence 1 / (number of tied detections), the highest-scored robot detection the opponent. Velocity is
    reported as 0 with ``velocity_std`` uncertainty; nothing is remembered except the window of past beliefs,
    which is re-expressed in the current robot frame with the odometry pose."""

    def __init__(self, config: NoneMemoryConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(NoneMemoryConfig, config, overrides)
        self.reset()

    def reset(self, selection: str | None = None) -> None:
        """Forget the window; ``selection`` is accepted for interface parity and ignored."""
        self._window: deque[tuple[np.ndarray, np.ndarray, TargetBelief]] = deque(maxlen=self.config.window)

    def update(self, detections: Sequence[Detection], grounding: np.ndarray | Sequence[float] | None,
               odometry: np.ndarray) -> MemoryOutput:
        cfg = self.config
        frame = Frame(odometry)
        scores = grounding_scores(grounding, len(detections))
        placed = [k for k, d in enumerate(detections) if d.floor_xy is not None]
        people = [k for k in placed if detections[k].label != "robot"]
        robots = [k for k in placed if detections[k].label == "robot"]
        target = None
        if people:
            best = max(scores[k] for k in people)
            ties = [k for k in people if scores[k] >= best - cfg.grounding_tie_tol]
            k = min(ties, key=lambda i: bearing(detections[i].floor_xy))
            target = self._belief(detections[k], 1.0 / len(ties))
            xy = np.asarray(detections[k].floor_xy, dtype=float)
            self._window.append((frame.points_to_odom(xy), frame.cov_to_odom(target.covariance[:2, :2]), target))
        opponent = None
        if robots:
            d = max((detections[k] for k in robots), key=lambda det: det.score)
            b = self._belief(d, 1.0)
            opponent = OpponentBelief(position=b.position, velocity=b.velocity, covariance=b.covariance,
                                      visible=True, steps_since_seen=0)
        window = tuple(self._reexpress(xy, cov, b, frame) for xy, cov, b in self._window)
        return MemoryOutput(target=target, opponent=opponent, window=window)

    def _belief(self, d: Detection, confidence: float) -> TargetBelief:
        cov = np.zeros((4, 4))
        cov[:2, :2] = np.asarray(d.floor_cov, dtype=float) if d.floor_cov is not None else np.eye(2) * self.config.measurement_std**2
        cov[2:, 2:] = np.eye(2) * self.config.velocity_std**2
        return TargetBelief(position=np.asarray(d.floor_xy, dtype=float).copy(), velocity=np.zeros(2), covariance=cov,
                            visible=True, steps_since_seen=0, identity_confidence=confidence, box=d.box, view=d.view)

    @staticmethod
    def _reexpress(xy: np.ndarray, cov: np.ndarray, b: TargetBelief, frame: Frame) -> TargetBelief:
        full = b.covariance.copy()
        full[:2, :2] = frame.rot.T @ cov @ frame.rot
        return TargetBelief(position=frame.points_to_robot(xy), velocity=b.velocity, covariance=full,
                            visible=b.visible, steps_since_seen=b.steps_since_seen,
                            identity_confidence=b.identity_confidence, box=b.box, view=b.view)
