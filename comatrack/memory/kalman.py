"""The ``kalman`` memory: multi-object Kalman tracking of people and robots in the odometry frame, a target
lock with identity confidence, an opponent belief and a window of the last k target beliefs."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from comatrack.contract import Detection, MemoryOutput, OpponentBelief, TargetBelief
from comatrack.memory.config import KalmanMemoryConfig
from comatrack.memory.frames import Frame
from comatrack.memory.selection import TargetSelector, grounding_scores
from comatrack.memory.track import Track
from comatrack.memory.tracker import Measurements, MultiObjectTracker
from comatrack.registry import make_config, register


@dataclass(frozen=True)
class _Snapshot:
    """A target belief kept in the odometry frame so the window can be re-expressed in the current frame."""

    x: np.ndarray
    P: np.ndarray
    visible: bool
    steps_since_seen: int
    confidence: float
    track_id: int
    box: np.ndarray | None
    view: str | None


def fuse_views(detections: Sequence[Detection], grounding: np.ndarray, merge_distance: float
               ) -> tuple[list[Detection], np.ndarray]:
    """Drop detections without a usable floor point (none, or a non-finite point or covariance) and fuse
    same-label detections from *different* views closer than ``merge_distance`` (m): the higher-scored one
    is kept, with the covariance-weighted floor point and the larger grounder score. A fused group holds
    at most one detection per view (the nearest to the kept one)."""
    keep = [i for i, d in enumerate(detections) if _usable_floor(d)]
    dets = [detections[i] for i in keep]
    scores = np.asarray(grounding, dtype=float)[keep] if len(keep) else np.zeros(0)
    if merge_distance <= 0 or len(dets) < 2 or len({d.view for d in dets}) < 2:
        return dets, scores
    xy = np.array([d.floor_xy for d in dets], dtype=float)
    views, labels = _codes([d.view for d in dets]), _codes([d.label for d in dets])
    offsets = xy[:, None] - xy[None]
    distance = np.sqrt(np.add.reduce(offsets * offsets, axis=2))  # np.linalg.norm's arithmetic, without its checks
    close = (distance < merge_distance) & (views[:, None] != views[None]) & (labels[:, None] == labels[None])
    if not close.any():
        return dets, scores
    alive = np.ones(len(dets), dtype=bool)
    out_d: list[Detection] = []
    out_g: list[float] = []
    for i in np.argsort([-d.score for d in dets], kind="stable"):
        if not alive[i]:
            continue
        alive[i] = False
        near = _one_per_view(np.flatnonzero(alive & close[i]), distance[i], views)
        det, g = dets[i], scores[i]
        if near:
            group = [i, *near]
            alive[near] = False
            covs = [np.asarray(dets[k].floor_cov, dtype=float) if dets[k].floor_cov is not None else np.eye(2) * 0.02
                    for k in group]
            info = [np.linalg.inv(c + np.eye(2) * 1e-9) for c in covs]
            cov = np.linalg.inv(sum(info))
            mean = cov @ sum(w @ xy[k] for w, k in zip(info, group))
            det = Detection(view=det.view, box=det.box, score=det.score, label=det.label, embedding=det.embedding,
                            floor_xy=mean, floor_cov=cov, extra=det.extra)
            g = float(scores[group].max())
        out_d.append(det)
        out_g.append(g)
    return out_d, np.asarray(out_g, dtype=float)


def _usable_floor(detection: Detection) -> bool:
    """Whether a detection has a finite floor point and, if any, a finite floor covariance."""
    if detection.floor_xy is None:
        return False
    values = np.asarray(detection.floor_xy, dtype=float).ravel().tolist()
    if detection.floor_cov is not None:
        values += np.asarray(detection.floor_cov, dtype=float).ravel().tolist()
    return all(map(math.isfinite, values))  # on Python floats: a seventh of np.isfinite's cost per detection


def _one_per_view(candidates: np.ndarray, distance: np.ndarray, views: np.ndarray) -> list[int]:
    """Of the ``candidates`` (indices, ascending) to join a detection, the nearest of each view
    (``distance`` (N,) m to the detection, ``views`` (N,) codes), in ascending index order."""
    if len(set(views[candidates].tolist())) == len(candidates):
        return candidates.tolist()
    chosen: dict[int, int] = {}
    for k in sorted(candidates.tolist(), key=lambda k: distance[k]):
        chosen.setdefault(int(views[k]), k)
    return sorted(chosen.values())


def _codes(names: list[str]) -> np.ndarray:
    """(N,) integer codes of names, equal where the names are (cheaper to compare than string arrays)."""
    index = {name: k for k, name in enumerate(dict.fromkeys(names))}
    return np.array([index[name] for name in names])


@register("memory", "kalman")
class KalmanMemory:
    """Multi-object Kalman memory (filterpy, DeepSORT-like life cycle) with a target lock.

    ``reset(selection=None)`` starts an episode; ``selection`` ("auto", "grounding", "first_in_view")
    overrides ``config.selection`` for it. ``update(detections, grounding, odometry)`` takes one step's
    detections (N), grounder scores (N,) and the odometry pose (3,) and returns a :class:`MemoryOutput`
    whose beliefs and window are in the current robot frame.
    """

    def __init__(self, config: KalmanMemoryConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(KalmanMemoryConfig, config, overrides)
        self.people = MultiObjectTracker(self.config, "person")
        self.robots = MultiObjectTracker(self.config.for_robots(), "robot")
        self.selector = TargetSelector(self.config)
        self._default_cov = np.eye(2) * self.config.measurement_std**2
        self._min_cov = np.eye(2) * self.config.min_measurement_std**2
        self.reset()

    def reset(self, selection: str | None = None) -> None:
        """Forget everything; ``selection`` overrides the lock rule for this episode."""
        self.people.reset()
        self.robots.reset()
        self.selector.reset(selection)
        self.opponent_id: int | None = None
        self.step_count = 0
        self._window: deque[_Snapshot] = deque(maxlen=self.config.window)

    # -- public ------------------------------------------------------------------------------------------
    @property
    def target_track(self) -> Track | None:
        """The locked target's track (odometry frame), if any."""
        lock = self.selector.lock_id
        return None if lock is None else self.people.track(lock)

    @property
    def tracks(self) -> list[Track]:
        """All live tracks, people then robots."""
        return [*self.people.tracks, *self.robots.tracks]

    def update(self, detections: Sequence[Detection], grounding: np.ndarray | Sequence[float] | None,
               odometry: np.ndarray) -> MemoryOutput:
        """One step: detections (N) in the robot frame, grounder scores (N,) (None = all equal), odometry (3,)."""
        cfg = self.config
        frame = Frame(odometry)
        grounding = grounding_scores(grounding, len(detections))
        dets, scores = fuse_views(detections, grounding, cfg.merge_distance)
        people = [k for k, d in enumerate(dets) if d.label != "robot"]
        robots = [k for k, d in enumerate(dets) if d.label == "robot"]
        person_scores = scores[people]
        informative = person_scores.size > 1 and float(person_scores.max() - person_scores.min()) > cfg.grounding_tie_tol

        step = self.step_count
        lock = self.selector.lock_id
        reid = self.selector.described
        person_tracks = self.people.step(self._measurements([dets[k] for k in people], person_scores, frame),
                                         step, protected=lock, appearance_reid=reid,
                                         use_appearance=reid or cfg.generic_appearance)
        self.robots.step(self._measurements([dets[k] for k in robots], scores[robots], frame), step,
                         protected=self.opponent_id)
        target = self.selector.step(person_tracks, self.people.rival_d2, informative)
        self.step_count += 1

        if target is not None:
            snap = _Snapshot(target.x.copy(), target.P.copy(), target.visible, target.time_since_update,
                             self.selector.confidence, target.id,
                             None if target.detection is None else target.detection.box,
                             None if target.detection is None else target.detection.view)
            self._window.append(snap)
        window = self._beliefs(self._window, frame)
        belief = window[-1] if target is not None else None
        return MemoryOutput(target=belief, opponent=self._opponent(frame), window=window)

    # -- helpers -----------------------------------------------------------------------------------------
    def _measurements(self, dets: list[Detection], grounding: np.ndarray, frame: Frame) -> Measurements:
        n = len(dets)
        xy = np.array([d.floor_xy for d in dets], dtype=float).reshape(n, 2)
        R = np.array([self._default_cov if d.floor_cov is None else d.floor_cov for d in dets],
                     dtype=float).reshape(n, 2, 2)
        R = frame.cov_to_odom(R) + self._min_cov
        embedded = [d.embedding is not None for d in dets]
        has = np.array(embedded, dtype=bool)
        emb = None
        if n and all(embedded):
            emb = np.array([np.ravel(d.embedding) for d in dets], dtype=float)
        elif has.any():
            size = next(np.asarray(d.embedding).size for d in dets if d.embedding is not None)
            emb = np.zeros((n, size))
            for k, d in enumerate(dets):
                if d.embedding is not None:
                    emb[k] = np.asarray(d.embedding, dtype=float).ravel()
        return Measurements(frame.points_to_odom(xy), R, emb, has, grounding, xy, dets, frame.origin)

    @staticmethod
    def _beliefs(snaps: Sequence[_Snapshot], frame: Frame) -> tuple[TargetBelief, ...]:
        """Snapshots as beliefs in the current robot frame (one batched transform)."""
        if not snaps:
            return ()
        positions, velocities, covs = frame.state_to_robot(np.array([s.x for s in snaps]),
                                                           np.array([s.P for s in snaps]))
        return tuple(TargetBelief(position=p, velocity=v, covariance=c, visible=s.visible,
                                  steps_since_seen=s.steps_since_seen, identity_confidence=s.confidence,
                                  track_id=s.track_id, box=s.box, view=s.view)
                     for s, p, v, c in zip(snaps, positions, velocities, covs))

    def _opponent(self, frame: Frame) -> OpponentBelief | None:
        confirmed = [t for t in self.robots.tracks if t.is_confirmed]
        track = next((t for t in confirmed if t.id == self.opponent_id), None)
        if track is None:
            if not confirmed:
                self.opponent_id = None
                return None
            track = max(confirmed, key=lambda t: t.hits)
            self.opponent_id = track.id
        position, velocity, cov = frame.state_to_robot(track.x, track.P)
        return OpponentBelief(position=position, velocity=velocity, covariance=cov, visible=track.visible,
                              steps_since_seen=track.time_since_update, track_id=track.id)
