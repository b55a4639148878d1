"""Behaviour of the ``kalman`` and ``none`` memories on synthetic detection streams with known ground truth."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from comatrack.contract import Detection, MemoryOutput, TargetMemory
from comatrack.memory import KalmanMemory, KalmanMemoryConfig, NoneMemory, NoneMemoryConfig
from comatrack.memory.evaluation import Episode, evaluate, run_memory
from comatrack.memory.kalman import fuse_views
from comatrack.memory.synthetic import Noise, Walker, appearance, line, render, static_robot
from comatrack.registry import build, names

SEEDS = (0, 1, 2, 3, 4)


def target_ids(outputs: list[MemoryOutput]) -> list[int | None]:
    return [None if o.target is None else o.target.track_id for o in outputs]


# -- registry and protocol --------------------------------------------------------------------------------
def test_registered_and_protocol() -> None:
    assert {"kalman", "none"} <= set(names("memory"))
    for name in ("kalman", "none"):
        memory = build("memory", name)
        assert isinstance(memory, TargetMemory)
        memory.reset()
    assert isinstance(build("memory", "kalman", window=3), KalmanMemory)
    with pytest.raises(KeyError, match="kalman"):
        build("memory", "no-such-memory")


# -- occlusion --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("clones", [True, False])
def test_target_hidden_two_seconds_keeps_identity(seed: int, clones: bool) -> None:
    """The target walks behind a wall for 2 s (20 steps) while a second person stands 1.5 m from where it
    reappears; the memory coasts, reports growing uncertainty, and re-attaches the same track."""
    rng = np.random.default_rng(seed)
    steps = 70
    look = appearance(rng)
    target = Walker(0, line((4.0, 1.0), (0.0, -1.0), steps), look, grounding=0.9)  # hidden y = -1 .. -3
    target.visible = np.ones(steps, dtype=bool)
    target.visible[20:40] = False
    other = Walker(1, line((5.5, -3.0), (0.0, 0.0), steps), look if clones else appearance(rng),
                   grounding=0.9 if clones else 0.2)
    episode = render([target, other], static_robot(steps), rng, target_id=0, odom_origin=(3.0, -1.0, 0.7))
    memory = KalmanMemory()
    outputs = run_memory(memory, episode, selection="first_in_view" if clones else "grounding")
    ids = target_ids(outputs)
    assert ids[19] is not None and all(i == ids[19] for i in ids[19:]), "track identity changed"
    hidden = [o.target for o in outputs[20:40]]
    assert not any(b.visible for b in hidden)
    assert [b.steps_since_seen for b in hidden] == list(range(1, 21))
    var = [b.covariance[0, 0] + b.covariance[1, 1] for b in hidden]
    assert all(b > a for a, b in zip(var, var[1:])), "coasting covariance must grow"
    assert hidden[-1].identity_confidence < outputs[19].target.identity_confidence
    assert outputs[45].target.visible
    metrics = evaluate(episode, outputs)
    assert metrics.correct_fraction == 1.0 and metrics.id_switches == 0
    assert metrics.position_error < 0.35


# -- crossing clones --------------------------------------------------------------------------------------
def crossing(seed: int, occlude: bool) -> tuple[object, int]:
    """Two identical people cross in an X at (4, 0) at t = 2 s; the one nearer the front axis is the target;
    with ``occlude`` the farther one is hidden behind the nearer for the 5 steps around the crossing."""
    rng = np.random.default_rng(seed)
    steps = 50
    look = appearance(rng)
    a = Walker(0, line((3.0, 1.0), (0.5, -0.5), steps) + 0.0, look)  # crosses (4, 0) at t = 2 s
    b = Walker(1, line((5.6, 1.2), (-0.8, -0.6), steps), look)        # crosses (4, 0) at t = 2 s
    if occlude:
        b.visible = np.ones(steps, dtype=bool)
        b.visible[18:23] = False
    episode = render([a, b], static_robot(steps), rng, target_id=1, noise=Noise(position_std=0.08))
    return episode, 1


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("occlude", [False, True])
def test_identical_people_crossing_do_not_switch(seed: int, occlude: bool) -> None:
    episode, _ = crossing(seed, occlude)
    first = episode.detections[0]
    bearings = {d.extra["gt_id"]: abs(math.atan2(d.floor_xy[1], d.floor_xy[0])) for d in first}
    assert min(bearings, key=bearings.get) == episode.target_id  # the target is first in view
    memory = KalmanMemory()
    outputs = run_memory(memory, episode, selection="first_in_view")
    metrics = evaluate(episode, outputs)
    assert metrics.id_switches == 0 and metrics.correct_fraction == 1.0
    # the memory should notice the ambiguity around the crossing
    conf = [o.target.identity_confidence for o in outputs]
    assert min(conf[15:25]) < conf[12]
    # and the baseline, which has no memory, does switch: the test discriminates
    base = evaluate(episode, run_memory(NoneMemory(), episode))
    assert base.id_switches >= 1


# -- look-alike from the wrong side ---------------------------------------------------------------------
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("selection", ["first_in_view", "grounding"])
def test_lookalike_from_wrong_side_not_taken(seed: int, selection: str) -> None:
    """The target walks right (-y) behind a wall; 0.5 s later an identical person (same look, same grounder
    score) steps out on the side the target came from, walking the other way. The lock must not jump to it,
    and must pick the target up again when it comes out on the far side. Under a described instruction the
    lock trusts the grounder over motion once the target has been unseen ``grounded_release_unseen`` steps
    (someone who matches the description as well as the target then takes it: see
    ``test_described_target_back_on_a_new_track_takes_the_lock``), so that variant tests motion alone, with
    that release off."""
    rng = np.random.default_rng(seed)
    steps = 60
    look = appearance(rng)
    target = Walker(0, line((4.0, 1.0), (0.0, -1.0), steps), look, grounding=0.9)
    target.visible = np.ones(steps, dtype=bool)
    target.visible[25:45] = False                       # hidden from y = -1.5 to y = -3.5
    clone = Walker(1, line((4.2, -3.0), (0.0, 1.0), steps), look, grounding=0.9)  # at y = -0.5 at step 25
    clone.visible = np.zeros(steps, dtype=bool)
    clone.visible[30:] = True
    episode = render([target, clone], static_robot(steps), rng, target_id=0)
    memory = KalmanMemory() if selection == "first_in_view" else KalmanMemory(grounded_release_unseen=0)
    outputs = run_memory(memory, episode, selection=selection)
    metrics = evaluate(episode, outputs)
    assert metrics.id_switches == 0 and metrics.correct_fraction == 1.0
    ids = target_ids(outputs)
    assert len(set(ids)) == 1
    assert outputs[50].target.visible and outputs[50].target.position[1] < -3.5
    # the baseline takes the look-alike as soon as the target is hidden
    base = evaluate(episode, run_memory(NoneMemory(), episode))
    assert base.correct_fraction < 0.8


# -- missed frames --------------------------------------------------------------------------------------
def test_missed_frame_advances_filters() -> None:
    rng = np.random.default_rng(7)
    steps = 30
    target = Walker(0, line((3.0, 0.0), (1.0, 0.5), steps), appearance(rng))
    episode = render([target], static_robot(steps), rng, target_id=0, noise=Noise(position_std=0.03))
    memory = KalmanMemory()
    memory.reset()
    for t in range(20):
        out = memory.update(episode.detections[t], episode.grounding[t], episode.odometry[t])
    before = out.target
    empty = memory.update([], np.zeros(0), episode.odometry[20])
    after = empty.target
    assert after is not None and not after.visible and after.steps_since_seen == 1
    assert after.track_id == before.track_id
    step = after.position - before.position
    assert np.allclose(step, np.array([1.0, 0.5]) * 0.1, atol=0.03), step
    assert np.trace(after.covariance) > np.trace(before.covariance)
    assert empty.window[-1].position is not None and len(empty.window) == memory.config.window
    back = memory.update(episode.detections[21], episode.grounding[21], episode.odometry[21]).target
    assert back.visible and back.track_id == before.track_id
    assert NoneMemory().update([], np.zeros(0), episode.odometry[20]).target is None


# -- turning robot --------------------------------------------------------------------------------------
def turning_robot(steps: int, rate: float = 1.2) -> np.ndarray:
    """A robot driving a 1.5 m circle while yawing at ``rate`` rad/s (poses (steps, 3), world frame)."""
    t = np.arange(steps) * 0.1
    return np.column_stack([1.5 * np.sin(0.5 * t), 1.5 * (1 - np.cos(0.5 * t)), rate * t])


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_turning_robot_odometry_frame(seed: int) -> None:
    """Two identical people, one standing and one walking, seen from a robot that spins 1.2 rad/s: in the
    odometry frame the standing one has ~0 velocity, the belief is right in the current robot frame, and the
    identity holds. Ignoring the odometry (a fixed pose) breaks it, so the test measures the compensation."""
    rng = np.random.default_rng(seed)
    steps = 60
    look = appearance(rng)
    standing = Walker(0, line((3.0, 0.5), (0.0, 0.0), steps), look)
    walking = Walker(1, line((2.0, -3.0), (0.6, 0.6), steps), look)
    poses = turning_robot(steps)
    episode = render([standing, walking], poses, rng, target_id=0, odom_origin=(-2.0, 1.0, -1.0))
    outputs = run_memory(KalmanMemory(), episode, selection="first_in_view")
    metrics = evaluate(episode, outputs)
    assert metrics.correct_fraction == 1.0 and metrics.id_switches == 0
    assert metrics.position_error < 0.2
    late = outputs[30:]
    assert np.mean([np.linalg.norm(o.target.velocity) for o in late]) < 0.2
    # the window is re-expressed in the current robot frame: a standing target sits still in it
    window = np.array([b.position for b in outputs[-1].window])
    assert np.max(np.linalg.norm(window - episode.target_xy[-1], axis=1)) < 0.3
    frozen = type(episode)(episode.detections, episode.grounding, np.zeros_like(episode.odometry), 0,
                           episode.target_xy)
    blind = run_memory(KalmanMemory(), frozen, selection="first_in_view")
    assert evaluate(frozen, blind).position_error > 1.0


# -- described instructions: grounding lock and re-acquisition ---------------------------------------------
def test_grounding_lock_prefers_described_person() -> None:
    """DT: a distractor is nearer the front axis, the grounder prefers the target; ``auto`` locks the target."""
    rng = np.random.default_rng(3)
    steps = 40
    target = Walker(0, line((4.0, 2.0), (0.0, -0.3), steps), appearance(rng), grounding=0.8)
    distractor = Walker(1, line((4.0, 0.1), (0.0, 0.0), steps), appearance(rng), grounding=0.2)
    episode = render([target, distractor], static_robot(steps), rng, target_id=0,
                     noise=Noise(grounding_std=0.05))
    outputs = run_memory(KalmanMemory(), episode)
    assert evaluate(episode, outputs).correct_fraction == 1.0
    generic = run_memory(KalmanMemory(), episode, selection="first_in_view")
    assert evaluate(episode, generic).correct_fraction == 0.0  # the other rule locks the other person


def test_low_confidence_lock_is_reacquired() -> None:
    """Only a distractor is in view at first (a tie, so ``auto`` locks it first-in-view); the described
    target then walks in with clearly higher grounder scores: confidence falls and the lock moves to it."""
    rng = np.random.default_rng(5)
    steps = 80
    distractor = Walker(1, line((3.0, 0.0), (0.0, 0.0), steps), appearance(rng), grounding=0.3)
    target = Walker(0, line((5.0, 3.0), (0.0, -0.5), steps), appearance(rng), grounding=0.9)
    target.visible = np.arange(steps) >= 10
    episode = render([target, distractor], static_robot(steps), rng, target_id=0,
                     noise=Noise(grounding_std=0.05))
    outputs = run_memory(KalmanMemory(), episode)
    metrics = evaluate(episode, outputs)
    assert metrics.selected[5] == 1 and metrics.selected[-1] == 0
    assert metrics.id_switches == 1
    conf = [o.target.identity_confidence for o in outputs]
    switch = metrics.selected.index(0)
    assert 10 < switch < 30                                   # not at once: the lock is kept a while
    assert conf[switch - 1] < 0.5 < conf[9]                   # confidence fell before the switch
    assert all(s == 0 for s in metrics.selected[switch:])


def target_back_on_a_new_track(seed: int, steps: int = 60, newcomer_grounding: float = 0.9) -> Episode:
    """Described instruction: the target (grounding 0.9) walks left, is hidden from step 10 to 24 and comes
    back at step 25 1.9 m from where it was last seen, seen from another side (a new appearance, so re-id
    by appearance fails); a distractor (grounding 0.3) stands 1 m away all along. The returning person's
    grounder score is ``newcomer_grounding``."""
    rng = np.random.default_rng(seed)
    path = line((3.0, 0.0), (0.0, 0.5), steps)
    path[10:] = path[9] + np.array([1.8, -0.5])
    before = Walker(0, path, appearance(rng), grounding=0.9)
    before.visible = np.arange(steps) < 10
    after = Walker(0, path, appearance(rng), grounding=newcomer_grounding)
    after.visible = np.arange(steps) >= 25
    distractor = Walker(1, line((3.5, -0.6), (0.0, 0.0), steps), appearance(rng), grounding=0.3)
    return render([before, after, distractor], static_robot(steps), rng, target_id=0,
                  noise=Noise(position_std=0.05, grounding_std=0.02))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_described_target_back_on_a_new_track_takes_the_lock(seed: int) -> None:
    """The returning target starts a new track whose grounding matches the stale lock's, so the
    confidence-based switch (a margin over the lock) never fires; ``grounded_release_unseen`` moves the
    lock to it once the lock has been unseen that long. Off, the lock coasts on the stale prediction."""
    episode = target_back_on_a_new_track(seed)
    on = run_memory(KalmanMemory(), episode, selection="grounding")
    metrics = evaluate(episode, on)
    assert metrics.selected[:10] == (0,) * 10
    assert all(o.target.visible for o in on[30:]) and set(metrics.selected[30:]) == {0}
    assert np.linalg.norm(on[-1].target.position - episode.target_xy[-1]) < 0.3
    off = run_memory(KalmanMemory(grounded_release_unseen=0), episode, selection="grounding")
    assert all(o.target is not None and not o.target.visible for o in off[30:])


def test_a_poorly_grounded_newcomer_does_not_take_a_described_lock() -> None:
    """The person who appears where the target vanished scores like the distractor (0.3): not the described
    target, so the lock keeps coasting."""
    episode = target_back_on_a_new_track(0, newcomer_grounding=0.3)
    outputs = run_memory(KalmanMemory(), episode, selection="grounding")
    assert all(o.target is not None and not o.target.visible for o in outputs[12:])


def distractor_steps_in_front(seed: int, looks_alike: bool) -> Episode:
    """Described instruction: a distractor (grounding 0.4) nobody has seen yet steps in 0.6 m in front of
    the target (grounding 0.9), 4 degrees off its line of sight, and hides it for 14 steps. Its floor
    point lies within the rescue's bearing and range error of the target's track. ``looks_alike``: the
    distractor wears the target's clothes (else its own)."""
    rng = np.random.default_rng(seed)
    steps = 50
    look = appearance(rng)
    target = Walker(0, line((2.6, 0.0), (0.0, -0.1), steps), look, grounding=0.9)
    target.visible = (np.arange(steps) < 21) | (np.arange(steps) >= 35)
    other = Walker(1, line((2.0, 0.15), (0.0, -0.1), steps), look if looks_alike else appearance(rng), grounding=0.4)
    other.visible = np.arange(steps) >= 21
    return render([target, other], static_robot(steps), rng, target_id=0, noise=Noise(position_std=0.05))


def lock_took(episode: Episode, outputs: list[MemoryOutput], gt_id: int) -> bool:
    """Whether the target belief was ever matched to a detection of ``gt_id``."""
    return any(o.target is not None and o.target.visible and any(
        d.extra["gt_id"] == gt_id and np.array_equal(d.box, o.target.box) for d in dets)
        for o, dets in zip(outputs, episode.detections))


@pytest.mark.parametrize("seed", SEEDS)
def test_target_track_does_not_rescue_a_detection_that_looks_different(seed: int) -> None:
    """The rescue (a track seen a step ago takes a free detection near it, outside its gate) keeps to
    ``rescue_appearance_gate`` when appearance is used: the distractor is not a thrown floor point of the
    target."""
    episode = distractor_steps_in_front(seed, looks_alike=False)
    outputs = run_memory(KalmanMemory(), episode, selection="grounding")
    assert not lock_took(episode, outputs, 1), "the target's track rescued the distractor that looks different"
    assert evaluate(episode, outputs).correct_fraction == 1.0


def test_a_distractor_that_looks_different_is_rescued_without_the_appearance_gate() -> None:
    """The failure the gate guards against: with ``rescue_appearance_gate=0`` (off) the target's track
    takes the distractor's detection on most seeds."""
    off = KalmanMemory(rescue_appearance_gate=0.0)
    taken = sum(lock_took(ep, run_memory(off, ep, selection="grounding"), 1)
                for ep in (distractor_steps_in_front(seed, looks_alike=False) for seed in SEEDS))
    assert taken >= 3


def test_a_lookalike_stepping_in_front_is_rescued() -> None:
    """The contrast: in the target's clothes (appearance within the gate) the rescue takes the distractor
    on most seeds, as it takes a clone's under a generic instruction; only motion could tell them apart."""
    taken = sum(lock_took(ep, run_memory(KalmanMemory(), ep, selection="grounding"), 1)
                for ep in (distractor_steps_in_front(seed, looks_alike=True) for seed in SEEDS))
    assert taken >= 3


# -- opponent ---------------------------------------------------------------------------------------------
def test_opponent_tracked_apart_from_people() -> None:
    rng = np.random.default_rng(11)
    steps = 40
    person = Walker(0, line((3.0, 0.0), (0.3, 0.0), steps), appearance(rng))
    robot = Walker(50, line((1.0, 0.5), (0.4, 0.0), steps), appearance(rng), label="robot")
    robot.visible = np.ones(steps, dtype=bool)
    robot.visible[25:30] = False
    episode = render([person, robot], static_robot(steps), rng, target_id=0)
    outputs = run_memory(KalmanMemory(), episode)
    assert outputs[1].opponent is None            # still tentative
    opp = [o.opponent for o in outputs[5:]]
    assert all(o is not None for o in opp) and len({o.track_id for o in opp}) == 1
    assert not opp[27 - 5].visible and opp[27 - 5].steps_since_seen == 3
    truth = robot.path[-1]
    assert np.linalg.norm(outputs[-1].opponent.position - truth) < 0.25
    assert evaluate(episode, outputs).correct_fraction == 1.0
    assert outputs[-1].target.track_id != outputs[-1].opponent.track_id


def test_a_duplicate_robot_detection_does_not_hold_the_opponent() -> None:
    """The detector may box the one opponent twice (duel-competitive test episodes 36, 56 and 80): two
    confirmed robot tracks at one spot are not a crossing of look-alikes, so neither is held; the opponent
    belief follows the robot (``for_robots`` sets ``ambiguity_hold`` 0; people keep theirs)."""
    rng = np.random.default_rng(5)
    steps = 30
    path = line((1.0, 0.6), (0.8, 0.0), steps)
    look = appearance(rng)
    person = Walker(0, line((3.0, 0.0), (0.3, 0.0), steps), appearance(rng))
    robot = Walker(50, path, look, label="robot")
    duplicate = Walker(51, path + np.array([0.03, -0.02]), look, label="robot")
    duplicate.visible = (np.arange(steps) < 8) | (np.arange(steps) % 3 != 1)  # both tracks confirm
    episode = render([person, robot, duplicate], static_robot(steps), rng, target_id=0,
                     noise=Noise(position_std=0.05))
    memory = KalmanMemory()
    outputs = run_memory(memory, episode)
    opp = [o.opponent for o in outputs[3:]]
    assert all(o is not None for o in opp)
    assert max(o.steps_since_seen for o in opp) <= 1  # held, it coasted 7 steps
    assert max(np.linalg.norm(o.position - p) for o, p in zip(opp, path[3:])) < 0.25
    assert memory.robots.cfg.ambiguity_hold == 0 and memory.people.cfg.ambiguity_hold == KalmanMemoryConfig().ambiguity_hold


@pytest.mark.parametrize("hits", (1, 2, 3))
def test_opponent_is_reported_after_opponent_n_init_hits(hits: int) -> None:
    """Robot tracks confirm after ``opponent_n_init`` hits (people still after ``n_init``)."""
    rng = np.random.default_rng(3)
    steps = 6
    person = Walker(0, line((3.0, 0.0), (0.3, 0.0), steps), appearance(rng))
    robot = Walker(50, line((1.0, 0.5), (0.4, 0.0), steps), appearance(rng), label="robot")
    episode = render([person, robot], static_robot(steps), rng, target_id=0)
    outputs = run_memory(KalmanMemory(opponent_n_init=hits), episode)
    assert [o.opponent is not None for o in outputs] == [k + 1 >= hits for k in range(steps)]
    memory = KalmanMemory(opponent_n_init=hits)
    assert memory.people.cfg.n_init == 3 and memory.robots.cfg.n_init == hits
    with pytest.raises(ValueError, match="opponent_n_init"):
        KalmanMemoryConfig(opponent_n_init=0)


@pytest.mark.parametrize("seed", (0, 1, 2, 3))
def test_robot_tracks_use_the_opponent_process_noise(seed: int) -> None:
    """Robot tracks run with ``opponent_process_noise`` (people keep ``process_noise``): with precise floor
    points (lidar-refined, 3 cm) the belief of a robot that swerves sideways at 1.2 m/s stays nearer to it
    at 3.0 than at the walkers' 0.3 (the default)."""
    rng = np.random.default_rng(seed)
    steps = 40
    straight = line((0.5, -0.8), (1.2, 0.0), 20)
    swerve = line(tuple(straight[-1] + np.array([1.2, 0.0]) * 0.1), (0.6, 1.0), steps - 20)
    person = Walker(0, line((3.0, 0.0), (0.3, 0.0), steps), appearance(rng))
    robot = Walker(50, np.vstack([straight, swerve]), appearance(rng), label="robot")
    episode = render([person, robot], static_robot(steps), rng, target_id=0, noise=Noise(position_std=0.03))

    def error_after_swerve(memory: KalmanMemory) -> float:
        outputs = run_memory(memory, episode)
        return float(np.mean([np.linalg.norm(outputs[t].opponent.position - robot.path[t]) for t in range(21, 29)]))

    agile = KalmanMemory(opponent_process_noise=3.0)
    np.testing.assert_allclose(agile.robots.model.Q, 10 * agile.people.model.Q)
    np.testing.assert_allclose(KalmanMemory().robots.model.Q, KalmanMemory().people.model.Q)
    assert error_after_swerve(agile) < error_after_swerve(KalmanMemory())
    with pytest.raises(ValueError, match="opponent_process_noise"):
        KalmanMemoryConfig(opponent_process_noise=0.0)


def test_unseen_opponent_stops_and_is_dropped_while_the_target_coasts_on() -> None:
    """A robot that drives at 1 m/s and then stays undetected: its belief slows (``opponent_velocity_decay``)
    and disappears after ``opponent_max_age`` steps, while the hidden target keeps its lock for longer."""
    rng = np.random.default_rng(5)
    steps = 40
    person = Walker(0, line((3.0, 0.0), (0.3, 0.0), steps), appearance(rng))
    person.visible = np.ones(steps, dtype=bool)
    person.visible[15:] = False
    robot = Walker(50, line((1.0, 0.5), (1.0, 0.0), steps), appearance(rng), label="robot")
    robot.visible = np.ones(steps, dtype=bool)
    robot.visible[15:] = False
    episode = render([person, robot], static_robot(steps), rng, target_id=0)
    # the walkers' process noise: with the default robot value the velocity follows this stream's 8 cm floor
    # noise more (the lidar-refined robot points in the simulator are about 4 cm), which this test is not about
    config = KalmanMemoryConfig(opponent_max_age=10, opponent_velocity_decay=0.8, opponent_process_noise=0.3)
    outputs = run_memory(KalmanMemory(config), episode)
    last_seen = outputs[14].opponent.position
    coasted = outputs[14 + 10].opponent
    assert coasted is not None and coasted.steps_since_seen == 10
    walker_like = run_memory(KalmanMemory(replace(config, opponent_velocity_decay=0.99)), episode)[14 + 10].opponent
    # decaying by 0.8 a step the coast covers about 0.4 s of the last velocity, not 10 steps' 1 m
    assert np.linalg.norm(coasted.position - last_seen) < 0.6 < np.linalg.norm(walker_like.position - last_seen)
    assert all(o.opponent is None for o in outputs[14 + 11:])
    assert outputs[-1].target is not None and outputs[-1].target.steps_since_seen == steps - 15
    with pytest.raises(ValueError, match="opponent_velocity_decay"):
        KalmanMemoryConfig(opponent_velocity_decay=0.0)


def test_window_length_and_order() -> None:
    rng = np.random.default_rng(2)
    steps = 12
    episode = render([Walker(0, line((3.0, 0.0), (0.5, 0.0), steps), appearance(rng))], static_robot(steps),
                     rng, target_id=0, noise=Noise(position_std=0.01))
    outputs = run_memory(KalmanMemory(window=4), episode)
    assert [len(o.window) for o in outputs[:5]] == [1, 2, 3, 4, 4]
    xs = [b.position[0] for b in outputs[-1].window]
    assert xs == sorted(xs) and outputs[-1].window[-1].position[0] == pytest.approx(outputs[-1].target.position[0])


def test_same_seed_same_outputs() -> None:
    def play() -> list[np.ndarray]:
        rng = np.random.default_rng(9)
        from comatrack.memory.synthetic import crowd
        episode = render(crowd(rng, 6, 40, clones=True), static_robot(40), rng, target_id=0)
        return [o.target.position for o in run_memory(KalmanMemory(), episode) if o.target is not None]

    a, b = play(), play()
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


def test_detections_without_floor_point_are_ignored() -> None:
    memory = KalmanMemory()
    det = Detection(view="front", box=np.zeros(4), score=0.9)
    out = memory.update([det], np.array([1.0]), np.zeros(3))
    assert out.target is None
    with pytest.raises(ValueError, match="grounding"):
        memory.update([det], np.zeros(2), np.zeros(3))


# -- fast paths agree with the plain computations ---------------------------------------------------------
@pytest.mark.parametrize("shape", [(1, 5), (4, 1), (1, 1), (3, 4)])
def test_assign_fast_paths_match_the_solver(shape: tuple[int, int]) -> None:
    from scipy.optimize import linear_sum_assignment

    from comatrack.memory.association import INFEASIBLE, assign

    rng = np.random.default_rng(shape[0] * 10 + shape[1])
    for _ in range(50):
        cost = rng.uniform(0.0, 2.0, shape)
        cost[rng.random(shape) < 0.3] = INFEASIBLE
        limit = rng.uniform(0.5, 1.5, shape)
        rows, cols = linear_sum_assignment(cost)
        assert assign(cost) == [(r, c) for r, c in zip(rows, cols) if cost[r, c] < INFEASIBLE]
        gain = np.where(cost < INFEASIBLE, np.minimum(cost - limit, 0.0), 0.0)
        rows, cols = linear_sum_assignment(gain)
        assert assign(cost, limit) == [(r, c) for r, c in zip(rows, cols) if gain[r, c] < 0.0]


def test_rivals_are_the_nearest_other_gated_detection_or_confirmed_track() -> None:
    from types import SimpleNamespace

    from comatrack.memory.tracker import MultiObjectTracker

    cfg = KalmanMemoryConfig()
    rng = np.random.default_rng(4)
    tracker = MultiObjectTracker(cfg, "person")
    for _ in range(20):
        T, N = rng.integers(1, 6), rng.integers(1, 6)
        tracker.tracks = [SimpleNamespace(is_confirmed=bool(rng.random() < 0.7)) for _ in range(T)]
        d2 = rng.uniform(0.0, 2.0 * cfg.gate_chi2, (T, N))
        app = np.where(rng.random((T, N)) < 0.3, np.nan, rng.uniform(0.0, 2.0 * cfg.appearance_gate, (T, N)))
        pairs = list(zip(rng.permutation(T)[: min(T, N)].tolist(), rng.permutation(N)[: min(T, N)].tolist()))
        in_gate = (d2 <= cfg.gate_chi2) & (np.isnan(app) | (app <= cfg.appearance_gate))
        expected = []
        for i, j in pairs:
            others = [d2[i, l] for l in range(N) if l != j and in_gate[i, l]]
            claimants = [d2[k, j] for k in range(T) if k != i and in_gate[k, j] and tracker.tracks[k].is_confirmed]
            expected.append(min(others + claimants, default=math.inf))
        assert tracker._rivals(pairs, d2, app) == expected


def test_a_batch_of_states_moves_to_the_robot_frame_as_one_state_at_a_time() -> None:
    from comatrack.memory.frames import Frame

    rng = np.random.default_rng(5)
    frame = Frame(np.array([1.5, -2.0, 2.3]))
    x, P = rng.normal(size=(10, 4)), rng.normal(size=(10, 4, 4))
    batch = frame.state_to_robot(x, P)
    for k in range(10):  # exactly: the window's beliefs must not depend on how many there are
        for part, single in zip(batch, frame.state_to_robot(x[k], P[k])):
            assert np.array_equal(part[k], single)


# -- view fusion and unusable floor points -----------------------------------------------------------------
def _seen(xy, view: str, score: float) -> Detection:
    return Detection(view=view, box=np.array([0.0, 0.0, 10.0, 10.0]), score=score, floor_xy=np.array(xy, float),
                     floor_cov=np.eye(2) * 0.01)


def test_view_fusion_takes_at_most_one_detection_per_view() -> None:
    # two people 0.6 m apart in the front view, both 0.3 m from one left-view detection between them
    dets = [_seen([1.0, 1.0], "left", 0.9), _seen([1.0, 1.3], "front", 0.8), _seen([1.0, 0.7], "front", 0.7)]
    fused, scores = fuse_views(dets, np.array([0.1, 0.2, 0.3]), merge_distance=0.35)
    assert len(fused) == 2 and scores.tolist() == [0.2, 0.3]
    np.testing.assert_allclose(fused[0].floor_xy, [1.0, 1.15])  # the left one with the nearer front one
    np.testing.assert_array_equal(fused[1].floor_xy, [1.0, 0.7])  # the other front one stays itself


def test_detections_with_non_finite_floor_points_are_left_out() -> None:
    memory = KalmanMemory(birth_density=0.0)
    people = [_seen([2.0, 0.5], "front", 0.9), _seen([2.0, -0.5], "front", 0.8)]
    for _ in range(4):
        out = memory.update(people, None, np.zeros(3))
    broken = [replace(people[0], floor_xy=np.array([np.nan, 2.0])),
              replace(people[1], floor_cov=np.full((2, 2), np.inf))]
    for _ in range(4):
        out = memory.update(people + broken, None, np.zeros(3))
    assert len(memory.tracks) == 2 and np.all(np.isfinite(out.target.position))


# -- invalid parameters -----------------------------------------------------------------------------------
@pytest.mark.parametrize("field, value", [
    ("dt", 0.0), ("process_noise", -1.0), ("measurement_std", float("nan")), ("gate_chi2", 0.0),
    ("appearance_weight", 1.5), ("appearance_gate", 0.0), ("n_init", 0), ("n_init", 2.5), ("max_age", 0),
    ("target_max_age", True), ("window", 0), ("gallery_size", 0), ("coast_velocity_decay", 0.0),
    ("coast_velocity_decay", 1.2), ("selection", "nearest"), ("reacquire_threshold", -0.1),
    ("merge_distance", -1.0), ("confidence_rate", 0.0), ("grounding_margin", 0.0), ("reid_speed", 0.0),
    ("ambiguity_d2", 0.0), ("ambiguity_hold", -1), ("ambiguity_max_unseen", 0), ("lock_settle", -2),
    ("generic_appearance", "yes"), ("dt", float("inf")), ("gate_chi2", float("inf")), ("n_init", np.float64(3.0)),
])
def test_invalid_kalman_parameters_raise(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        KalmanMemoryConfig(**{field: value})
    with pytest.raises(ValueError, match=field):
        build("memory", "kalman", **{field: value})


@pytest.mark.parametrize("field, value", [("measurement_std", 0.0), ("velocity_std", -1.0), ("window", 0),
                                          ("grounding_tie_tol", -1e-3)])
def test_invalid_none_parameters_raise(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        NoneMemoryConfig(**{field: value})


def test_numpy_scalars_are_valid_parameters() -> None:
    config = KalmanMemoryConfig(n_init=np.int64(2), window=np.int64(4), gate_chi2=np.float32(6.0))
    assert type(config.window) is int and type(config.n_init) is int
    memory = KalmanMemory(config)
    for _ in range(6):
        out = memory.update([_seen([2.0, 0.5], "front", 0.9)], None, np.zeros(3))
    assert len(out.window) == 4
    assert len(build("memory", "none", window=np.int64(3)).update([], None, np.zeros(3)).window) == 0


def test_invalid_reset_and_odometry_raise() -> None:
    memory = KalmanMemory()
    with pytest.raises(ValueError, match="selection"):
        memory.reset(selection="nearest")
    with pytest.raises(ValueError, match="odometry"):
        memory.update([], np.zeros(0), np.array([0.0, np.nan, 0.0]))
