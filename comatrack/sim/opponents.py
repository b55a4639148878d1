"""Scripted opponent behaviours that live in sim: ``static`` and ``random``.

A competitive opponent is any callable ``policy(observation, info) -> action`` handed to the env;
by default the env uses the privileged expert aiming 1.25 m behind the target (the opponent's optimum).
"""

from __future__ import annotations

import numpy as np

PATTERNS = ("dash", "strafe", "circle", "zigzag", "pause", "wander")


class StaticOpponent:
    """Never moves."""

    def __call__(self, observation=None, info=None) -> np.ndarray:
        return np.zeros(3)


class RandomOpponent:
    """Random motion patterns, each held for 10-30 steps, drawn from a seeded generator.

    Patterns: ``dash`` (forward or back), ``strafe`` (sideways), ``circle`` (forward while turning),
    ``zigzag`` (alternating lateral velocity), ``pause`` and ``wander`` (a random constant command).
    """

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self._pattern = "pause"
        self._left = 0
        self._params = np.zeros(3)
        self._t = 0

    def __call__(self, observation=None, info=None) -> np.ndarray:
        if self._left <= 0:
            self._pattern = PATTERNS[int(self.rng.integers(len(PATTERNS)))]
            self._left = int(self.rng.integers(10, 31))
            self._params = self.rng.uniform(-1.0, 1.0, 3)
        self._left -= 1
        self._t += 1
        a, b, c = self._params
        action = {
            "dash": np.array([0.8 * np.sign(a), 0.0, 0.0]),
            "strafe": np.array([0.0, np.sign(b), 0.0]),
            "circle": np.array([0.5 * abs(a), 0.0, 0.6 * np.sign(c)]),
            "zigzag": np.array([0.4 * a, np.sign(np.sin(self._t / 4.0)), 0.0]),
            "pause": np.zeros(3),
            "wander": 0.6 * self._params,
        }[self._pattern]
        return np.clip(action, -1.0, 1.0)
