"""``TrackingPolicy``: composes perception, memory and planning stages named in a config.

A :class:`PolicyConfig` names one registered stage per slot (detector, embedder, grounder, memory,
proposer, safety, controller) with its parameters; presets ``classical``, ``learned`` and ``oracle``
ship with the library. Swapping a stage is one override (``"proposer=pursuit"``, or
``"proposer.follow_distance=2.0"`` for a parameter), and any class satisfying a stage Protocol can be
registered with :func:`comatrack.registry.register` and named here.

Per step: detect -> embed -> ground -> memory update -> propose waypoints -> certify -> command. The
policy never imports sim: it sees :class:`comatrack.contract.Observation` (or the env's observation dict).
"""

from __future__ import annotations

import json
import numbers
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from comatrack import registry
from comatrack.contract import (CONTROL_DT, VIEWS, CertifiedPlan, Detection, MemoryOutput, Observation, Obstacles,
                                ProposerInput, RobotState)
from comatrack.geometry import relative_pose

SLOTS: tuple[tuple[str, str], ...] = (
    ("detector", "detector"), ("embedder", "embedder"), ("grounder", "grounder"), ("memory", "memory"),
    ("proposer", "proposer"), ("safety", "safety"), ("controller", "controller"))
"""(config field, registry kind) of each stage slot."""


@dataclass(frozen=True)
class StageSpec:
    """A registry name and the keyword parameters its stage is built with."""

    name: str
    params: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PolicyConfig:
    """One :class:`StageSpec` per slot; ``embedder`` may be ``None`` (the detector embeds itself)."""

    detector: StageSpec
    grounder: StageSpec
    memory: StageSpec
    proposer: StageSpec
    safety: StageSpec
    controller: StageSpec = StageSpec("velocity")
    embedder: StageSpec | None = None
    obstacle_points: int = 24
    """How many of the nearest lidar returns the safety filter keeps out of (>= 1)."""

    def __post_init__(self) -> None:
        points = self.obstacle_points
        if isinstance(points, bool) or not isinstance(points, numbers.Integral) or points < 1:
            raise ValueError(f"obstacle_points must be an integer >= 1, got {points!r}")
        object.__setattr__(self, "obstacle_points", int(points))

    @property
    def needs_segmentation(self) -> bool:
        """Whether the detector reads the simulator's segmentation masks (the privileged ``oracle`` one), so
        an env must be built with ``observe_segmentation=True`` for it."""
        return self.detector.name == "oracle"

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        return {k: v for k, v in data.items() if v is not None}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "PolicyConfig":
        """Build from ``{"detector": "oracle" | {"name": ..., "params": {...}}, ...}``."""
        known = {name for name, _ in SLOTS} | {"obstacle_points"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown policy config key(s) {', '.join(unknown)}; valid: {', '.join(sorted(known))}")
        stages: dict[str, Any] = {}
        for slot, _ in SLOTS:
            value = data.get(slot)
            if value is None:
                continue
            if isinstance(value, str):
                stages[slot] = StageSpec(value)
            elif isinstance(value, Mapping) and "name" in value and set(value) <= {"name", "params"} \
                    and isinstance(value.get("params", {}), Mapping):
                stages[slot] = StageSpec(str(value["name"]), dict(value.get("params", {})))
            else:
                raise ValueError(f"policy config {slot!r} must be a stage name or {{'name': NAME, 'params': "
                                 f"{{...}}}}, got {value!r}")
        missing = [slot for slot in ("detector", "grounder", "memory", "proposer", "safety") if slot not in stages]
        if missing:
            raise ValueError(f"policy config lacks {', '.join(missing)}")
        return cls(**stages, obstacle_points=data.get("obstacle_points", 24))

    @classmethod
    def from_file(cls, path: str | Path) -> "PolicyConfig":
        """Read a JSON or YAML policy config file."""
        path = Path(path)
        text = path.read_text()
        if path.suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
        if not isinstance(data, Mapping):
            raise ValueError(f"{path}: a policy config must be a mapping of stage slots")
        return cls.from_dict(data)

    def with_overrides(self, overrides: Sequence[str]) -> "PolicyConfig":
        """Apply ``slot=name`` (swap a stage; naming the stage already there keeps its parameters),
        ``slot.param=value`` (set a parameter, value as JSON) or ``obstacle_points=N``."""
        config = self
        for item in overrides:
            key, sep, raw = item.partition("=")
            if not sep:
                raise ValueError(f"override {item!r} must look like slot=name or slot.param=value")
            if key.strip() == "obstacle_points":
                config = replace(config, obstacle_points=parse_value(raw))
                continue
            slot, _, param = key.strip().partition(".")
            if slot not in dict(SLOTS):
                raise ValueError(f"unknown stage slot {slot!r}; valid: {', '.join(name for name, _ in SLOTS)} "
                                 "(and obstacle_points=N)")
            current = getattr(config, slot)
            if not param:
                name = raw.strip()
                kept = dict(current.params) if current is not None and current.name == name else {}
                config = replace(config, **{slot: StageSpec(name, kept)})
            else:
                if current is None:
                    raise ValueError(f"slot {slot!r} is empty; set its stage first ({slot}=NAME)")
                config = replace(config, **{slot: StageSpec(current.name, {**current.params, param: parse_value(raw)})})
        return config


def parse_value(raw: str) -> Any:
    """A ``--set`` item's value: JSON (``true``, ``0.5``, ``[1, 2]``, ...), else the text itself."""
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


HSV_MEMORY = StageSpec("kalman", {"rescue_appearance_gate": 0.0})
"""The memory of the ``hsv`` presets: colour histograms of a partly hidden body drift past the rescue's
appearance gate, so appearance does not veto a rescue there (see ``KalmanMemoryConfig``)."""

LEARNED_SAFETY = StageSpec("mpc", {"target_distance": 1.1})
"""The safety filter of the ``learned`` preset: the target's keep-out 0.1 m past the success band's 1.0 m
floor. The ``cnn`` detector's floor points read about 5 cm too far (+0.05 m at every range on expert-driven
AT val frames), so at 1.0 m the robot came to rest 0.88-0.99 m from a target that had stopped (docs/experiments.md,
"Results": stand-off from the target)."""

PRESETS: dict[str, PolicyConfig] = {
    "classical": PolicyConfig(detector=StageSpec("classical"), embedder=StageSpec("hsv"),
                              grounder=StageSpec("keyword"), memory=HSV_MEMORY,
                              proposer=StageSpec("pursuit"), safety=StageSpec("mpc")),
    "oracle": PolicyConfig(detector=StageSpec("oracle"), embedder=StageSpec("hsv"), grounder=StageSpec("keyword"),
                           memory=HSV_MEMORY, proposer=StageSpec("pursuit"), safety=StageSpec("mpc")),
    "learned": PolicyConfig(detector=StageSpec("cnn"), embedder=StageSpec("cnn"), grounder=StageSpec("text"),
                            memory=StageSpec("kalman"), proposer=StageSpec("flow"), safety=LEARNED_SAFETY),
}


def preset(name: str) -> PolicyConfig:
    if name not in PRESETS:
        raise KeyError(f"unknown policy preset {name!r}; valid presets: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]


def _import_stages() -> None:
    """Importing the stage packages registers their classes."""
    import comatrack.memory  # noqa: F401
    import comatrack.perception  # noqa: F401
    import comatrack.planning  # noqa: F401


@dataclass
class DebugRecord:
    """What one ``act`` saw and decided; ``timings`` per stage in milliseconds."""

    detections: list[Detection]
    grounding: np.ndarray
    memory: MemoryOutput | None
    proposed: np.ndarray | None
    certified: CertifiedPlan | None
    action: np.ndarray
    timings: dict[str, float]
    safe_stop: str | None = None
    """Why the policy stopped instead of acting (bad input or a stage error), or ``None``."""


class TrackingPolicy:
    """A tracking pipeline built from a :class:`PolicyConfig` (or a preset name, or a dict laid out as a
    config file).

    ``reset(instruction)`` starts an episode; ``act(observation)`` returns the normalised action (3,)
    and stores a :class:`DebugRecord` in ``last_debug``. Called as ``policy(obs, info)`` it fits
    ``comatrack bench`` and gymnasium loops (the instruction is read from the observation).
    """

    def __init__(self, config: PolicyConfig | str | Mapping[str, Any] = "classical",
                 stages: Mapping[str, Any] | None = None) -> None:
        _import_stages()
        if isinstance(config, str):
            config = preset(config)
        elif isinstance(config, Mapping):
            config = PolicyConfig.from_dict(config)
        elif not isinstance(config, PolicyConfig):
            raise TypeError(f"config must be a PolicyConfig, a preset name or a dict, got {type(config).__name__}")
        self.config = config
        unknown = sorted(set(stages or {}) - {slot for slot, _ in SLOTS})
        if unknown:
            raise ValueError(f"stages has unknown slot(s) {', '.join(unknown)}; "
                             f"slots: {', '.join(slot for slot, _ in SLOTS)}")
        built: dict[str, Any] = {}
        for slot, kind in SLOTS:
            if stages and slot in stages:
                built[slot] = stages[slot]
                continue
            spec = getattr(self.config, slot)
            built[slot] = None if spec is None else registry.build(kind, spec.name, **dict(spec.params))
        self.detector, self.embedder, self.grounder = built["detector"], built["embedder"], built["grounder"]
        self.memory, self.proposer, self.safety = built["memory"], built["proposer"], built["safety"]
        self.controller = built["controller"]
        self.instruction: str | None = None
        self.last_debug: DebugRecord | None = None
        self._previous_odometry: np.ndarray | None = None
        self._velocity = np.zeros(3)

    def reset(self, instruction: str | None = None) -> None:
        """Start an episode for ``instruction`` (read from the first observation when ``None``)."""
        self.instruction = instruction
        self.memory.reset()
        for stage in (self.detector, self.embedder, self.grounder, self.proposer, self.safety, self.controller):
            reset = getattr(stage, "reset", None)
            if callable(reset):
                reset()
        self._previous_odometry = None
        self._velocity = np.zeros(3)
        self.last_debug = None

    def __call__(self, observation: Any, info: Any = None) -> np.ndarray:
        return self.act(observation)

    def act(self, observation: Observation | Mapping[str, Any]) -> np.ndarray:
        """One control step; never raises on bad sensor data (it stops and says why in ``last_debug``)."""
        timings: dict[str, float] = {}
        try:
            obs = observation if isinstance(observation, Observation) else Observation.from_dict(observation)
            problem = self._input_problem(obs)
        except (KeyError, ValueError, TypeError) as error:
            obs, problem = None, f"malformed observation: {error}"
        if problem is not None:
            return self._stop(problem, timings)
        if self.instruction is None:
            self.instruction = obs.instruction
        self._update_velocity(obs.odometry)
        try:
            detections, grounding, memory, proposed, certified = self._pipeline(obs, timings)
        except Exception as error:  # a stage failed on this input: stop safely, keep the episode alive
            return self._stop(f"{type(error).__name__}: {error}", timings)
        start = time.perf_counter()
        action = np.asarray(self.controller.command(certified, RobotState(self._velocity)), dtype=float)
        timings["controller"] = 1e3 * (time.perf_counter() - start)
        timings["total"] = sum(timings.values())
        self.last_debug = DebugRecord(detections, grounding, memory, proposed, certified, action, timings)
        return action

    # -- internals ------------------------------------------------------------------------------
    def _pipeline(self, obs: Observation, timings: dict[str, float]):
        def timed(name: str, fn, *args):
            start = time.perf_counter()
            result = fn(*args)
            timings[name] = 1e3 * (time.perf_counter() - start)
            return result

        detections = timed("detector", self.detector.detect, obs)
        if self.embedder is not None:
            detections = timed("embedder", self.embedder.embed, obs, detections)
        grounding = np.asarray(timed("grounder", self.grounder.score, self.instruction, obs, detections), dtype=float)
        memory = timed("memory", self.memory.update, detections, grounding, obs.odometry)
        features: dict[str, Any] = {}
        if memory.target is not None and memory.target.box is not None:
            view = memory.target.view or "front"
            camera = obs.cameras.get(view)
            features = {"box": memory.target.box, "view": view,
                        "image_size": None if camera is None else (camera.width, camera.height)}
        inputs = ProposerInput(memory.window, memory.opponent, obs.lidar, obs.lidar_angles, obs.lidar_max_range,
                               features)
        proposed = _checked_plan(timed("proposer", self.proposer.propose, inputs))
        target = memory.target if memory.target is not None and memory.target.visible else None
        obstacles = Obstacles(memory.opponent, self._obstacle_points(obs), target)
        certified = timed("safety", self.safety.certify, proposed, RobotState(self._velocity), obstacles)
        return detections, grounding, memory, proposed, certified

    def _obstacle_points(self, obs: Observation) -> np.ndarray:
        ranges = np.asarray(obs.lidar, dtype=float)
        hit = ranges < obs.lidar_max_range - 1e-3
        order = np.argsort(ranges[hit])[: self.config.obstacle_points]
        r, a = ranges[hit][order], np.asarray(obs.lidar_angles, dtype=float)[hit][order]
        return np.column_stack([r * np.cos(a), r * np.sin(a)]) if len(r) else np.zeros((0, 2))

    @staticmethod
    def _input_problem(obs: Observation) -> str | None:
        lidar = np.asarray(obs.lidar, dtype=float)
        if lidar.size == 0 or lidar.shape != np.asarray(obs.lidar_angles).shape:
            return f"lidar has shape {lidar.shape} but its angles have {np.asarray(obs.lidar_angles).shape}"
        if not np.all(np.isfinite(lidar)):
            return "lidar contains NaN or inf"
        if not np.all(np.isfinite(np.asarray(obs.lidar_angles, dtype=float))):
            return "lidar_angles contains NaN or inf"
        if not (np.isfinite(obs.lidar_max_range) and obs.lidar_max_range > 0):
            return f"lidar_max_range must be finite and > 0, got {obs.lidar_max_range!r}"
        odometry = np.asarray(obs.odometry, dtype=float)
        if odometry.shape != (3,):
            return f"odometry has shape {odometry.shape}, expected (3,) (x, y, yaw)"
        if not np.all(np.isfinite(odometry)):
            return "odometry contains NaN or inf"
        missing = [view for view in VIEWS if view not in obs.images or view not in obs.cameras]
        if missing:
            return f"missing camera view(s): {', '.join(missing)}"
        for view in VIEWS:
            image, camera = np.asarray(obs.images[view]), obs.cameras[view]
            if image.shape != (camera.height, camera.width, 3):
                return f"{view} image has shape {image.shape}, expected {(camera.height, camera.width, 3)}"
        return None

    def _update_velocity(self, odometry: np.ndarray) -> None:
        """Estimate the body velocity (3,) from consecutive odometry poses."""
        odometry = np.asarray(odometry, dtype=float)
        if self._previous_odometry is not None:
            delta = relative_pose(odometry, self._previous_odometry)
            self._velocity = delta / CONTROL_DT
        self._previous_odometry = odometry

    def _stop(self, reason: str, timings: dict[str, float]) -> np.ndarray:
        action = np.zeros(3)
        self.last_debug = DebugRecord([], np.zeros(0), None, None, None, action, timings, safe_stop=reason)
        return action


def _checked_plan(plan: Any) -> np.ndarray:
    """A proposer's output as waypoints (H, 3), or ``ValueError`` saying what is wrong with it (the policy
    then stops with that reason instead of handing the safety filter garbage)."""
    try:
        waypoints = None if plan is None else np.asarray(plan, dtype=float)
    except (TypeError, ValueError):
        waypoints = None
    if waypoints is None:
        raise ValueError(f"the proposer returned {type(plan).__name__}, not waypoints (H, 3)")
    if waypoints.ndim != 2 or waypoints.shape[0] < 1 or waypoints.shape[1] != 3:
        raise ValueError(f"the proposer returned an array of shape {waypoints.shape}, not waypoints (H, 3)")
    if not np.all(np.isfinite(waypoints)):
        raise ValueError("the proposer returned waypoints with NaN or inf")
    return waypoints


def load_policy_config(spec: str) -> PolicyConfig:
    """A :class:`PolicyConfig` from a preset name or a JSON/YAML config path (nothing is built)."""
    if spec in PRESETS:
        return preset(spec)
    if Path(spec).exists():
        return PolicyConfig.from_file(spec)
    raise KeyError(f"unknown policy {spec!r}: not a preset ({', '.join(sorted(PRESETS))}) nor a config file")


def load_policy(spec: str, overrides: Sequence[str] = ()) -> TrackingPolicy:
    """A policy from a preset name or a JSON/YAML config path, with ``slot=name`` overrides."""
    return TrackingPolicy(load_policy_config(spec).with_overrides(overrides))


__all__ = ["TrackingPolicy", "PolicyConfig", "StageSpec", "PRESETS", "DebugRecord", "load_policy",
           "load_policy_config", "preset"]
