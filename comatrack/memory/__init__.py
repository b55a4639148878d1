"""Memory: Kalman-filter target memory that keeps identity through occlusion (never imports sim).

Registered stages: ``memory/kalman`` (:class:`KalmanMemory`) and ``memory/none`` (:class:`NoneMemory`), both
``reset(selection=None)`` / ``update(detections, grounding, odometry) -> MemoryOutput``.

Data flow of one ``kalman`` update (modules in brackets):

1. detections without a floor point are dropped and same-label detections from different views closer
   than ``merge_distance`` are fused (``kalman.fuse_views``); floor points and covariances are moved into
   the odometry frame with the odometry pose (``frames``);
2. per label ("person", "robot") a ``MultiObjectTracker`` (``tracker``) predicts every filterpy track
   (``track``: constant velocity, damped while coasting), gates by Mahalanobis distance and assigns with
   ``linear_sum_assignment`` on motion NLL + appearance (``association``); near-ties between look-alikes are
   held back until the evidence separates them; coasting tracks may be re-identified by appearance
   (described instructions only); tracks are born tentative, confirmed after ``n_init`` hits, coast when
   missed and are deleted after ``max_age`` (the locked target after ``target_max_age``);
3. ``TargetSelector`` (``selection``) keeps the target lock and identity confidence;
4. beliefs and the window of the last ``window`` target beliefs are expressed in the current robot frame.

``evaluation`` scores a memory on episodes with ground-truth identities; ``synthetic`` makes such episodes.
"""

from comatrack.memory.baseline import NoneMemory
from comatrack.memory.config import SELECTIONS, KalmanMemoryConfig, NoneMemoryConfig
from comatrack.memory.kalman import KalmanMemory
from comatrack.memory.track import Track, TrackState

__all__ = ["KalmanMemory", "KalmanMemoryConfig", "NoneMemory", "NoneMemoryConfig", "SELECTIONS", "Track",
           "TrackState"]
