"""Every ending branch of episode_outcome on hand-made records, and summarize."""

import numpy as np
import pytest

from comatrack.sim.metrics import (MIN_PIXEL_FRACTION, EpisodeOutcome, StepRecord, episode_outcome,
                                   summarize)

SEEN = 0.05  # a target pixel fraction inside the facing window


def follow(distance=2.0, stopped=False, **kw):
    return StepRecord(distance, SEEN, stopped, **kw)


def test_following_needs_distance_and_visible_size():
    assert follow(3.0).following
    assert not follow(3.01).following
    assert not StepRecord(2.0, MIN_PIXEL_FRACTION, False).following
    assert not StepRecord(2.0, 0.30, False).following
    assert StepRecord(2.0, 0.2999, False).following


def test_collision_by_distance_ends_first():
    records = [follow(), follow(0.49, stopped=True), follow()]
    out = episode_outcome(records, reference_length=10)
    assert (out.end_reason, out.collision, out.success, out.steps) == ("collision", True, False, 2)


def test_robot_contact_counts_as_collision():
    out = episode_outcome([follow(), follow(robot_contact=True)], reference_length=5)
    assert out.end_reason == "collision" and out.robot_contact


def test_lost_after_more_than_twenty_far_steps_since_following():
    records = [follow()] + [StepRecord(4.5, 0.0, False)] * 20 + [StepRecord(4.5, 0.0, False)]
    out = episode_outcome(records + [follow()], reference_length=30)
    assert out.end_reason == "lost" and out.lost and out.steps == 22 and out.following_steps == 1


def test_far_steps_between_are_forgiven_by_following():
    far = [StepRecord(4.5, 0.0, False)] * 15
    records = [follow()] + far + [follow()] + far + [follow(2.0, stopped=True)]
    out = episode_outcome(records, reference_length=30)
    assert out.end_reason == "target_stopped" and out.success


def test_not_far_not_following_does_not_count_towards_lost():
    records = [StepRecord(3.5, 0.0, False)] * 40 + [follow(2.0, stopped=True)]
    assert episode_outcome(records, reference_length=30).end_reason == "target_stopped"


@pytest.mark.parametrize("distance, success", [(0.99, False), (1.0, True), (3.0, True)])
def test_target_stopped_success_window(distance, success):
    out = episode_outcome([follow(), follow(distance, stopped=True)], reference_length=3)
    assert out.end_reason == "target_stopped" and out.success is success


def test_target_stopped_without_following_fails():
    out = episode_outcome([follow(), StepRecord(2.0, 0.0, True)], reference_length=3)
    assert out.end_reason == "target_stopped" and not out.success


def test_cap_success_is_following_at_the_cap():
    assert episode_outcome([follow()] * 5, reference_length=5, max_steps=5).success
    out = episode_outcome([follow()] * 4 + [StepRecord(3.5, SEEN, False)], reference_length=5, max_steps=5)
    assert out.end_reason == "max_steps" and not out.success and out.following_steps == 4


def test_records_after_an_ending_are_ignored():
    out = episode_outcome([follow(0.3)] + [follow()] * 10, reference_length=5)
    assert out.steps == 1


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="reference_length"):
        episode_outcome([follow()], reference_length=0)
    with pytest.raises(ValueError, match="at least one step"):
        episode_outcome([], reference_length=3)
    with pytest.raises(ValueError, match="finite"):
        episode_outcome([StepRecord(float("nan"), SEEN, False)], reference_length=3)


def test_summarize_pools_tracking_rate_and_gives_intervals():
    outcomes = [EpisodeOutcome(True, False, False, 100, 90, "target_stopped"),
                EpisodeOutcome(False, True, False, 10, 5, "collision", scene_contact_steps=2),
                EpisodeOutcome(False, False, True, 50, 20, "lost")]
    summary = summarize(outcomes, [100, 100, 40])
    assert summary["SR"] == pytest.approx(100 / 3)
    assert summary["CR"] == pytest.approx(100 / 3)
    assert summary["TR"] == pytest.approx(100 * 115 / 250)  # max(steps, reference) per episode
    assert summary["scene_contact_rate"] == pytest.approx(100 / 3)
    for key in ("SR", "TR", "CR"):
        low, high = summary[f"{key}_ci"]
        assert low <= summary[key] <= high
    with pytest.raises(ValueError, match="reference lengths"):
        summarize(outcomes, [1, 2])


def test_summarize_is_seeded():
    outcomes = [EpisodeOutcome(bool(i % 2), False, False, 10, i, "max_steps") for i in range(10)]
    assert summarize(outcomes, [10] * 10, seed=3) == summarize(outcomes, [10] * 10, seed=3)
    assert np.isclose(summarize(outcomes, [10] * 10)["SR"], 50.0)
