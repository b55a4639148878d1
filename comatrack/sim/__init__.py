"""Simulation: the PyBullet tracking world, suites, metrics, the privileged expert and environments.

``import comatrack.sim`` registers the gymnasium id ``comatrack/Track-v0``. The world knows nothing
about how it is tracked: this package imports no perception, memory or planning stage.
"""

import gymnasium

from comatrack.sim.duel import DuelEnv
from comatrack.sim.env import TrackEnv
from comatrack.sim.episodes import Episode, load_episodes, save_episodes
from comatrack.sim.tracking import SimConfig, TrackingSim

if "comatrack/Track-v0" not in gymnasium.registry:
    gymnasium.register(id="comatrack/Track-v0", entry_point="comatrack.sim.env:TrackEnv")

__all__ = ["TrackEnv", "DuelEnv", "TrackingSim", "SimConfig", "Episode", "load_episodes", "save_episodes"]
