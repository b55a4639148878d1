"""Deterministic episode generation for the suites of DESIGN §4.

``generate_episodes(suite, split, seed, count)`` gives the same episodes for the same arguments. Scene
seeds of the splits come from disjoint ranges, so test scenes are never seen in training; the test split
uses the ``unseen`` instruction templates, train the ``seen`` ones and val half of each. The reference
length of every episode is measured by running the privileged expert on it.
"""

from __future__ import annotations

import numpy as np

from comatrack.contract import ROBOT_RADIUS
from comatrack.geometry import wrap_angle
from comatrack.sim import instructions
from comatrack.sim.episodes import SPLITS, SUITES, Episode, OpponentSpec, PersonSpec
from comatrack.sim.paths import path_length, plan_path, segment_clear
from comatrack.sim.people import COLOURS, PEOPLE_KEEP_AWAY, PERSON_RADIUS, SKIN_TONES, Appearance
from comatrack.sim.scene import Scene, SceneParams, generate_scene

SCENE_SEED_BASE = {"train": 0, "val": 1_000_000, "test": 2_000_000}
SCENES_PER_SPLIT = {"train": 200_000, "val": 200_000, "test": 200_000}
SPLIT_KEYS = {"train": 11, "val": 22, "test": 33}
DISTRACTORS = {"stt": (0, 0), "dt": (1, 7), "at": (0, 6)}
COLOUR_NAMES = tuple(COLOURS)


def suite_family(suite: str) -> str:
    """``stt``, ``dt`` or ``at``: the person layout a suite uses (duel suites use STT episodes)."""
    return "stt" if suite.startswith("duel") else suite


def random_appearance(rng: np.random.Generator) -> Appearance:
    shirt, trousers = rng.choice(len(COLOUR_NAMES), size=2, replace=False)
    hat = COLOUR_NAMES[int(rng.integers(len(COLOUR_NAMES)))] if rng.random() < 0.25 else None
    backpack = COLOUR_NAMES[int(rng.integers(len(COLOUR_NAMES)))] if rng.random() < 0.25 else None
    return Appearance(COLOUR_NAMES[int(shirt)], COLOUR_NAMES[int(trousers)], hat, backpack,
                      height=round(float(rng.uniform(1.6, 1.9)), 3), skin=int(rng.integers(len(SKIN_TONES))))


def _distinct(a: Appearance, b: Appearance) -> bool:
    """Whether an instruction naming ``a``'s shirt and trousers tells ``b`` apart from it."""
    return (a.shirt, a.trousers) != (b.shirt, b.trousers)


def _random_free_point(scene: Scene, rng: np.random.Generator, clearance: float) -> np.ndarray:
    cells = np.argwhere(scene.clearance > clearance)
    row, col = cells[int(rng.integers(len(cells)))]
    return scene.cell_center(int(row), int(col)) + rng.uniform(-0.04, 0.04, 2)


def _room_of(scene: Scene, xy: np.ndarray) -> int:
    for i, (x0, y0, x1, y1) in enumerate(scene.rooms):
        if x0 <= xy[0] < x1 and y0 <= xy[1] < y1:
            return i
    return -1


class _Attempt(Exception):
    """This random draw did not fit; draw again."""


def _target(scene: Scene, rng: np.random.Generator) -> tuple[PersonSpec, np.ndarray]:
    """The target's route of 1-3 waypoints through other rooms, sized to finish well within 300 steps."""
    speed = round(float(rng.uniform(0.5, 1.5)), 3)
    budget = speed * 21.0  # metres it can walk in 21 s, leaving time to wait and stop before the cap
    start = _random_free_point(scene, rng, 0.7)
    waypoints, polyline = [], [start]
    position = start
    for _ in range(int(rng.integers(1, 4))):
        for _try in range(20):
            goal = _random_free_point(scene, rng, 0.7)
            if np.linalg.norm(goal - position) < 2.5:
                continue
            if _room_of(scene, goal) == _room_of(scene, position) and rng.random() < 0.7:
                continue  # prefer routes that turn through doorways
            path = plan_path(scene, position, goal, PERSON_RADIUS + 0.05, keep_away=PEOPLE_KEEP_AWAY)
            if path is None or path_length(np.vstack(polyline + [path[1:]])) > budget:
                continue
            waypoints.append(goal)
            polyline.extend(path[1:])
            position = goal
            break
    if not waypoints or path_length(np.array(polyline)) < min(5.0, budget * 0.6):
        raise _Attempt("target route too short")
    first = polyline[1] - polyline[0]
    yaw = float(np.arctan2(first[1], first[0]))
    spec = PersonSpec(random_appearance(rng), (float(start[0]), float(start[1]), yaw),
                      tuple((float(w[0]), float(w[1])) for w in waypoints), speed, int(rng.integers(5, 16)))
    return spec, np.array(polyline)


def _tracker_start(scene: Scene, target: PersonSpec, rng: np.random.Generator) -> np.ndarray:
    """Behind the target (within +-60 degrees of straight behind), 1.5-2.5 m away, facing it."""
    tx, ty, yaw = target.start
    for _ in range(40):
        angle = yaw + np.pi + rng.uniform(-np.pi / 3, np.pi / 3)
        distance = rng.uniform(1.5, 2.5)
        xy = np.array([tx + distance * np.cos(angle), ty + distance * np.sin(angle)])
        if scene.clearance_at(xy) > ROBOT_RADIUS + 0.15 and segment_clear(scene, xy, np.array([tx, ty]), 0.1):
            heading = float(np.arctan2(ty - xy[1], tx - xy[0]))
            return np.array([xy[0], xy[1], heading])
    raise _Attempt("no free start behind the target")


def _crossing_distractor(scene: Scene, route: np.ndarray, target_speed: float, appearance: Appearance,
                         rng: np.random.Generator, avoid: list[np.ndarray]) -> PersonSpec:
    """A walker whose route crosses the target's path about when the target passes there."""
    lengths = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))]
    for _ in range(30):
        s = rng.uniform(1.5, max(lengths[-1] - 0.5, 1.6))
        k = int(np.clip(np.searchsorted(lengths, s) - 1, 0, len(route) - 2))
        crossing = route[k] + (route[k + 1] - route[k]) * ((s - lengths[k]) / max(lengths[k + 1] - lengths[k], 1e-9))
        speed = round(float(rng.uniform(0.5, 1.4)), 3)
        reach = speed * s / target_speed
        start = _random_free_point(scene, rng, 0.5)
        if any(np.linalg.norm(start - p) < 1.2 for p in avoid):
            continue
        if not 0.5 * reach <= np.linalg.norm(start - crossing) <= max(1.5 * reach, 2.0):
            continue
        beyond = crossing + (crossing - start) / max(np.linalg.norm(crossing - start), 1e-9) * rng.uniform(1.5, 4.0)
        if scene.clearance_at(beyond) < 0.5:
            beyond = _random_free_point(scene, rng, 0.5)
        if plan_path(scene, start, crossing, PERSON_RADIUS + 0.05) is None:
            continue
        if plan_path(scene, crossing, beyond, PERSON_RADIUS + 0.05) is None:
            continue
        yaw = float(np.arctan2(*(crossing - start)[::-1]))
        return PersonSpec(appearance, (float(start[0]), float(start[1]), yaw),
                          ((float(crossing[0]), float(crossing[1])), (float(beyond[0]), float(beyond[1]))), speed, 0)
    raise _Attempt("no crossing distractor fits")


def _first_in_sight(tracker: np.ndarray, people: list[PersonSpec], scene: Scene) -> int | None:
    """Index of the visible person nearest the front camera's axis (90 degree field of view)."""
    best, best_angle = None, np.inf
    for i, person in enumerate(people):
        xy = np.array(person.start[:2])
        bearing = abs(wrap_angle(np.arctan2(*(xy - tracker[:2])[::-1]) - tracker[2]))
        if bearing < np.pi / 4 and segment_clear(scene, tracker[:2], xy, 0.05) and bearing < best_angle:
            best, best_angle = i, bearing
    return best


def sample_episode(suite: str, split: str, index: int, seed: int, phrasing: str | None = None) -> Episode:
    """Draw episode ``index`` of ``suite``/``split`` from ``seed`` (reference length not yet measured: 1)."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(SUITES)}")
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid splits: {', '.join(SPLITS)}")
    rng = np.random.default_rng([int(seed), SPLIT_KEYS[split], SUITES.index(suite), int(index)])
    family = suite_family(suite)
    if phrasing is None:
        phrasing = {"train": "seen", "test": "unseen"}.get(split) or ("seen" if index % 2 == 0 else "unseen")
    for _attempt in range(200):
        scene_seed = SCENE_SEED_BASE[split] + int(rng.integers(SCENES_PER_SPLIT[split]))
        scene = generate_scene(scene_seed, SceneParams())
        try:
            target, route = _target(scene, rng)
            tracker = _tracker_start(scene, target, rng)
            distractors: list[PersonSpec] = []
            low, high = DISTRACTORS[family]
            avoid = [np.array(target.start[:2]), tracker[:2]]
            for _ in range(int(rng.integers(low, high + 1))):
                if family == "at":
                    appearance = target.appearance
                else:
                    appearance = random_appearance(rng)
                    while not (_distinct(appearance, target.appearance)
                               and all(_distinct(appearance, d.appearance) for d in distractors)):
                        appearance = random_appearance(rng)
                distractor = _crossing_distractor(scene, route, target.speed, appearance, rng, avoid)
                distractors.append(distractor)
                avoid.append(np.array(distractor.start[:2]))
            if family == "at" and _first_in_sight(tracker, [target, *distractors], scene) != 0:
                raise _Attempt("a clone is first in sight")
            opponent = None
            if suite.startswith("duel"):
                opponent = _opponent(scene, tracker, target, suite.split("-")[1], rng)
        except _Attempt:
            continue
        instruction = (instructions.generic(phrasing, rng) if family == "at"
                       else instructions.describe(target.appearance, phrasing, rng))
        return Episode(
            episode_id=f"{suite}-{split}-{seed}-{index:04d}", suite=suite, split=split, scene_seed=scene_seed,
            scene_params=SceneParams(), target=target, distractors=tuple(distractors),
            tracker_start=tuple(float(v) for v in tracker), instruction=instruction, reference_length=1,
            opponent=opponent, instruction_phrasing=phrasing, seed=int(rng.integers(2 ** 31)))
    raise RuntimeError(f"could not draw episode {index} of {suite}/{split} with seed {seed}")


def _opponent(scene: Scene, tracker: np.ndarray, target: PersonSpec, mode: str,
              rng: np.random.Generator) -> OpponentSpec:
    """A second robot dog 0.5 m (body gap) ahead of the tracker, slightly to one side, same heading, with
    room around both robots to get past each other."""
    heading = np.array([np.cos(tracker[2]), np.sin(tracker[2])])
    side = np.array([-heading[1], heading[0]])
    for lateral in rng.permutation([0.35, -0.35, 0.5, -0.5]):
        xy = tracker[:2] + heading * (2 * ROBOT_RADIUS + 0.5) * np.cos(np.arcsin(lateral / 1.1)) + side * lateral
        if (scene.clearance_at(xy) > ROBOT_RADIUS + 0.7 and scene.clearance_at(tracker[:2]) > ROBOT_RADIUS + 0.5
                and np.linalg.norm(xy - np.array(target.start[:2])) > ROBOT_RADIUS + PERSON_RADIUS + 0.6):
            return OpponentSpec((float(xy[0]), float(xy[1]), float(tracker[2])), mode)
    raise _Attempt("no room for the opponent")


def run_expert(episode: Episode, sim_config=None, max_steps: int | None = None) -> dict:
    """Run the privileged expert through ``episode`` in state-only mode; returns its outcome dict."""
    from comatrack.sim.env import TrackEnv
    from comatrack.sim.tracking import SimConfig

    config = sim_config or SimConfig(sensors="none", metric_source="analytic")
    env = TrackEnv(suite=episode.suite, split=episode.split, episodes=[episode], sim_config=config,
                   max_steps=max_steps)
    try:
        env.reset(options={"episode_index": 0})
        expert = env.expert()
        while True:
            _, _, terminated, truncated, info = env.step(expert.act().action)
            if terminated or truncated:
                return info["outcome"]
    finally:
        env.close()


def generate_episode(suite: str, split: str, index: int, seed: int) -> Episode:
    """Episode ``index`` of ``suite``/``split`` with its reference length measured by the expert."""
    from dataclasses import replace

    episode = sample_episode(suite, split, index, seed)
    outcome = run_expert(episode)
    return replace(episode, reference_length=int(outcome["steps"]))


def generate_episodes(suite: str, split: str, seed: int, count: int, progress: bool = False) -> list[Episode]:
    """``count`` episodes of ``suite``/``split``; the same arguments always give the same episodes."""
    if count < 1:
        raise ValueError(f"count={count} must be at least 1")
    indices = range(count)
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc=f"generating {suite}/{split}", unit="ep")
    return [generate_episode(suite, split, i, seed) for i in indices]
