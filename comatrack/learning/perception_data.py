"""Rendered, labelled frames from the simulator for training and evaluating perception.

This is the one place perception data meets the simulator (learning joins sim and stages). A frame holds
the env's observation dict (with segmentation) and, from the privileged ``info``, each person's
segmentation id, robot-frame floor position (m) and appearance attributes.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from comatrack.contract import Observation
from comatrack.geometry import world_to_body


@dataclass
class Frame:
    """One labelled observation.

    ``obs``: the env's observation dict; ``people``: seg id -> {"xy": (2,) robot frame m,
    "appearance": dict}; ``robots``: seg id -> (2,) robot-frame xy (m) of other robots (if known);
    ``target``: the target's seg id; ``episode``: episode index; ``phrasing``: "seen"/"unseen";
    ``suite``: the suite it was rendered from.
    """

    obs: dict[str, Any]
    people: dict[int, dict[str, Any]]
    target: int
    episode: int
    step: int
    phrasing: str = "seen"
    robots: dict[int, np.ndarray] = field(default_factory=dict)
    suite: str = ""

    @property
    def observation(self) -> Observation:
        return Observation.from_dict(self.obs, step=self.step)


def _people(info: dict[str, Any], pose: np.ndarray | None = None) -> dict[int, dict[str, Any]]:
    """Seg id -> floor position in the frame of the robot at ``pose`` (the tracker's by default) and look."""
    pose = np.asarray(info["robot_pose"] if pose is None else pose, dtype=float)
    return {int(p["seg_id"]): {"xy": world_to_body(np.asarray(p["position"], dtype=float), pose),
                               "appearance": dict(p["appearance"])} for p in info["people"]}


def iter_frames(suite: str = "dt", split: str = "train", episodes: range | list[int] = range(10),
                every: int = 3, steps: int = 45, seed: int = 0, wander: float = 0.3,
                opponent_views: bool = False) -> Iterator[Frame]:
    """Frames from ``episodes`` of a suite/split: the privileged expert drives (plus ``wander`` random
    yaw noise so people appear in all views), and every ``every``-th step is kept, up to ``steps``. An
    episode's frames depend only on its index and ``seed``. ``opponent_views``: in suites with an
    opponent, each kept step also gives a frame from the opponent's cameras (the tracker's own body is
    never in its own views, so without these it is never labelled).

    Episodes are drawn with the generator's ``sample_episode`` (no reference-length run: perception does
    not need it); an episode the simulator fails on is skipped (counted in ``iter_frames.skipped``).
    """
    from comatrack.sim import TrackEnv
    from comatrack.sim.generate import sample_episode
    from comatrack.sim.tracking import OPPONENT

    env = TrackEnv(suite=suite, split=split, observe_segmentation=True)
    iter_frames.skipped = 0  # type: ignore[attr-defined]
    try:
        for index in episodes:
            rng = np.random.default_rng([seed, int(index)])  # per episode: any split of the range renders the same
            episode = sample_episode(suite, split, int(index), 0)
            phrasing = str(episode.instruction_phrasing or "seen")
            buffer = []
            try:
                obs, info = env.reset(seed=seed, options={"episode": episode})
                expert = env.expert()
                expert.reset()
                for step in range(steps + 1):
                    if step % every == 0:
                        views = [(obs, None)]  # (observation, pose of the robot whose cameras took it)
                        if opponent_views and OPPONENT in env.sim.robots:
                            views.append((env.sim.observe(OPPONENT)[0], env.sim.robots[OPPONENT].pose))
                        buffer += [Frame(obs=dict(seen), people=_people(info, pose), target=int(info["target_seg_id"]),
                                         episode=int(index), step=step, phrasing=phrasing, suite=suite)
                                   for seen, pose in views]
                    action = np.asarray(expert(obs, info), dtype=float)
                    action[2] = np.clip(action[2] + rng.normal(0.0, wander), -1.0, 1.0)
                    obs, _, terminated, truncated, info = env.step(action)
                    if terminated or truncated:
                        break
            except (IndexError, ValueError, RuntimeError):
                iter_frames.skipped += 1  # type: ignore[attr-defined]
                continue  # skipped whole: none of the frames rendered before the failure is kept
            yield from buffer
    finally:
        env.close()


def collect(suite: str = "dt", split: str = "train", episodes: range | list[int] = range(10), **kwargs: Any) -> list[Frame]:
    """:func:`iter_frames` as a list."""
    return list(iter_frames(suite, split, episodes, **kwargs))


def write_frame_cache(path: str | Path, key: dict[str, int], frames: list[Frame]) -> None:
    """Pickle ``frames`` to ``path`` with the ``key`` (rendering arguments) they were rendered with, through a
    temporary file moved over ``path`` (a write cut short leaves no truncated cache)."""
    from comatrack.learning.runs import atomic_write

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            pickle.dump({"key": key, "frames": frames}, handle)

    atomic_write(write, Path(path))


def read_frame_cache(path: str | Path, key: dict[str, int] | None = None) -> list[Frame]:
    """The frames cached at ``path`` by :func:`write_frame_cache`. Given ``key``, a cache rendered with other
    arguments (or by a version that did not record them) raises ``ValueError`` naming the differences, as
    the arguments would otherwise be silently ignored; a plain pickled list of frames is read only without
    ``key``."""
    try:
        with open(path, "rb") as handle:
            cached = pickle.load(handle)
    except FileNotFoundError:
        raise FileNotFoundError(f"frame cache {path} does not exist") from None
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError) as error:
        raise ValueError(f"frame cache {path} cannot be read ({type(error).__name__}: {error}): delete it or pass "
                         "another --cache path") from None
    keyed = isinstance(cached, dict) and "key" in cached
    if key is None:
        return cached["frames"] if keyed else cached
    if not keyed:
        raise ValueError(f"frame cache {path} does not record the arguments it was rendered with (written by an "
                         "older version): delete it or pass another --cache path")
    differ = {name: (cached["key"].get(name), value) for name, value in key.items()
              if cached["key"].get(name) != value}
    if differ:
        listed = ", ".join(f"{name} {old!r} (now {new!r})" for name, (old, new) in differ.items())
        raise ValueError(f"frame cache {path} was rendered with {listed}: delete it or pass another --cache path")
    return cached["frames"]
