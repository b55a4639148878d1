"""EVT-Bench metrics, computed as its code does (DESIGN §3), usable on any log of step records.

Per step: ``following`` = distance <= 3.0 m and the target covers more than 3000/(640*480) and less
than 30 % of the front image. An episode ends at the first of: a collision (distance < 0.5 m, or
robot-robot contact in duel suites), lost (more than 20 steps with distance > 4.0 m since the last
following step), the target stopping, the step cap. Success: before the cap, the target stopped and
1.0 <= distance <= 3.0 and following; at the cap, following.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

COLLISION_DISTANCE = 0.5
FOLLOW_DISTANCE = 3.0
LOST_DISTANCE = 4.0
LOST_PATIENCE = 20
SUCCESS_DISTANCE = (1.0, 3.0)
MIN_PIXEL_FRACTION = 3000 / (640 * 480)
MAX_PIXEL_FRACTION = 0.30
END_REASONS = ("collision", "lost", "target_stopped", "max_steps")


@dataclass(frozen=True)
class StepRecord:
    """One step of an episode: robot-target base distance (m), the target's share of the front image's
    pixels, whether the target has stopped, and robot-robot contact; ``scene_contact`` marks contact with
    walls or furniture (reported as its own rate, it ends nothing)."""

    distance: float
    target_pixel_fraction: float
    target_stopped: bool
    robot_contact: bool = False
    scene_contact: bool = False

    @property
    def following(self) -> bool:
        return (self.distance <= FOLLOW_DISTANCE
                and MIN_PIXEL_FRACTION < self.target_pixel_fraction < MAX_PIXEL_FRACTION)

    def to_dict(self) -> dict[str, float | bool]:
        """The fields and ``following``, as the envs' ``info["step_record"]`` gives them."""
        return {"distance": self.distance, "target_pixel_fraction": self.target_pixel_fraction,
                "target_stopped": self.target_stopped, "robot_contact": self.robot_contact,
                "scene_contact": self.scene_contact, "following": self.following}


@dataclass(frozen=True)
class EpisodeOutcome:
    """How an episode ended. ``steps`` counts the records walked, ``following_steps`` those following."""

    success: bool
    collision: bool
    lost: bool
    steps: int
    following_steps: int
    end_reason: str
    robot_contact: bool = False
    scene_contact_steps: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


class OutcomeTracker:
    """Walks step records one at a time; ``end_reason`` becomes non-``None`` at the first ending."""

    def __init__(self, max_steps: int = 300) -> None:
        if max_steps < 1:
            raise ValueError(f"max_steps={max_steps} must be at least 1")
        self.max_steps = max_steps
        self.steps = 0
        self.following_steps = 0
        self.lost_counter = 0
        self.scene_contact_steps = 0
        self.end_reason: str | None = None
        self._last: StepRecord | None = None

    def update(self, record: StepRecord) -> str | None:
        """Account for one more step; returns the end reason if the episode ends here."""
        if self.end_reason is not None:
            raise RuntimeError("the episode already ended; start a new OutcomeTracker")
        distance = float(record.distance)
        if not np.isfinite(distance) or not np.isfinite(record.target_pixel_fraction):
            raise ValueError(f"step {self.steps}: distance and target_pixel_fraction must be finite, got {record}")
        self.steps += 1
        self._last = record
        following = record.following
        self.following_steps += int(following)
        self.scene_contact_steps += int(record.scene_contact)
        if following:
            self.lost_counter = 0
        elif distance > LOST_DISTANCE:
            self.lost_counter += 1
        if distance < COLLISION_DISTANCE or record.robot_contact:
            self.end_reason = "collision"
        elif self.lost_counter > LOST_PATIENCE:
            self.end_reason = "lost"
        elif record.target_stopped:
            self.end_reason = "target_stopped"
        elif self.steps >= self.max_steps:
            self.end_reason = "max_steps"
        return self.end_reason

    def outcome(self) -> EpisodeOutcome:
        """The outcome so far; an episode whose records ran out without an ending is judged as at the cap."""
        last = self._last
        if last is None:
            raise ValueError("no step records: an episode needs at least one step")
        reason = self.end_reason or "max_steps"
        if reason == "target_stopped":
            success = SUCCESS_DISTANCE[0] <= last.distance <= SUCCESS_DISTANCE[1] and last.following
        elif reason == "max_steps":
            success = last.following
        else:
            success = False
        return EpisodeOutcome(
            success=bool(success), collision=reason == "collision", lost=reason == "lost", steps=self.steps,
            following_steps=self.following_steps, end_reason=reason,
            robot_contact=reason == "collision" and bool(last.robot_contact),
            scene_contact_steps=self.scene_contact_steps)


def episode_outcome(records: Iterable[StepRecord], reference_length: int, max_steps: int = 300) -> EpisodeOutcome:
    """Walk ``records`` in order and stop at the first ending (DESIGN §3).

    ``reference_length`` (the expert's steps) is validated here and used by :func:`summarize` for TR.
    """
    if reference_length < 1:
        raise ValueError(f"reference_length={reference_length} must be at least 1")
    tracker = OutcomeTracker(max_steps)
    for record in records:
        if tracker.update(record) is not None:
            break
    return tracker.outcome()


def _interval(values: np.ndarray, rng: np.random.Generator, statistic, resamples: int) -> list[float]:
    n = len(values)
    index = rng.integers(0, n, size=(resamples, n))
    stats = np.array([statistic(i) for i in index])
    return [float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))]


def summarize(outcomes: Sequence[EpisodeOutcome], reference_lengths: Sequence[int], resamples: int = 2000,
              seed: int = 0) -> dict[str, object]:
    """SR, TR, CR in percent with 95 % bootstrap intervals, and contact rates.

    TR is pooled as EVT-Bench does: sum of following steps over sum of max(steps, reference length).
    Returns ``{"episodes", "SR", "TR", "CR", "SR_ci", "TR_ci", "CR_ci", "scene_contact_rate",
    "robot_contact_rate"}``; the ``*_ci`` values are ``[low, high]`` and the rates are percentages of
    episodes with any wall/furniture contact and ending in robot-robot contact.
    """
    if len(outcomes) != len(reference_lengths):
        raise ValueError(f"{len(outcomes)} outcomes but {len(reference_lengths)} reference lengths")
    if not outcomes:
        raise ValueError("summarize needs at least one outcome")
    success = np.array([o.success for o in outcomes], dtype=float)
    collision = np.array([o.collision for o in outcomes], dtype=float)
    following = np.array([o.following_steps for o in outcomes], dtype=float)
    denominator = np.array([max(o.steps, int(r)) for o, r in zip(outcomes, reference_lengths)], dtype=float)
    rng = np.random.default_rng(seed)
    summary: dict[str, object] = {
        "episodes": len(outcomes),
        "SR": 100 * float(success.mean()),
        "TR": 100 * float(following.sum() / denominator.sum()),
        "CR": 100 * float(collision.mean()),
        "SR_ci": _interval(success, rng, lambda i: 100 * success[i].mean(), resamples),
        "TR_ci": _interval(following, rng, lambda i: 100 * following[i].sum() / denominator[i].sum(), resamples),
        "CR_ci": _interval(collision, rng, lambda i: 100 * collision[i].mean(), resamples),
        "scene_contact_rate": 100 * float(np.mean([o.scene_contact_steps > 0 for o in outcomes])),
        "robot_contact_rate": 100 * float(np.mean([o.robot_contact for o in outcomes])),
    }
    return summary


def outcome_from_dict(data: Mapping[str, object]) -> EpisodeOutcome:
    """Rebuild an :class:`EpisodeOutcome` from :meth:`EpisodeOutcome.to_dict` output."""
    fields = EpisodeOutcome.__dataclass_fields__
    return EpisodeOutcome(**{k: data[k] for k in fields if k in data})  # type: ignore[arg-type]
