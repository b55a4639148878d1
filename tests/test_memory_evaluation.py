"""The identity-metrics helper, on hand-built outputs (exact values) and on synthetic AT/DT-like episodes."""

from __future__ import annotations

import numpy as np
import pytest

from comatrack.contract import Detection, MemoryOutput, TargetBelief
from comatrack.memory import KalmanMemory, NoneMemory
from comatrack.memory.evaluation import (SLIP_KINDS, Episode, EpisodeRecorder, evaluate, evaluate_memory,
                                         label_detections, replay_memory, slips, summarize)
from comatrack.memory.synthetic import Noise, tracking_episode


def det(gt: int, xy: tuple[float, float], k: int) -> Detection:
    return Detection(view="front", box=np.array([k, gt, k + 1.0, gt + 1.0]), score=0.9,
                     floor_xy=np.array(xy, dtype=float), floor_cov=np.eye(2) * 0.01, extra={"gt_id": gt})


def belief(d: Detection | None, xy: tuple[float, float], track: int) -> MemoryOutput:
    b = TargetBelief(position=np.array(xy, dtype=float), velocity=np.zeros(2), covariance=np.eye(4),
                     visible=d is not None, steps_since_seen=0 if d is not None else 1, identity_confidence=0.5,
                     track_id=track, box=None if d is None else d.box, view=None if d is None else d.view)
    return MemoryOutput(target=b, opponent=None)


def hand_episode() -> tuple[Episode, list[MemoryOutput]]:
    """10 steps: target (id 0) at (3, 0), other (id 1) at (3, 2). The belief follows the target for 5 steps,
    coasts 2 (target hidden), then follows the other person for 3; step 9 has no belief at all."""
    detections, outputs = [], []
    for k in range(10):
        target = det(0, (3.0, 0.0), k)
        other = det(1, (3.0, 2.0), k)
        dets = [other] if k in (5, 6) else [target, other]
        detections.append(dets)
        if k < 5:
            outputs.append(belief(target, (3.1, 0.0), 7))
        elif k < 7:
            outputs.append(belief(None, (3.0, 0.2), 7))
        elif k < 9:
            outputs.append(belief(other, (3.0, 2.0), 8))
        else:
            outputs.append(MemoryOutput(target=None, opponent=None))
    truth = np.tile([3.0, 0.0], (10, 1))
    episode = Episode(detections, [np.zeros(len(d)) for d in detections], np.zeros((10, 3)), 0, truth)
    return episode, outputs


def test_metrics_on_hand_built_outputs() -> None:
    episode, outputs = hand_episode()
    m = evaluate(episode, outputs)
    assert m.selected == (0, 0, 0, 0, 0, 0, 0, 1, 1, None)
    assert m.correct_fraction == pytest.approx(0.7)
    assert m.correct_fraction_visible == pytest.approx(5 / 8)   # steps 0-4, 7-9 show the target
    assert m.id_switches == 1
    assert m.lock_fraction == pytest.approx(0.9)
    expected = np.mean([0.1] * 5 + [0.2] * 2 + [2.0] * 2)
    assert m.position_error == pytest.approx(expected)


def test_slips_say_how_the_lock_left_the_target() -> None:
    episode, outputs = hand_episode()
    found = slips(episode, outputs, evaluate(episode, outputs))
    assert [(s.step, s.kind, s.taken, s.steps_unseen) for s in found] == [(7, SLIP_KINDS[0], 1, 1)]
    assert found[0].belief_error == pytest.approx(0.2)
    # the same track takes the other person: while the target is hidden (step 5), or detected (step 7)
    other = [d for d in episode.detections[5] if d.extra["gt_id"] == 1][0]
    hidden = outputs[:5] + [belief(other, (3.0, 2.0), 7)] + outputs[6:]
    assert [(s.step, s.kind) for s in slips(episode, hidden, evaluate(episode, hidden))] == [(5, SLIP_KINDS[1])]
    seen = outputs[:7] + [belief(episode.detections[7][1], (3.0, 2.0), 7)] + outputs[8:]
    assert [(s.step, s.kind) for s in slips(episode, seen, evaluate(episode, seen))] == [(7, SLIP_KINDS[2])]
    # a belief that stays on the target slips nowhere
    kept = [belief(d[0], (3.0, 0.0), 7) if d[0].extra["gt_id"] == 0 else belief(None, (3.0, 0.0), 7)
            for d in episode.detections]
    assert slips(episode, kept, evaluate(episode, kept)) == []


def test_clear_mot_continuity_keeps_identity_at_a_shared_spot() -> None:
    """Two people at one spot: a belief built from the other's detection is not a switch while the previous
    identity is still within ``keep_radius``; it is once that person is farther away."""
    a0, b0 = det(0, (3.0, 0.0), 0), det(1, (3.0, 1.0), 0)
    a1, b1 = det(0, (3.0, 0.0), 1), det(1, (3.0, 0.1), 1)
    a2, b2 = det(0, (3.0, 0.0), 2), det(1, (3.0, 1.0), 2)
    detections = [[a0, b0], [a1, b1], [a2, b2]]
    outputs = [belief(a0, (3.0, 0.0), 1), belief(b1, (3.0, 0.1), 1), belief(b2, (3.0, 1.0), 1)]
    episode = Episode(detections, [np.zeros(2)] * 3, np.zeros((3, 3)), 0)
    m = evaluate(episode, outputs)
    assert m.selected == (0, 0, 1) and m.id_switches == 1
    assert evaluate(episode, outputs, keep_radius=0.05).selected == (0, 1, 1)
    # no target_xy: the error is measured against the target's detection
    assert m.position_error == pytest.approx(np.mean([0.0, 0.1, 1.0]))


def test_evaluate_rejects_mismatched_lengths_and_summary_ignores_nan() -> None:
    episode, outputs = hand_episode()
    with pytest.raises(ValueError, match="steps"):
        evaluate(episode, outputs[:-1])
    m = evaluate(episode, outputs)
    nan = evaluate(Episode([[]], [np.zeros(0)], np.zeros((1, 3)), 0), [MemoryOutput(None, None)])
    assert np.isnan(nan.position_error) and np.isnan(nan.correct_fraction_visible)
    s = summarize([m, nan])
    assert s.episodes == 2 and s.position_error == pytest.approx(m.position_error)
    assert s.id_switches == pytest.approx(0.5)
    assert "switches/ep" in s.row("kalman")


@pytest.mark.parametrize("distinct, floor", [(False, 0.85), (True, 0.98)])
def test_kalman_beats_none_on_synthetic_episodes(distinct: bool, floor: float) -> None:
    """AT-like (clones, tied grounding) and DT-like (distinct looks, noisy grounding) episodes: the kalman
    memory keeps the target on at least ``floor`` of the steps, more than the baseline, and switches far
    less. (AT here is harsh: clones hide the target for seconds at a time; measured 89 % on these 8.)"""
    rng = np.random.default_rng(0)
    noise = Noise(grounding_std=0.1 if distinct else 0.0)
    episodes = [tracking_episode(rng, clones=int(rng.integers(1, 7)), steps=150, distinct=distinct, noise=noise)
                for _ in range(8)]
    kalman, per = evaluate_memory(KalmanMemory(), episodes)
    none, _ = evaluate_memory(NoneMemory(), episodes)
    outputs, replayed = replay_memory(KalmanMemory(), iter(episodes))  # one pass over any iterable
    assert replayed == per and [len(o) for o in outputs] == [m.steps for m in per]
    assert kalman.correct_fraction >= floor and kalman.correct_fraction > none.correct_fraction
    assert kalman.id_switches <= 0.5 and none.id_switches > 4 * max(kalman.id_switches, 0.25)
    assert kalman.position_error < 0.5 < none.position_error
    assert all(m.steps == 150 for m in per)


def test_label_detections_and_recorder() -> None:
    rng = np.random.default_rng(4)
    a = Detection(view="front", box=np.zeros(4), score=0.9, floor_xy=np.array([3.05, 0.0]), extra={"seg_id": 1001})
    b = Detection(view="left", box=np.ones(4), score=0.9, floor_xy=np.array([0.1, 2.9]), extra={"seg_id": 1002})
    c = Detection(view="front", box=np.full(4, 2.0), score=0.4, floor_xy=np.array([6.0, 6.0]))
    truth = {1001: np.array([3.0, 0.0]), 1002: np.array([0.0, 3.0])}
    by_pos = label_detections([b, c, a], truth)
    assert [d.extra["gt_id"] for d in by_pos] == [1002, None, 1001]
    by_key = label_detections([a, b], key="seg_id")
    assert [d.extra["gt_id"] for d in by_key] == [1001, 1002] and "gt_id" not in a.extra
    recorder = EpisodeRecorder(target_id=1001)
    for t in range(12):
        shift = np.array([0.1 * t, 0.0])
        dets = [Detection(view="front", box=np.array([t, 0, t + 1, 1.0]), score=0.9,
                          floor_xy=truth[1001] + shift + rng.normal(0, 0.02, 2), floor_cov=np.eye(2) * 4e-4),
                Detection(view="left", box=np.array([t, 5, t + 1, 6.0]), score=0.9,
                          floor_xy=truth[1002] + rng.normal(0, 0.02, 2), floor_cov=np.eye(2) * 4e-4)]
        recorder.add(dets, np.array([0.9, 0.1]), np.zeros(3), truth[1001] + shift,
                     people_xy={1001: truth[1001] + shift, 1002: truth[1002]})
    episode = recorder.episode()
    assert len(episode) == 12 and episode.odometry.shape == (12, 3)
    summary, _ = evaluate_memory(KalmanMemory(), [episode])
    assert summary.correct_fraction == 1.0 and summary.position_error < 0.05
