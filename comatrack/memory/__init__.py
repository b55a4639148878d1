"""Memory: Kalman-filter target memory that keeps identity through occlusion (never imports sim).

Registered stages: ``memory/kalman`` (:class:`KalmanMemory`) and ``memory/none`` (:class:`NoneMemory`).
"""

from comatrack.memory.baseline import NoneMemory
from comatrack.memory.config import SELECTIONS, KalmanMemoryConfig, NoneMemoryConfig
from comatrack.memory.kalman import KalmanMemory
from comatrack.memory.track import Track, TrackState

__all__ = ["KalmanMemory", "KalmanMemoryConfig", "NoneMemory", "NoneMemoryConfig", "SELECTIONS", "Track",
           "TrackState"]
