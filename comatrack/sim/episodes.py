"""Versioned JSON episode files: load (with validation that names the bad field) and save.

A file is ``{"version": 1, "episodes": [episode, ...]}``; an episode holds everything needed to replay
it: the scene seed and generator parameters, the target's appearance and route, distractors, the
tracker's start pose, the opponent's start and mode, the instruction, the expert's reference length and
the step cap.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from comatrack.contract import SPLITS, SUITES
from comatrack.sim.people import Appearance
from comatrack.sim.scene import SceneParams

SCHEMA_VERSION = 1
OPPONENT_MODES = ("static", "random", "competitive")


class EpisodeFormatError(ValueError):
    """An episode file is malformed; the message names the offending field."""


@dataclass(frozen=True)
class PersonSpec:
    """A person's appearance, start pose (x, y, yaw), route waypoints (K, 2) (m), walking speed (m/s) and,
    for the target, the steps it waits at the last waypoint before it stops."""

    appearance: Appearance
    start: tuple[float, float, float]
    route: tuple[tuple[float, float], ...]
    speed: float
    wait_steps: int = 0


@dataclass(frozen=True)
class OpponentSpec:
    """The opponent robot's start pose (x, y, yaw) and behaviour mode."""

    start: tuple[float, float, float]
    mode: str


@dataclass(frozen=True)
class Episode:
    """One tracking episode (see the module docstring)."""

    episode_id: str
    suite: str
    split: str
    scene_seed: int
    scene_params: SceneParams
    target: PersonSpec
    distractors: tuple[PersonSpec, ...]
    tracker_start: tuple[float, float, float]
    instruction: str
    reference_length: int
    max_steps: int = 300
    opponent: OpponentSpec | None = None
    instruction_phrasing: str = "seen"
    seed: int = 0
    extras: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        def person(p: PersonSpec) -> dict[str, Any]:
            return {"appearance": p.appearance.to_dict(), "start": list(p.start),
                    "route": [list(w) for w in p.route], "speed": p.speed, "wait_steps": p.wait_steps}

        return {
            "episode_id": self.episode_id, "suite": self.suite, "split": self.split,
            "scene": {"seed": self.scene_seed, "params": self.scene_params.to_dict()},
            "target": person(self.target), "distractors": [person(d) for d in self.distractors],
            "tracker_start": list(self.tracker_start),
            "opponent": None if self.opponent is None else {"start": list(self.opponent.start),
                                                            "mode": self.opponent.mode},
            "instruction": self.instruction, "instruction_phrasing": self.instruction_phrasing,
            "reference_length": self.reference_length, "max_steps": self.max_steps, "seed": self.seed,
            "extras": dict(self.extras),
        }


def _get(data: Any, key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(data, dict):
        raise EpisodeFormatError(f"{where}: expected an object, got {type(data).__name__}")
    if key not in data:
        raise EpisodeFormatError(f"{where}.{key}: missing")
    value = data[key]
    if kind is float:
        kind = (int, float)
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise EpisodeFormatError(f"{where}.{key}: expected {getattr(kind, '__name__', kind)}, "
                                 f"got {type(value).__name__} {value!r}")
    return value


def _numbers(value: Any, length: int | None, where: str) -> tuple[float, ...]:
    if not isinstance(value, list) or (length is not None and len(value) != length) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        raise EpisodeFormatError(f"{where}: expected a list of {length or 'some'} finite numbers, got {value!r}")
    return tuple(float(v) for v in value)


def _person(data: Any, where: str, target: bool) -> PersonSpec:
    app = _get(data, "appearance", dict, where)
    try:
        appearance = Appearance(**app)
    except (TypeError, ValueError) as error:
        raise EpisodeFormatError(f"{where}.appearance: {error}") from None
    route = _get(data, "route", list, where)
    if not route or len(route) > 4:
        raise EpisodeFormatError(f"{where}.route: expected 1 to 4 waypoints, got {len(route)}")
    speed = float(_get(data, "speed", float, where))
    if not 0.2 <= speed <= 2.0:
        raise EpisodeFormatError(f"{where}.speed: {speed} m/s is outside [0.2, 2.0]")
    wait = int(_get(data, "wait_steps", int, where))
    if wait < 0 or (target and not 5 <= wait <= 15):
        raise EpisodeFormatError(f"{where}.wait_steps: {wait} must be in [5, 15] for the target, >= 0 otherwise")
    return PersonSpec(appearance, _numbers(_get(data, "start", list, where), 3, f"{where}.start"),
                      tuple(_numbers(w, 2, f"{where}.route[{i}]") for i, w in enumerate(route)), speed, wait)


def episode_from_dict(data: Any, where: str = "episode") -> Episode:
    """Validate and build an :class:`Episode`; raises :class:`EpisodeFormatError` naming the bad field."""
    suite = _get(data, "suite", str, where)
    if suite not in SUITES:
        raise EpisodeFormatError(f"{where}.suite: {suite!r} is not one of {SUITES}")
    split = _get(data, "split", str, where)
    if split not in SPLITS:
        raise EpisodeFormatError(f"{where}.split: {split!r} is not one of {SPLITS}")
    scene = _get(data, "scene", dict, where)
    try:
        params = SceneParams.from_dict(_get(scene, "params", dict, f"{where}.scene"))
    except (TypeError, ValueError) as error:
        raise EpisodeFormatError(f"{where}.scene.params: {error}") from None
    opponent_data = data.get("opponent") if isinstance(data, dict) else None
    opponent = None
    if opponent_data is not None:
        mode = _get(opponent_data, "mode", str, f"{where}.opponent")
        if mode not in OPPONENT_MODES:
            raise EpisodeFormatError(f"{where}.opponent.mode: {mode!r} is not one of {OPPONENT_MODES}")
        opponent = OpponentSpec(_numbers(_get(opponent_data, "start", list, f"{where}.opponent"), 3,
                                         f"{where}.opponent.start"), mode)
    if suite.startswith("duel") and opponent is None:
        raise EpisodeFormatError(f"{where}.opponent: duel suite {suite!r} needs an opponent")
    reference = int(_get(data, "reference_length", int, where))
    max_steps = int(_get(data, "max_steps", int, where))
    if reference < 1 or max_steps < 1:
        raise EpisodeFormatError(f"{where}: reference_length and max_steps must be positive")
    phrasing = data.get("instruction_phrasing", "seen")
    if phrasing not in ("seen", "unseen"):
        raise EpisodeFormatError(f"{where}.instruction_phrasing: {phrasing!r} is not 'seen' or 'unseen'")
    distractors = _get(data, "distractors", list, where)
    seed = _get(data, "seed", int, where) if "seed" in data else 0
    extras = _get(data, "extras", dict, where) if "extras" in data else {}
    return Episode(
        episode_id=_get(data, "episode_id", str, where), suite=suite, split=split,
        scene_seed=int(_get(scene, "seed", int, f"{where}.scene")), scene_params=params,
        target=_person(_get(data, "target", dict, where), f"{where}.target", target=True),
        distractors=tuple(_person(d, f"{where}.distractors[{i}]", target=False) for i, d in enumerate(distractors)),
        tracker_start=_numbers(_get(data, "tracker_start", list, where), 3, f"{where}.tracker_start"),
        instruction=_get(data, "instruction", str, where), reference_length=reference, max_steps=max_steps,
        opponent=opponent, instruction_phrasing=phrasing, seed=int(seed), extras=dict(extras))


def load_episodes(path: str | Path) -> list[Episode]:
    """Read and validate an episode file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"episode file {path} does not exist") from None
    except json.JSONDecodeError as error:
        raise EpisodeFormatError(f"{path}: not valid JSON ({error})") from None
    version = _get(data, "version", int, str(path))
    if version != SCHEMA_VERSION:
        raise EpisodeFormatError(f"{path}.version: {version} is not the supported version {SCHEMA_VERSION}")
    episodes = _get(data, "episodes", list, str(path))
    return [episode_from_dict(e, f"{path.name}:episodes[{i}]") for i, e in enumerate(episodes)]


def save_episodes(episodes: Sequence[Episode], path: str | Path) -> None:
    """Write episodes as a compact versioned JSON file (written to a temporary file, then renamed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    payload = {"version": SCHEMA_VERSION, "episodes": [e.to_dict() for e in episodes]}
    tmp.write_text(json.dumps(payload, separators=(",", ":"), default=_round))
    tmp.replace(path)


def _round(value: Any) -> Any:  # pragma: no cover - numpy scalars only
    return value.item()


def packaged_episodes(suite: str, split: str = "test") -> Path:
    """Path of the episode file shipped in the package for ``suite``/``split``."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(SUITES)}")
    return Path(__file__).parent / "data" / f"{suite}_{split}.json"
