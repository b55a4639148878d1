"""Failure modes of identity under look-alike clones (the AT suite), each on a synthetic stream with known
ground truth: a thrown floor point taken by a long-coasting track, a coasting target taken by a clone that
appears at the edge of its broad gate, re-acquisition onto someone tracked all along, a lock held on a stale
track after the target came back as a new one, an assignment forced to pair every track, one outlier dragging
a track, a held pair of clones freezing the target, a held track losing its place in the matching cascade,
and a slow clone standing in for a fast target. Where the fix has a switch, the test also runs the memory
with it turned off, so it shows the failure it guards against."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from comatrack.contract import Detection
from comatrack.memory import KalmanMemory, KalmanMemoryConfig
from comatrack.memory.association import INFEASIBLE, assign
from comatrack.memory.evaluation import (Episode, evaluate, load_episodes, relabel, run_memory, save_episodes)
from comatrack.memory.synthetic import Noise, Walker, appearance, line, render, static_robot
from comatrack.memory.track import MotionModel, Track
from comatrack.memory.tracker import Measurements, MultiObjectTracker

SEEDS = (0, 1, 2, 3, 4)
QUIET = Noise(position_std=0.05)


def throw(episode: Episode, step: int, gt_id: int, offset: tuple[float, float]) -> Episode:
    """The episode with ``gt_id``'s floor point at ``step`` moved by ``offset`` (m, robot frame)."""
    dets = [list(d) for d in episode.detections]
    dets[step] = [replace(d, floor_xy=d.floor_xy + np.asarray(offset)) if d.extra["gt_id"] == gt_id else d
                  for d in dets[step]]
    return replace(episode, detections=dets)


def lock_matched_ids(episode: Episode, outputs) -> list[object]:
    """Per step, the gt id of the detection the target belief was matched to (None while coasting)."""
    out = []
    for o, dets in zip(outputs, episode.detections):
        b = o.target
        hit = None
        if b is not None and b.visible:
            hit = next((d.extra["gt_id"] for d in dets if d.view == b.view and np.array_equal(d.box, b.box)), None)
        out.append(hit)
    return out


# -- a thrown floor point near a long-coasting track ------------------------------------------------------
def thrown_point_episode(seed: int) -> Episode:
    """The target (first in view) walks behind a wall at step 10 and stays there; a clone stands 1 m from
    where the target. At step 25 the clone's floor point is thrown 0.3 m toward the
    target's coasting prediction (occlusion, image edge): outside the clone's tight gate, inside the
    target's broad one."""
    rng = np.random.default_rng(seed)
    steps = 40
    look = appearance(rng)
    target = Walker(0, line((3.0, 0.3), (0.0, -0.3), steps), look)
    target.visible = np.arange(steps) < 10
    clone = Walker(1, line((3.0, -0.8), (0.0, 0.0), steps), look)
    episode = render([target, clone], static_robot(steps), rng, target_id=0, noise=QUIET)
    return throw(episode, 25, 1, (0.0, 0.3))


@pytest.mark.parametrize("seed", SEEDS)
def test_thrown_point_of_a_live_track_is_not_taken_by_the_coasting_target(seed: int) -> None:
    episode = thrown_point_episode(seed)
    outputs = run_memory(KalmanMemory(), episode, selection="first_in_view")
    assert all(i is None for i in lock_matched_ids(episode, outputs)[10:]), "the coasting lock took the clone"
    assert evaluate(episode, outputs).correct_fraction == 1.0


def test_thrown_point_is_taken_without_cascade_and_rescue() -> None:
    """The fix matters: without the cascade and the rescue the coasting target's broad gate takes the
    clone's thrown point on most seeds."""
    off = KalmanMemory(cascade=False, rescue_distance=0.0, birth_density=0.0)
    taken = 0
    for seed in SEEDS:
        episode = thrown_point_episode(seed)
        taken += 1 in lock_matched_ids(episode, run_memory(off, episode, selection="first_in_view"))[10:]
    assert taken >= 3


# -- the clone in front steps back into view as the target goes behind it ---------------------------------
def occluder_episode(seed: int, clone_tracked: bool = True) -> Episode:
    """A clone walks 0.6 m in front of the target (first in view), 4 degrees off its line of sight. It is
    missed for two steps (19-20); at step 21 the target goes behind it for 14 steps while the clone is seen
    again: its detection lies within the rescue's bearing and range error of the target's track, and on
    the clone's own (briefly coasting) prediction. With ``clone_tracked=False`` the clone is first seen
    at 21."""
    rng = np.random.default_rng(seed)
    steps = 50
    look = appearance(rng)
    target = Walker(0, line((2.6, 0.0), (0.0, -0.1), steps), look)
    target.visible = (np.arange(steps) < 21) | (np.arange(steps) >= 35)
    clone = Walker(1, line((2.0, 0.15), (0.0, -0.1), steps), look)
    clone.visible = (np.arange(steps) >= 21) | ((np.arange(steps) < 19) & clone_tracked)
    return render([target, clone], static_robot(steps), rng, target_id=0, noise=QUIET)


@pytest.mark.parametrize("seed", SEEDS)
def test_target_track_does_not_rescue_the_detection_of_the_clone_hiding_it(seed: int) -> None:
    episode = occluder_episode(seed)
    outputs = run_memory(KalmanMemory(), episode, selection="first_in_view")
    assert 1 not in lock_matched_ids(episode, outputs), "the target's track rescued the occluding clone"
    assert evaluate(episode, outputs).correct_fraction == 1.0


def test_the_same_detection_is_rescued_when_no_track_claims_it() -> None:
    """The contrast: a clone nobody tracked yet looks to the memory like the target's floor point thrown
    in range, and the rescue takes it; only the clone's own track tells the two apart."""
    taken = 0
    for seed in SEEDS:
        episode = occluder_episode(seed, clone_tracked=False)
        taken += 1 in lock_matched_ids(episode, run_memory(KalmanMemory(), episode, selection="first_in_view"))
    assert taken >= 3


# -- a clone at the edge of a coasting target's gate --------------------------------------------------------
def edge_clone_episode(seed: int) -> Episode:
    """The target walks behind a wall for 1.8 s; 1.5 s in, an identical person steps out about 1.9 m from
    the target's predicted position (inside the 99 % chi-square gate of the broad coasting prediction). The
    target comes out where it was predicted 0.3 s later."""
    rng = np.random.default_rng(seed)
    steps = 60
    look = appearance(rng)
    target = Walker(0, line((4.0, 1.0), (0.0, -0.6), steps), look)
    target.visible = np.ones(steps, dtype=bool)
    target.visible[15:33] = False                                   # predicted near (4, -0.8) at step 30
    clone = Walker(1, line((3.0, -2.4), (0.0, 0.0), steps), look)
    clone.visible = np.arange(steps) >= 30
    return render([target, clone], static_robot(steps), rng, target_id=0, noise=QUIET)


@pytest.mark.parametrize("seed", SEEDS)
def test_coasting_target_is_not_reacquired_on_a_clone_at_its_gate_edge(seed: int) -> None:
    episode = edge_clone_episode(seed)
    outputs = run_memory(KalmanMemory(), episode, selection="first_in_view")
    metrics = evaluate(episode, outputs)
    assert metrics.correct_fraction == 1.0 and metrics.id_switches == 0
    assert 1 not in lock_matched_ids(episode, outputs)
    assert outputs[45].target.visible
    # with the chi-square gate alone, the broad prediction takes the clone
    off = KalmanMemory(birth_density=0.0)
    assert evaluate(episode, run_memory(off, episode, selection="first_in_view")).correct_fraction < 0.9


# -- re-acquisition after the locked track is deleted -------------------------------------------------------
@pytest.mark.parametrize("seed", SEEDS)
def test_lost_lock_is_reacquired_on_a_newcomer_not_on_someone_tracked_all_along(seed: int) -> None:
    """The target is hidden long enough for its track to be deleted. A clone was tracked the whole time near
    where the target vanished; the target comes back farther away. Someone seen while the target was still
    seen cannot be the target, so the lock goes to the newcomer even though the clone is nearer."""
    rng = np.random.default_rng(seed)
    steps = 60
    look = appearance(rng)
    target = Walker(0, line((3.0, 0.2), (0.0, 0.0), steps), look)
    target.visible = (np.arange(steps) < 5) | (np.arange(steps) >= 20)
    target.path[20:] += np.array([0.0, -1.5])   # comes back 1.5 m to the right
    clone = Walker(1, line((3.6, 0.8), (0.0, 0.0), steps), look)
    episode = render([target, clone], static_robot(steps), rng, target_id=0, noise=QUIET)
    memory = KalmanMemory(target_max_age=10)
    outputs = run_memory(memory, episode, selection="first_in_view")
    assert lock_matched_ids(episode, outputs)[0] == 0
    assert all(i == 0 for i in lock_matched_ids(episode, outputs)[30:])


# -- a target that comes back off its coasting prediction --------------------------------------------------
def turned_while_hidden_episode(seed: int, steps: int = 50, comeback: tuple[float, float] = (1.8, -0.5)) -> Episode:
    """The target (first in view) walks left at 0.5 m/s and is hidden from step 10 to 24; meanwhile it turned,
    and it comes back at step 25 ``comeback`` (m) from where it was last seen, about 2 m off its coasting
    prediction, and stands there. A clone stands 0.8 m from the last-seen point, seen all along."""
    rng = np.random.default_rng(seed)
    look = appearance(rng)
    path = line((3.0, 0.0), (0.0, 0.5), steps)
    path[10:] = path[9]
    path[25:] = path[9] + np.asarray(comeback)
    target = Walker(0, path, look)
    target.visible = (np.arange(steps) < 10) | (np.arange(steps) >= 25)
    clone = Walker(1, line((3.5, -0.2), (0.0, 0.0), steps), look)
    return render([target, clone], static_robot(steps), rng, target_id=0, noise=QUIET)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_target_back_off_its_prediction_takes_the_lock_before_the_stale_track_is_deleted(seed: int) -> None:
    """The target's return starts a new track (too far from the coasting prediction to match it). Once the lock
    has been unseen ``release_unseen`` steps, it moves to that newcomer, not to the nearer clone seen all along;
    with the release off, the lock stays on the stale prediction."""
    episode = turned_while_hidden_episode(seed)
    on = run_memory(KalmanMemory(release_unseen=20), episode, selection="first_in_view")
    matched = lock_matched_ids(episode, on)
    assert matched[:10] == [0] * 10
    assert all(i == 0 for i in matched[30:])
    assert np.linalg.norm(on[-1].target.position - episode.target_xy[-1]) < 0.3
    off = run_memory(KalmanMemory(release_unseen=0), episode, selection="first_in_view")
    assert all(o.target is not None and not o.target.visible for o in off[30:])
    assert np.linalg.norm(off[-1].target.position - episode.target_xy[-1]) > 1.5


@pytest.mark.parametrize("seed", SEEDS[:2])
def test_a_newcomer_beyond_walking_reach_does_not_take_the_lock(seed: int) -> None:
    """Someone who appears 6 m from where the target was last seen, 1.5 s after it vanished, cannot be it
    (walking reach 2.25 m at ``reid_speed`` 1.5 m/s, plus ``release_margin``): the lock keeps coasting; with
    an unbounded walking speed it would move."""
    episode = turned_while_hidden_episode(seed, steps=60, comeback=(5.0, -3.3))
    outputs = run_memory(KalmanMemory(release_unseen=20), episode, selection="first_in_view")
    assert all(o.target is not None and not o.target.visible for o in outputs[12:])
    fast = run_memory(KalmanMemory(release_unseen=20, reid_speed=100.0), episode, selection="first_in_view")
    assert fast[-1].target.visible


def test_a_track_matched_after_a_long_coast_counts_as_resumed() -> None:
    """``resumed_step`` moves to a match after more than ``resume_gap`` unseen steps, not after a short gap."""
    cfg = KalmanMemoryConfig(resume_gap=3)
    det = Detection(view="front", box=np.array([0.0, 0.0, 1.0, 1.0]), score=0.9, label="person",
                    floor_xy=np.array([2.0, 0.0]))
    track = Track(0, "person", np.array([2.0, 0.0]), np.eye(2) * 0.01, MotionModel.from_config(cfg), cfg, det, 0.0, 0)
    for step in (1, 2, 3):  # two unseen steps, then a match
        track.predict()
        if step == 3:
            track.update(np.array([2.0, 0.0]), np.eye(2) * 0.01, det, 0.0, step, 0.0, None)
    assert track.resumed_step == 0
    for step in range(4, 9):  # four unseen steps, then a match
        track.predict()
        if step == 8:
            track.update(np.array([2.0, 0.0]), np.eye(2) * 0.01, det, 0.0, step, 0.0, None)
    assert track.resumed_step == 8


# -- a held pair of clones next to the target ---------------------------------------------------------------
def held_pair_episode(seed: int, steps: int = 30) -> Episode:
    """The target stands at (2.4, 0). Two clones walk into one spot 0.72 m from it, (3.0, 0.4), at step 10,
    one hiding the other there (their tracks are held as ambiguous), and both are hidden from step 14."""
    rng = np.random.default_rng(seed)
    look = appearance(rng)
    target = Walker(0, line((2.4, 0.0), (0.0, 0.0), steps), look)
    a = Walker(1, line((3.0, 1.4), (0.0, -1.0), steps), look)
    b = Walker(2, line((4.0, 0.4), (-1.0, 0.0), steps), look)
    a.path[10:], b.path[10:] = a.path[10], b.path[10]
    b.visible = np.arange(steps) < 10
    a.visible = np.arange(steps) < 14
    return render([target, a, b], static_robot(steps), rng, target_id=0, noise=QUIET)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_held_pair_of_clones_does_not_freeze_the_target_next_to_them(seed: int) -> None:
    """Once the clones are hidden, their held tracks coast with broadening predictions; they may keep
    contesting each other, but not the target's detection, which the target's track keeps matching (before
    the fix the target coasted for the rest of the hold on 9 of 10 seeds)."""
    episode = held_pair_episode(seed)
    outputs = run_memory(KalmanMemory(), episode, selection="first_in_view")
    assert lock_matched_ids(episode, outputs) == [0] * len(episode)


def _points(points: list[tuple[float, float]]) -> Measurements:
    """Look-alike detections (no appearance) at odometry-frame floor points, as the tracker takes them."""
    z = np.asarray(points, dtype=float).reshape(-1, 2)
    n = len(z)
    dets = [Detection(view="front", box=np.array([0.0, 0.0, 1.0, 1.0]), score=1.0, label="person", floor_xy=p)
            for p in z]
    return Measurements(z, np.tile(np.eye(2) * 0.15 ** 2, (n, 1, 1)), None, np.zeros(n, dtype=bool), np.zeros(n),
                        z.copy(), dets)


def test_a_track_held_at_a_crossing_keeps_the_cascade_priority_of_one_seen_a_step_ago() -> None:
    """Clone a stands at (2, 0); clone b walks toward it and a's track has been held (detected but
    contested) for three steps, so its steps unseen have grown to four. The next detection lies nearer
    a's prediction than b's. By steps unseen alone b (seen a step ago) would be matched first and commit
    it (AT val episode 15: the target's detection went to a neighbour's track this way); held, a contests
    it, and the two stay held instead."""
    tracker = MultiObjectTracker(KalmanMemoryConfig(), "person")
    for step in range(5):
        tracker.step(_points([(2.0, 0.0), (2.0, 0.9)]), step)
    a, b = tracker.tracks
    for step, y in zip(range(5, 8), (0.78, 0.67, 0.55)):
        a.ambiguous_steps = step - 4  # as the tracker leaves a track it holds
        tracker.step(_points([(2.0, y)]), step)
    a.ambiguous_steps = 3
    tracker.step(_points([(2.0, 0.15)]), 8)
    assert b.time_since_update == 1 and a.ambiguous_steps and b.ambiguous_steps


# -- assignment: a track may stay unmatched ------------------------------------------------------------------
def test_assign_with_limit_leaves_a_row_unmatched_instead_of_forcing_a_poor_pair() -> None:
    """Track 0 fits detection 0 well and detection 1 poorly; track 1 fits detection 0 fairly and nothing
    else. Forced to place both rows, the solver hands detection 0 to track 1 and the poor one to track 0."""
    cost = np.array([[-5.0, -0.5],
                     [-4.0, INFEASIBLE]])
    assert sorted(assign(cost)) == [(0, 1), (1, 0)]
    limit = np.full(cost.shape, 0.3)
    assert assign(cost, limit) == [(0, 0)]
    # a pair above its limit is never taken, even alone
    assert assign(np.array([[0.5]]), np.array([[0.3]])) == []


# -- one outlier does not drag the track ---------------------------------------------------------------------
def test_one_surprising_floor_point_is_down_weighted() -> None:
    rng = np.random.default_rng(0)
    steps = 30
    person = Walker(0, line((3.0, 0.0), (0.0, 0.0), steps), appearance(rng))
    episode = throw(render([person], static_robot(steps), rng, target_id=0, noise=QUIET), 20, 0, (0.0, 0.3))

    def error_after(memory: KalmanMemory) -> float:
        out = run_memory(memory, episode, selection="first_in_view")
        assert out[20].target.visible
        return float(np.linalg.norm(out[20].target.position - episode.target_xy[20]))

    robust, plain = error_after(KalmanMemory()), error_after(KalmanMemory(robust_d2=1e9))
    assert robust < 0.7 * plain


# -- a slow clone where a fast target was predicted ------------------------------------------------------
def slow_clone_in_the_gap(seed: int, clone_speed: float = 0.6) -> Episode:
    """The target walks right (-y) at 1.3 m/s and is hidden from step 20 to 34; at step 27 a clone nobody
    has seen steps out where the coasting prediction expects the target, walking the same way at
    ``clone_speed``; the target comes back at step 35, 0.8 m beyond the clone."""
    rng = np.random.default_rng(seed)
    steps = 70
    look = appearance(rng)
    target = Walker(0, line((4.0, 2.0), (0.0, -1.3), steps), look)
    target.visible = (np.arange(steps) < 20) | (np.arange(steps) >= 35)
    start_y = -1.3 + clone_speed * 2.7  # at the target's predicted spot at step 27
    clone = Walker(1, line((4.0, start_y), (0.0, -clone_speed), steps), look)
    clone.visible = np.arange(steps) >= 27
    return render([target, clone], static_robot(steps), rng, target_id=0, noise=QUIET)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_clone_walking_at_another_speed_loses_the_lock_to_the_target_back_on_a_new_track(seed: int) -> None:
    """Motion alone cannot refuse the clone (it stands where the target was predicted), but it walks at
    0.6 m/s where the target walked at 1.3: once the locked track has been followed for ``gait_window``
    steps, the gait check moves the lock to the newcomer that walks like the target. Off, the lock stays on
    the clone to the end."""
    episode = slow_clone_in_the_gap(seed)
    on = evaluate(episode, run_memory(KalmanMemory(), episode, selection="first_in_view")).selected
    assert set(on[:27]) == {0} and 1 in on[27:35]  # the clone does take the lock first
    assert set(on[45:]) == {0}
    off = evaluate(episode, run_memory(KalmanMemory(gait_window=0), episode, selection="first_in_view")).selected
    assert set(off[45:]) == {1}


@pytest.mark.parametrize("seed", SEEDS)
def test_a_clone_walking_at_the_target_speed_is_not_told_apart(seed: int) -> None:
    """The check's limit: a clone at the target's own speed looks like the target in every respect the
    memory sees, so the lock stays with whoever the motion gave it (as without the check)."""
    episode = slow_clone_in_the_gap(seed, clone_speed=1.2)
    on = evaluate(episode, run_memory(KalmanMemory(), episode, selection="first_in_view")).selected
    off = evaluate(episode, run_memory(KalmanMemory(gait_window=0), episode, selection="first_in_view")).selected
    assert on == off


def test_track_speed_is_the_displacement_over_the_time_between_matches() -> None:
    cfg = KalmanMemoryConfig()
    path = line((0.0, 0.0), (0.6, 0.8), 12)  # 1 m/s
    dets = [Detection(view="front", box=np.zeros(4), score=1.0, floor_xy=xy) for xy in path]
    track = Track(0, "person", path[0], np.eye(2) * 0.01, MotionModel.from_config(cfg), cfg, dets[0], 0.0, 0)
    for step in range(1, 12):
        track.predict()
        if step != 6:  # one missed step: the time between still counts it
            track.update(path[step], np.eye(2) * 0.01, dets[step], 0.0, step, 0.0, None)
    assert track.speed(0, 11) == pytest.approx(1.0)
    assert track.speed(5, 5) == pytest.approx(1.0) and track.first_match(6)[0] == 7
    assert track.speed(5, 7) is None  # spans 6 steps


# -- recordings --------------------------------------------------------------------------------------------
def test_episodes_round_trip_through_npz_and_relabel(tmp_path) -> None:
    episode = edge_clone_episode(0)
    people = [{0: np.asarray(x, dtype=float), 1: np.array([9.0, 9.0])} for x in episode.target_xy]
    episode = replace(episode, people_xy=people)
    path = str(tmp_path / "episodes.npz")
    save_episodes(path, [episode, episode])
    loaded = load_episodes(path)
    assert len(loaded) == 2
    back = loaded[0]
    assert back.target_id == 0 and len(back) == len(episode)
    np.testing.assert_array_equal(back.odometry, episode.odometry)
    for a, b in zip(back.detections, episode.detections):
        assert [d.extra["gt_id"] for d in a] == [d.extra["gt_id"] for d in b]
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x.floor_xy, y.floor_xy)
            np.testing.assert_array_equal(x.embedding, y.embedding)
            np.testing.assert_array_equal(x.box, y.box)
    same = [o.target.position for o in run_memory(KalmanMemory(), back, selection="first_in_view")]
    ref = [o.target.position for o in run_memory(KalmanMemory(), episode, selection="first_in_view")]
    np.testing.assert_array_equal(np.array(same), np.array(ref))
    # an episode without true target positions comes back without them (its metrics read them elsewhere)
    unknown = replace(episode, target_xy=None)
    save_episodes(path, [unknown])
    assert load_episodes(path)[0].target_xy is None
    # relabelling by position: the target's detections stay 0, nothing is within 0.6 m of the far person
    labels = {d.extra["gt_id"] for dets in relabel(back, 0.6).detections for d in dets}
    assert labels <= {0, None} and 0 in labels


@pytest.mark.parametrize("field,value", [("birth_density", -0.1), ("rescue_distance", -0.5), ("robust_d2", 0.0),
                                         ("cascade", 1), ("rescue_max_unseen", 0), ("resume_gap", -1),
                                         ("release_unseen", 1.5), ("release_margin", -0.1),
                                         ("grounded_release_unseen", -1), ("rescue_appearance_gate", -0.1),
                                         ("gait_window", -1), ("gait_trail", 10), ("gait_margin", 0.0),
                                         ("gait_probation", 1.5), ("gait_candidate_span", 0),
                                         ("gait_decay", 0.0), ("gait_moving", -0.1)])
def test_invalid_new_parameters_raise(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        KalmanMemoryConfig(**{field: value})
