"""One tracked object: a constant-velocity filterpy ``KalmanFilter`` in the odometry frame, its life cycle
and its appearance gallery."""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from comatrack.contract import Detection
from comatrack.memory.config import KalmanMemoryConfig


def inv2(S: np.ndarray) -> np.ndarray:
    """Closed-form inverse of a 2x2 matrix (filterpy's ``KalmanFilter.inv`` hook; 10x faster than LAPACK)."""
    (a, b), (c, d) = S.tolist()  # Python floats: the same IEEE arithmetic as numpy scalars, without their overhead
    return np.array([[d, -b], [-c, a]]) / (a * d - b * c)


class TrackState(enum.Enum):
    """Life cycle: TENTATIVE -(n_init hits)-> CONFIRMED <-(miss / hit)-> COASTING -(max_age)-> DELETED.
    A tentative track that misses is deleted at once."""

    TENTATIVE = "tentative"
    CONFIRMED = "confirmed"
    COASTING = "coasting"
    DELETED = "deleted"


@dataclass(frozen=True)
class MotionModel:
    """Matrices of the constant-velocity model over the state (x, y, vx, vy) (m, m/s)."""

    F: np.ndarray
    """(4, 4) transition over one step."""
    F_coast: np.ndarray
    """(4, 4) transition of a coasting step (velocity multiplied by ``coast_velocity_decay``)."""
    Q: np.ndarray
    """(4, 4) process noise of one step."""
    H: np.ndarray
    """(2, 4) measurement of the position."""

    @classmethod
    def from_config(cls, cfg: KalmanMemoryConfig) -> "MotionModel":
        F = np.eye(4)
        F[0, 2] = F[1, 3] = cfg.dt
        F_coast = F.copy()
        F_coast[2, 2] = F_coast[3, 3] = cfg.coast_velocity_decay
        F_coast[0, 2] = F_coast[1, 3] = cfg.dt * cfg.coast_velocity_decay
        Q = Q_continuous_white_noise(dim=2, dt=cfg.dt, spectral_density=cfg.process_noise, block_size=2,
                                     order_by_dim=False)
        return cls(F=F, F_coast=F_coast, Q=np.asarray(Q, dtype=float), H=np.eye(2, 4))


class Track:
    """A filterpy Kalman track with identity, life-cycle counters, appearance gallery and grounding EMA.

    Positions are in the odometry frame. ``time_since_update`` counts steps since the last matched
    detection (0 right after a match); ``detection`` is the detection matched this step (or ``None``).
    """

    def __init__(self, track_id: int, label: str, z: np.ndarray, R: np.ndarray, model: MotionModel,
                 cfg: KalmanMemoryConfig, detection: Detection, grounding: float, step: int) -> None:
        self.id = track_id
        self.label = label
        self.cfg = cfg
        self.model = model
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.F, kf.Q, kf.H = model.F, model.Q, model.H
        kf.x = np.array([z[0], z[1], 0.0, 0.0]).reshape(4, 1)
        P = np.zeros((4, 4))
        P[:2, :2] = R
        P[2:, 2:] = np.eye(2) * cfg.initial_velocity_std**2
        kf.P = P
        kf.R = R
        kf.inv = inv2
        self.kf = kf
        self.state = TrackState.TENTATIVE if cfg.n_init > 1 else TrackState.CONFIRMED
        self.hits = 1
        self.age = 1
        self.time_since_update = 0
        self.born_step = step
        self.last_seen_step = step
        self.resumed_step = step
        """Step at which the track's current run of matches began: its birth, or a match after coasting more
        than ``resume_gap`` steps (a long-unseen track's new detections may be someone else's)."""
        self.resumed_xy = np.array(z[:2], dtype=float)
        """Odometry-frame floor point (2,) of the match at ``resumed_step``."""
        self.last_xy = np.array(z[:2], dtype=float)
        """Odometry-frame floor point (2,) of the last matched detection."""
        self.gap_start_step = step
        """``last_seen_step`` before the latest match (the step the last gap in its matches began)."""
        self.gap_start_xy = self.last_xy
        """``last_xy`` before the latest match."""
        self.trail: deque[tuple[int, float, float]] = deque([(step, float(z[0]), float(z[1]))],
                                                            maxlen=cfg.gait_trail)
        """(step, x, y) of the last matched floor points (odometry frame), for :meth:`speed`."""
        self.birth_xy = np.asarray(detection.floor_xy, dtype=float).copy()
        """Robot-frame floor point (2,) where the track was first seen."""
        self.detection: Detection | None = detection
        self.match_d2 = 0.0
        self.match_app: float | None = None
        self.ambiguous_steps = 0
        """Consecutive steps the match was held back as ambiguous (see ``MultiObjectTracker``)."""
        self.hold_cost = 0.0
        """Sum of the costs of the contested detections over those steps (the evidence so far)."""
        self._gallery = np.zeros((cfg.gallery_size, 0))
        self._gallery_n = 0
        self._gallery_next = 0
        self.grounding = float(grounding)
        """EMA of the grounder's scores of the matched detections."""
        self.last_grounding = float(grounding)
        """Grounder score of the detection matched at the last hit."""
        self.add_appearance(detection.embedding)

    # -- state -------------------------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """State (4,) x, y (m), vx, vy (m/s) in the odometry frame."""
        return self.kf.x[:, 0]

    @property
    def P(self) -> np.ndarray:
        """State covariance (4, 4)."""
        return self.kf.P

    @property
    def is_confirmed(self) -> bool:
        """Confirmed or coasting (a real object, possibly unseen)."""
        return self.state in (TrackState.CONFIRMED, TrackState.COASTING)

    @property
    def visible(self) -> bool:
        return self.time_since_update == 0

    def is_newcomer(self, step: int) -> bool:
        """Whether the track's current run of matches began after ``step`` (born or resumed since): it cannot
        be someone seen at ``step`` on another track."""
        return self.resumed_step > step

    def first_match(self, since: int) -> tuple[int, float, float] | None:
        """(step, x, y) of the first matched floor point kept at or after step ``since`` (None if none)."""
        return next((p for p in self.trail if p[0] >= since), None)

    def speed(self, since: int, min_span: int) -> float | None:
        """Walking speed (m/s): the straight-line displacement between the first and the last matched floor
        point at or after step ``since``, over the time between; ``None`` if they span fewer than
        ``min_span`` steps."""
        first = self.first_match(since)
        last = self.trail[-1]
        if first is None or last[0] - first[0] < min_span:
            return None
        return math.hypot(last[1] - first[1], last[2] - first[2]) / ((last[0] - first[0]) * self.cfg.dt)

    # -- appearance --------------------------------------------------------------------------------------
    @property
    def gallery(self) -> np.ndarray:
        """Stored embeddings (M, D), M <= gallery_size (empty (0, 0) when the detector gives none)."""
        return self._gallery[: self._gallery_n]

    def add_appearance(self, embedding: np.ndarray | None) -> None:
        if embedding is None:
            return
        e = np.asarray(embedding, dtype=float).ravel()
        if self._gallery.shape[1] != e.size:
            self._gallery = np.zeros((self.cfg.gallery_size, e.size))
            self._gallery_n = self._gallery_next = 0
        self._gallery[self._gallery_next] = e
        self._gallery_next = (self._gallery_next + 1) % self.cfg.gallery_size
        self._gallery_n = min(self._gallery_n + 1, self.cfg.gallery_size)

    # -- life cycle --------------------------------------------------------------------------------------
    def predict(self) -> None:
        """Advance the filter one step; a track that missed last step coasts (damped velocity)."""
        F = self.model.F if self.time_since_update == 0 else self.model.F_coast
        self.kf.predict(F=F)
        self.age += 1
        self.time_since_update += 1
        self.detection = None
        self.match_d2 = 0.0
        self.match_app = None

    def update(self, z: np.ndarray, R: np.ndarray, detection: Detection, grounding: float, step: int,
               d2: float, app: float | None, add_appearance: bool = True) -> None:
        """Correct with a matched floor point z (2,) of covariance R (2, 2) (odometry frame)."""
        if self.time_since_update > self.cfg.resume_gap:
            self.resumed_step = step
            self.resumed_xy = np.array(z[:2], dtype=float)
        # filterpy's own reshaping of z and checks of R cost more than its arithmetic: give it a column and
        # the matrices it would use anyway
        self.kf.R = R
        self.kf.update(np.asarray(z, dtype=float).reshape(2, 1), H=self.model.H)
        self.hits += 1
        self.time_since_update = 0
        self.gap_start_step, self.gap_start_xy = self.last_seen_step, self.last_xy
        self.last_seen_step = step
        self.last_xy = np.array(z[:2], dtype=float)
        self.trail.append((step, float(z[0]), float(z[1])))
        self.detection = detection
        self.match_d2 = float(d2)
        self.match_app = app
        self.last_grounding = float(grounding)
        rate = self.cfg.grounding_rate
        self.grounding += rate * (float(grounding) - self.grounding)
        if add_appearance:
            self.add_appearance(detection.embedding)
        if self.state is TrackState.TENTATIVE and self.hits >= self.cfg.n_init:
            self.state = TrackState.CONFIRMED
        elif self.state is TrackState.COASTING:
            self.state = TrackState.CONFIRMED

    def mark_missed(self, protected: bool = False) -> None:
        """No detection this step: tentative tracks die, confirmed ones coast until ``max_age``
        (``target_max_age`` when ``protected``, i.e. the locked target, which coasts even when tentative)."""
        if self.state is TrackState.TENTATIVE:
            self.state = TrackState.COASTING if protected else TrackState.DELETED
            return
        limit = self.cfg.target_max_age if protected else self.cfg.max_age
        if self.time_since_update > limit:
            self.state = TrackState.DELETED
        elif self.state is TrackState.CONFIRMED:
            self.state = TrackState.COASTING

    def __repr__(self) -> str:
        x = self.x
        return (f"Track(id={self.id}, {self.label}, {self.state.value}, x=({x[0]:.2f}, {x[1]:.2f}), "
                f"v=({x[2]:.2f}, {x[3]:.2f}), hits={self.hits}, tsu={self.time_since_update})")
