"""Per-step rewards from the CoMaTrack paper (DESIGN §5).

Tracker: ``w_distance * exp(-0.5 ((d - 2.25) / 0.75)^2)`` + a facing reward + a persistence bonus for
consecutive steps in the safe zone + a terminal reward for success, penalties for losing the target or
colliding; in duel suites an opponent-aware safety term penalises unsafe proximity to the opponent.
The opponent gets the same Gaussian centred on 1.25 m (it contests the target).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from comatrack.sim.metrics import EpisodeOutcome, StepRecord


@dataclass(frozen=True)
class RewardConfig:
    """Reward weights; distances in metres."""

    w_distance: float = 1.0
    optimum: float = 2.25
    width: float = 0.75
    w_facing: float = 0.5
    w_persistence: float = 0.02
    persistence_cap: int = 25
    success_reward: float = 10.0
    lost_penalty: float = 10.0
    collision_penalty: float = 10.0
    w_opponent_safety: float = 1.0
    opponent_safe_distance: float = 1.0


TRACKER_REWARD = RewardConfig()
OPPONENT_REWARD = RewardConfig(optimum=1.25)


def distance_reward(distance: float, config: RewardConfig) -> float:
    return config.w_distance * float(np.exp(-0.5 * ((distance - config.optimum) / config.width) ** 2))


class RewardTracker:
    """Accumulates the persistence streak and returns each step's reward."""

    def __init__(self, config: RewardConfig = TRACKER_REWARD) -> None:
        self.config = config
        self.streak = 0

    def step(self, record: StepRecord, outcome: EpisodeOutcome | None, opponent_distance: float | None = None) -> float:
        """Reward of one step; ``outcome`` is given on the final step, ``opponent_distance`` in duels (m)."""
        cfg = self.config
        reward = distance_reward(record.distance, cfg)
        safe_zone = record.following and 1.0 <= record.distance <= 3.0
        reward += cfg.w_facing * float(record.following)
        self.streak = self.streak + 1 if safe_zone else 0
        reward += cfg.w_persistence * min(self.streak, cfg.persistence_cap)
        if opponent_distance is not None and opponent_distance < cfg.opponent_safe_distance:
            reward -= cfg.w_opponent_safety * (cfg.opponent_safe_distance - opponent_distance) / cfg.opponent_safe_distance
        if outcome is not None:
            if outcome.success:
                reward += cfg.success_reward
            if outcome.lost:
                reward -= cfg.lost_penalty
            if outcome.collision:
                reward -= cfg.collision_penalty
        return float(reward)
