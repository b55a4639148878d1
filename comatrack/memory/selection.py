"""Target selection: which track is the target, and how sure the memory is of it.

The lock is made once and kept:

* ``grounding`` (described instruction, DT): the visible track with the highest grounder score;
* ``first_in_view`` (generic "first person in your line of sight", AT): the visible person nearest the front
  camera axis (smallest |bearing| in the robot frame) at the start (during the first ``lock_settle`` steps the
  lock moves to a later-born track with a smaller bearing at birth, in case the first frame missed it);
* ``auto``: first-in-view until some step's grounder scores differ (spread > ``grounding_tie_tol``), grounding
  from then on for the rest of the episode.

Identity confidence c in [0, 1] (a heuristic, not a probability) follows per-step evidence with an EMA: a
match pulls c toward q_motion * q_appearance * q_grounding (each in [0, 1]: 1 for a perfect match, 0.5 at a
gate edge; q_grounding < 1 when another detection out-scores the target's by up to ``grounding_margin``); a
look-alike inside the target's gate costs up to ``ambiguity_penalty`` per step; an unseen step multiplies c by
``coast_confidence_decay``. Under ``reacquire_threshold`` the lock is re-acquired: with grounding, by a
visible track whose grounding EMA beats the lock's by ``grounding_margin``; in either mode, when the locked
track is deleted, by the best grounded visible track (described) or (generic) the visible newcomer nearest the
last belief (with ``reacquire_newcomers_only=False``, any visible track, newcomers first). A newcomer is a
track born, or matched again after coasting more than ``resume_gap`` steps, after the target was last seen.
Neither kind of lock waits for the deletion. Generic: once the locked track has been unseen ``release_unseen``
steps, it moves to a visible newcomer that began within walking reach (``reid_speed``, plus ``release_margin``)
of where the target was last seen. Described: once it has been unseen ``grounded_release_unseen`` steps, it
moves to the best-grounded visible newcomer if that one scores within ``grounding_margin`` of the lock and
beats every other visible track by it. Generic, the gait check (see :meth:`TargetSelector._gait`): a locked
track matched again after a gap, or held at a crossing, that then walks at another speed than the target
did gives the lock to the track that walks like the target.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from comatrack.memory.config import SELECTIONS, KalmanMemoryConfig
from comatrack.memory.track import Track

BEARING_SCALE: float = 0.2
"""Bearing gap (rad) between the two people nearest the front axis that makes a first-in-view lock sure."""


def bearing(xy: np.ndarray) -> float:
    """|bearing| (rad) of a robot-frame floor point (2,) from the front camera axis."""
    return abs(math.atan2(float(xy[1]), float(xy[0])))


class TargetSelector:
    """Holds the target lock (a track id) and its identity confidence."""

    def __init__(self, cfg: KalmanMemoryConfig) -> None:
        self.cfg = cfg
        self.reset()

    def reset(self, selection: str | None = None) -> None:
        selection = self.cfg.selection if selection is None else selection
        if selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {', '.join(SELECTIONS)}, got {selection!r}")
        self.selection = selection
        self.described = selection == "grounding"
        self.lock_id: int | None = None
        self.confidence = 0.0
        self.last_xy: np.ndarray | None = None
        self.last_seen_step: int | None = None
        """Tracker step at which the locked track was last matched."""
        self.switches = 0
        self.steps = 0
        self.gait: float | None = None
        """The target's walking speed (m/s; see :meth:`_gait`), None until measured."""
        self._probation: tuple[int, int, np.ndarray] | None = None
        """While a gait check is open: the step it opened, the step the target was last seen before it and
        the odometry-frame floor point (2,) where."""

    @property
    def mode(self) -> str:
        """The rule in force: ``grounding`` or ``first_in_view``."""
        return "grounding" if self.described else "first_in_view"

    def step(self, tracks: Sequence[Track], rival_d2: dict[int, float], informative: bool) -> Track | None:
        """Update the lock after the tracker's step. ``informative``: this step's grounder scores differ."""
        cfg = self.cfg
        if self.selection == "auto" and informative:
            self.described = True
        lock = next((t for t in tracks if t.id == self.lock_id), None) if self.lock_id is not None else None
        visible = [t for t in tracks if t.visible]
        self.steps += 1
        if self.steps <= cfg.lock_settle and not self.described and visible:
            lock = self._settle(tracks, lock)
        if lock is None:
            lock = self._acquire(visible)
        else:
            self._update_confidence(lock, visible, rival_d2, informative)
            unseen = lock.time_since_update
            if self.described and cfg.grounded_release_unseen and unseen >= cfg.grounded_release_unseen:
                lock = self._release_grounded(lock, visible)
            elif self.described and self.confidence < cfg.reacquire_threshold:
                lock = self._maybe_switch(lock, visible)
            elif not self.described and cfg.release_unseen and unseen >= cfg.release_unseen:
                lock = self._release(lock, visible)
            if not self.described and cfg.gait_window:
                lock = self._gait(lock, visible)
        if lock is not None:
            self.last_xy = lock.x[:2].copy()
            self.last_seen_step = lock.last_seen_step
        return lock

    # -- acquisition -------------------------------------------------------------------------------------
    def _acquire(self, visible: list[Track]) -> Track | None:
        if not visible:
            self.lock_id = None
            return None
        lost = self.lock_id is not None or self.last_xy is not None
        if self.described:
            ranked = sorted(visible, key=lambda t: t.last_grounding if not lost else t.grounding, reverse=True)
            margin = (ranked[0].last_grounding - ranked[1].last_grounding) if len(ranked) > 1 else self.cfg.grounding_margin
            confidence = 0.5 + 0.5 * (1.0 - math.exp(-max(margin, 0.0) / self.cfg.grounding_margin))
        elif lost:
            # a person tracked since before the target was last seen is someone else: prefer newcomers
            # (tracks born or resumed after that: the target come back), then the nearest to the last belief
            seen = self.last_seen_step if self.last_seen_step is not None else -1
            newcomers = [t for t in visible if t.is_newcomer(seen)]
            if self.cfg.reacquire_newcomers_only and not newcomers:
                self.lock_id = None
                return None
            ranked = sorted(visible, key=lambda t: (not t.is_newcomer(seen),
                                                    float(np.linalg.norm(t.x[:2] - self.last_xy))))
            confidence = 0.5 * self.cfg.reacquire_threshold
        else:
            ranked = sorted(visible, key=lambda t: bearing(t.detection.floor_xy))
            gap = bearing(ranked[1].detection.floor_xy) - bearing(ranked[0].detection.floor_xy) if len(ranked) > 1 else math.inf
            confidence = 0.5 + 0.5 * (1.0 - math.exp(-gap / BEARING_SCALE))
        if lost:
            self.switches += 1
            confidence *= 0.5
        self.lock_id = ranked[0].id
        self.confidence = float(confidence)
        return ranked[0]

    def _settle(self, tracks: Sequence[Track], lock: Track | None) -> Track | None:
        """At the episode start: the first-in-view track is the one with the smallest bearing at birth among
        the tracks born so far (a person missed in the first frame still counts as first in view)."""
        early = [t for t in tracks if t.born_step < self.cfg.lock_settle]
        if not early:
            return lock
        best = min(early, key=lambda t: bearing(t.birth_xy))
        if lock is None or best.id == lock.id:
            return lock
        self.lock_id = best.id
        self.last_xy = None
        return best

    def _release(self, lock: Track, visible: list[Track]) -> Track:
        """Generic instruction, the locked track long unseen: move the lock to the confirmed visible newcomer
        that began (was born or resumed) within walking reach of where the target was last seen, in the time
        since then, the nearest such start first; else keep the lock."""
        cfg = self.cfg
        seen = lock.last_seen_step
        candidates = []
        for t in visible:
            if t.id == lock.id or not t.is_confirmed or not t.is_newcomer(seen):
                continue
            start = float(np.linalg.norm(t.resumed_xy - lock.last_xy))
            if start <= cfg.reid_speed * (t.resumed_step - seen) * cfg.dt + cfg.release_margin:
                candidates.append((start, t))
        return self._move_lock(lock, candidates)

    def _move_lock(self, lock: Track, candidates: list[tuple[float, Track]]) -> Track:
        """Move the lock to the candidate with the smallest key, with a weak confidence (a quarter of
        ``reacquire_threshold``); keep ``lock`` when there is none."""
        if not candidates:
            return lock
        best = min(candidates, key=lambda item: item[0])[1]
        self.lock_id = best.id
        self.switches += 1
        self.confidence = 0.25 * self.cfg.reacquire_threshold
        return best

    def _release_grounded(self, lock: Track, visible: list[Track]) -> Track:
        """Described instruction, the locked track long unseen: move the lock to the best-grounded confirmed
        visible newcomer (born or resumed since the target was last seen) if its grounding is within
        ``grounding_margin`` of the lock's and beats every other visible track's by that margin; else keep
        the lock. The target seen again on a new track scores like the stale lock, so ``_maybe_switch``
        (a margin over the lock) never fires for it. There is no walking-reach test as in ``_release``:
        the lock's last floor points are often someone else's by then (an occluder's), and the grounder,
        not motion, carries identity here; a look-alike that matches the description as well as the
        target can take the lock."""
        cfg = self.cfg
        seen = lock.last_seen_step
        others = sorted((t for t in visible if t.id != lock.id and t.is_confirmed), key=lambda t: t.grounding,
                        reverse=True)
        if not others:
            return lock
        best = others[0]
        runner_up = others[1].grounding if len(others) > 1 else -math.inf
        lead = best.grounding - runner_up
        if (not best.is_newcomer(seen) or best.grounding < lock.grounding - cfg.grounding_margin
                or lead <= cfg.grounding_margin):
            return lock
        self.lock_id = best.id
        self.switches += 1
        self.confidence = float(0.5 + 0.5 * (1.0 - math.exp(-lead / cfg.grounding_margin))) * 0.8
        return best

    def _gait(self, lock: Track, visible: list[Track]) -> Track:
        """Generic instruction: clones look alike but each walks at its own speed. The target's (``gait``,
        m/s) is learnt from the locked track's speed over the last ``gait_window`` steps while nothing is
        in doubt; it follows faster measurements at ``gait_rate`` and slower ones at ``gait_decay``. A check
        opens when the locked track is matched again after more than ``gait_min_gap`` steps unseen, or while
        it is held back at a crossing. For ``gait_probation`` steps the track's speed since then is
        compared with ``gait``. Within ``gait_margin`` closes the check; standing says nothing. Otherwise
        the lock moves to the visible confirmed track that walks at the target's speed (over at least
        ``gait_candidate_span`` steps) and whose first match since the target was last seen lies within
        its walking reach of that spot (``gait`` times the time between, plus ``release_margin``). Until
        one does, the lock stays."""
        cfg = self.cfg
        now = self.steps - 1
        if lock.visible and lock.last_seen_step - lock.gap_start_step > cfg.gait_min_gap:
            self._probation = (now, lock.gap_start_step, lock.gap_start_xy.copy())
        elif lock.ambiguous_steps:  # held back at a crossing: whoever it follows next is checked too
            self._probation = (now, lock.last_seen_step, lock.last_xy.copy())
        if self._probation is None:
            recent = lock.speed(now - cfg.gait_window, cfg.gait_window) if lock.visible else None
            if not self._walking(recent):
                return lock
            rate = cfg.gait_rate if self.gait is None or recent > self.gait else cfg.gait_decay
            self.gait = recent if self.gait is None else self.gait + rate * (recent - self.gait)
            return lock
        start, seen, xy = self._probation
        if self.gait is None or now - start > cfg.gait_probation:
            self._probation = None
            return lock
        speed = lock.speed(max(start, now - cfg.gait_window), cfg.gait_window)
        if not self._walking(speed):
            return lock
        if abs(speed - self.gait) <= cfg.gait_margin:
            self._probation = None
            return lock
        candidates = []
        for t in visible:
            if t.id == lock.id or not t.is_confirmed:
                continue
            since = max(seen, t.resumed_step)
            first = t.first_match(since)
            other = t.speed(since, cfg.gait_candidate_span)
            if first is None or other is None or abs(other - self.gait) > cfg.gait_margin:
                continue
            reach = max(self.gait, cfg.gait_moving) * (first[0] - seen) * cfg.dt + cfg.release_margin
            if math.hypot(first[1] - xy[0], first[2] - xy[1]) <= reach:
                candidates.append((abs(other - self.gait), t))
        moved = self._move_lock(lock, candidates)
        if moved is not lock:
            self._probation = None
        return moved

    def _walking(self, speed: float | None) -> bool:
        """Whether a measured speed (m/s) is a walk that can tell people apart: not standing (under
        ``gait_moving``) and not faster than anyone walks (``reid_speed`` plus ``gait_margin``: a floor
        point thrown by occlusion)."""
        return speed is not None and self.cfg.gait_moving <= speed <= self.cfg.reid_speed + self.cfg.gait_margin

    def _maybe_switch(self, lock: Track, visible: list[Track]) -> Track:
        others = [t for t in visible if t.id != lock.id and t.is_confirmed]
        if not others:
            return lock
        best = max(others, key=lambda t: t.grounding)
        margin = best.grounding - lock.grounding
        if margin <= self.cfg.grounding_margin:
            return lock
        self.lock_id = best.id
        self.switches += 1
        self.confidence = float(0.5 + 0.5 * (1.0 - math.exp(-margin / self.cfg.grounding_margin))) * 0.8
        return best

    # -- confidence --------------------------------------------------------------------------------------
    def _update_confidence(self, lock: Track, visible: list[Track], rival_d2: dict[int, float],
                           informative: bool) -> None:
        cfg = self.cfg
        if not lock.visible:
            self.confidence *= cfg.coast_confidence_decay
            return
        q = 1.0 - 0.5 * min(1.0, lock.match_d2 / cfg.gate_chi2)
        if lock.match_app is not None:
            q *= 1.0 - 0.5 * min(1.0, lock.match_app / cfg.appearance_gate)
        if self.described and informative:
            best_other = max((t.last_grounding for t in visible if t.id != lock.id), default=-math.inf)
            deficit = best_other - lock.last_grounding
            if deficit > 0:
                q *= max(0.0, 1.0 - deficit / cfg.grounding_margin)
        self.confidence += cfg.confidence_rate * (q - self.confidence)
        rival = rival_d2.get(lock.id, math.inf)
        if rival < cfg.gate_chi2:
            self.confidence *= 1.0 - cfg.ambiguity_penalty * (1.0 - rival / cfg.gate_chi2)
        self.confidence = float(min(1.0, max(0.0, self.confidence)))


def grounding_scores(grounding: np.ndarray | Sequence[float] | None, count: int) -> np.ndarray:
    """The grounder's scores as an (count,) float array; ``None`` means all equal (zeros)."""
    scores = np.zeros(count) if grounding is None else np.asarray(grounding, dtype=float).ravel()
    if scores.shape != (count,):
        raise ValueError(f"grounding must have shape ({count},), got {scores.shape}")
    return scores
