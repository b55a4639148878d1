"""Memory: Kalman-filter target memory that keeps identity through occlusion (never imports sim).

Registered stages: ``memory/kalman`` (:class:`KalmanMemory`) and ``memory/none`` (:class:`NoneMemory`), both
``reset(selection=None)`` / ``update(detections, grounding, odometry) -> MemoryOutput``.

Data flow of one ``kalman`` update (modules in brackets):

1. detections without a floor point are dropped and same-label detections from different views closer
   than ``merge_distance`` are fused (``kalman.fuse_views``); floor points and covariances are moved into
   the odometry frame with the odometry pose (``frames``);
2. per label ("person", "robot") a ``MultiObjectTracker`` (``tracker``) predicts every filterpy track
   (``track``: constant velocity, damped while coasting), gates by Mahalanobis distance and by likelihood
   against a person newly appearing (``birth_density``: a long-coasting track's broad prediction cannot take
   a look-alike 2 m away), and assigns with ``linear_sum_assignment`` on motion NLL + appearance
   (``association``; a track may stay unmatched rather than be forced onto a poor detection) in a matching
   cascade by steps unseen, with a rescue of thrown floor points for tracks seen a moment ago; a surprising
   floor point updates with an inflated covariance (``robust_d2``); near-ties between look-alike people are
   held back until the evidence separates them (robot tracks never are: there is one opponent); coasting
   tracks may be re-identified by appearance (described instructions only); tracks are born tentative,
   confirmed after ``n_init`` hits, coast when missed and are deleted after ``max_age`` (the locked target
   after ``target_max_age``);
3. ``TargetSelector`` (``selection``) keeps the target lock and identity confidence; a lost generic lock is
   re-acquired only on a track born after the target was last seen;
4. beliefs and the window of the last ``window`` target beliefs are expressed in the current robot frame.

``evaluation`` scores a memory on episodes with ground-truth identities; ``synthetic`` makes such episodes.
"""

from comatrack.memory.baseline import NoneMemory
from comatrack.memory.config import SELECTIONS, KalmanMemoryConfig, NoneMemoryConfig
from comatrack.memory.kalman import KalmanMemory
from comatrack.memory.track import Track, TrackState

__all__ = ["KalmanMemory", "KalmanMemoryConfig", "NoneMemory", "NoneMemoryConfig", "SELECTIONS", "Track",
           "TrackState"]
