"""Gymnasium environment ``comatrack/Track-v0``: one tracker, the suite's people and (in duels) an opponent.

Observation (Dict): ``rgb`` (4, H, W, 3) uint8 in VIEWS order, ``lidar`` (N,) m, ``lidar_angles`` (N,)
rad, ``lidar_max_range`` (1,), ``odometry`` (3,), ``intrinsics`` (4, 3, 3), ``extrinsics`` (4, 4, 4),
``image_size`` (2,), ``instruction`` (Text), and ``segmentation`` (4, H, W) only with
``observe_segmentation=True``. Action: Box [-1, 1]^3, body velocity ``(vx, vy, wz)`` normalised by
``MAX_SPEED``; an action outside the box is clipped, one with NaN raises ``ValueError``.
``info`` holds the privileged state (true poses, people, ``segmentation``: view -> (H, W) mask of the views
rendered with one — with cameras, the front view at least; none with ``sensors="lidar"`` or ``"none"`` —
and the metric step record) and,
on the last step, ``outcome`` and ``reference_length``.
"""

from __future__ import annotations

import string
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from comatrack.registry import is_integer
from comatrack.sim.episodes import SPLITS, SUITES, Episode, load_episodes, packaged_episodes
from comatrack.sim.expert import Expert, ExpertConfig
from comatrack.sim.metrics import OutcomeTracker, StepRecord
from comatrack.sim.opponents import RandomOpponent, StaticOpponent
from comatrack.sim.rewards import TRACKER_REWARD, RewardTracker
from comatrack.sim.tracking import OPPONENT, TRACKER, SimConfig, TrackingSim

TEXT_CHARSET = string.ascii_letters + string.digits + " ,.;:'!?-()"
OpponentPolicy = Callable[[Any, Any], np.ndarray]


def validate_action(action: Any) -> np.ndarray:
    """A (3,) float action clipped to [-1, 1]; raises ``ValueError`` on a wrong shape or NaN/inf."""
    array = np.asarray(action, dtype=float)
    if array.shape != (3,):
        raise ValueError(f"action must have shape (3,) = (vx, vy, wz) normalised, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"action contains NaN or inf: {array}")
    return np.clip(array, -1.0, 1.0)


ODOMETRY_LIMIT = 1.0e4
"""Bound (m) on the odometry's x and y: the odometry frame starts at the robot, and an episode spans tens
of metres (its heading is wrapped to [-pi, pi])."""
FOCAL_LIMIT = 1.0e6
"""Bound (px) on the intrinsics' entries (all >= 0): a 4096 px image over a 0.5 degree field of view."""
MOUNT_LIMIT = 100.0
"""Bound (m) on a camera's offset from the robot in the extrinsics."""


def _extrinsics_space() -> spaces.Box:
    """Four camera poses (4, 4, 4): rotation entries in [-1, 1] (plus rounding), offsets within
    ``MOUNT_LIMIT``, the bottom row (0, 0, 0, 1) within [0, 1]."""
    low, high = np.zeros((4, 4)), np.ones((4, 4))
    low[:3, :3], high[:3, :3] = -1.0 - 1e-6, 1.0 + 1e-6
    low[:3, 3], high[:3, 3] = -MOUNT_LIMIT, MOUNT_LIMIT
    return spaces.Box(np.tile(low, (4, 1, 1)), np.tile(high, (4, 1, 1)), dtype=np.float64)


def agent_info(sim: TrackingSim, robot: str, episode: Episode, masks: Mapping[str, np.ndarray],
               record: StepRecord | None) -> dict[str, Any]:
    """A robot's ``info``: the privileged state, the episode's id and instruction, the segmentation masks
    rendered with its observation (if any) and the step's metric record (after a step)."""
    info = sim.privileged(robot)
    info["episode_id"] = episode.episode_id
    info["instruction"] = episode.instruction
    if masks:
        info["segmentation"] = dict(masks)
    if record is not None:
        info["step_record"] = record.to_dict()
    return info


def observation_space(config: SimConfig, observe_segmentation: bool) -> spaces.Dict:
    """The observation dict's space; every bound finite (see ``ODOMETRY_LIMIT``, ``FOCAL_LIMIT`` and
    ``MOUNT_LIMIT``)."""
    cam, lidar = config.camera, config.lidar
    odometry = np.array([ODOMETRY_LIMIT, ODOMETRY_LIMIT, np.pi])
    entries: dict[str, spaces.Space] = {
        "rgb": spaces.Box(0, 255, (4, cam.height, cam.width, 3), np.uint8),
        "lidar": spaces.Box(0.0, lidar.max_range, (lidar.rays,), np.float32),
        "lidar_angles": spaces.Box(-np.pi, np.pi, (lidar.rays,), np.float32),
        "lidar_max_range": spaces.Box(0.0, lidar.max_range, (1,), np.float32),
        "odometry": spaces.Box(-odometry, odometry, dtype=np.float64),
        "intrinsics": spaces.Box(0.0, FOCAL_LIMIT, (4, 3, 3), np.float64),
        "extrinsics": _extrinsics_space(),
        "image_size": spaces.Box(1, 4096, (2,), np.int64),
        "instruction": spaces.Text(max_length=400, min_length=0, charset=TEXT_CHARSET),
    }
    if observe_segmentation:
        entries["segmentation"] = spaces.Box(0, 2 ** 16, (4, cam.height, cam.width), np.int32)
    return spaces.Dict(entries)


class EpisodeSet:
    """The episodes an env draws from: a file, a list, or ``count`` generated on demand from a seed.
    Given episodes must be of ``suite``, or of one of ``suites`` where that is given."""

    def __init__(self, suite: str, split: str, episodes: Sequence[Episode] | str | Path | None = None,
                 count: int = 100, seed: int = 0, suites: Sequence[str] | None = None) -> None:
        if suite not in SUITES:
            raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(SUITES)}")
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; valid splits: {', '.join(SPLITS)}")
        self.suite, self.split, self.seed = suite, split, seed
        if isinstance(episodes, (str, Path)):
            episodes = load_episodes(episodes)
        elif episodes is None and packaged_episodes(suite, split).exists():
            episodes = load_episodes(packaged_episodes(suite, split))
        self._fixed = list(episodes) if episodes is not None else None
        if self._fixed is not None and not self._fixed:
            raise ValueError("the episode list is empty")
        allowed = set(suites) if suites is not None else {suite}
        others = sorted({e.suite for e in self._fixed or () if e.suite not in allowed})
        if others:
            raise ValueError(f"suite {suite!r} was asked for, but the episodes are of {', '.join(others)}: give "
                             "the episodes' own suite (the opponent an env wires follows the suite)")
        self._generated: dict[int, Episode] = {}
        self.count = len(self._fixed) if self._fixed is not None else count

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> Episode:
        if not is_integer(index):
            raise TypeError(f"episode index must be an integer, got {index!r} ({type(index).__name__})")
        index = int(index)
        if not 0 <= index < self.count:
            raise IndexError(f"episode index {index} is outside [0, {self.count})")
        if self._fixed is not None:
            return self._fixed[index]
        if index not in self._generated:
            from comatrack.sim.generate import generate_episode

            self._generated[index] = generate_episode(self.suite, self.split, index, self.seed)
        return self._generated[index]


def step_cap(max_steps: Any, episode: Episode) -> int:
    """The episode's step cap: ``max_steps`` (an env's override: an integer >= 1) or, if None, the episode's."""
    if max_steps is None:
        return episode.max_steps
    return checked_max_steps(max_steps)


def checked_max_steps(max_steps: Any) -> int | None:
    """``max_steps`` as an int if it is an integer >= 1, None as None; anything else raises ``ValueError``."""
    if max_steps is None:
        return None
    if not is_integer(max_steps) or max_steps < 1:
        raise ValueError(f"max_steps must be an integer >= 1 or None (the episode's cap), got {max_steps!r}")
    return int(max_steps)


class TrackEnv(gym.Env):
    """Single-agent tracking env; see the module docstring for spaces.

    ``opponent_policy`` drives the opponent in ``duel-competitive`` episodes: a callable
    ``(observation, info) -> action`` seeing the opponent's own sensors, or ``None`` for the privileged
    expert aiming 1.25 m behind the target. Static and random opponents are scripted in sim.
    ``sim_config`` replaces the sensor arguments (``sensors``, ``observe_segmentation``, ``metric_source``,
    ``image_size``, ``odometry_noise``); giving both is refused.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, suite: str = "stt", split: str = "test", episodes: Sequence[Episode] | str | Path | None = None,
                 render_mode: str | None = None, sensors: str = "all", observe_segmentation: bool = False,
                 metric_source: str = "segmentation", image_size: tuple[int, int] = (128, 96),
                 opponent_policy: OpponentPolicy | None = None, odometry_noise: float = 0.0,
                 max_steps: int | None = None, episode_count: int = 100, generator_seed: int = 0,
                 sim_config: SimConfig | None = None) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is not one of {self.metadata['render_modes']} or None")
        from comatrack.sim.sensors import CameraConfig

        given = {"sensors": sensors != "all", "observe_segmentation": observe_segmentation,
                 "metric_source": metric_source != "segmentation", "image_size": tuple(image_size) != (128, 96),
                 "odometry_noise": odometry_noise != 0.0}
        if sim_config is not None and any(given.values()):
            raise ValueError(f"sim_config holds {', '.join(k for k, v in given.items() if v)} too: set them in the "
                             "SimConfig, not beside it")
        self.config = sim_config or SimConfig(camera=CameraConfig(width=image_size[0], height=image_size[1]),
                                              sensors=sensors, observe_segmentation=observe_segmentation,
                                              metric_source=metric_source, odometry_noise=odometry_noise)
        self.episodes = EpisodeSet(suite, split, episodes, episode_count, generator_seed)
        self.suite, self.split = suite, split
        self.render_mode = render_mode
        self.max_steps_override = checked_max_steps(max_steps)
        self.opponent_policy_arg = opponent_policy
        self.sim = TrackingSim(self.config)
        self.observation_space = observation_space(self.config, self.config.observe_segmentation)
        self.action_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
        self.episode: Episode | None = None
        self.episode_index = -1
        self._outcome: OutcomeTracker | None = None
        self._rewards = RewardTracker(TRACKER_REWARD)
        self._opponent: OpponentPolicy | None = None
        self._masks: dict[str, np.ndarray] = {}
        self._done = True

    # -- gymnasium API --------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "episode" in options:
            episode = options["episode"]
            if not isinstance(episode, Episode):
                raise TypeError(f"options['episode'] must be an Episode, got {type(episode).__name__}")
            self.episode_index = -1
        else:
            index = options.get("episode_index")
            if index is None:
                index = int(self.np_random.integers(len(self.episodes)))
            episode = self.episodes[index]
            self.episode_index = int(index)
        cap = step_cap(self.max_steps_override, episode)
        self._done = True  # until the episode is loaded: a failed load leaves nothing to step
        self.episode = episode
        sim_seed = int(self.np_random.integers(2 ** 31)) if seed is not None else episode.seed
        self.sim.load(episode, sim_seed)
        self._outcome = OutcomeTracker(cap)
        self._rewards = RewardTracker(TRACKER_REWARD)
        self._opponent = self._make_opponent(episode, sim_seed)
        self._done = False
        obs, self._masks = self.sim.observe(TRACKER)
        return obs, self._info(record=None)

    def step(self, action):
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        actions = {TRACKER: validate_action(action)}
        if self._opponent is not None:
            actions[OPPONENT] = validate_action(self._opponent_action())
        self.sim.step(actions)
        obs, self._masks = self.sim.observe(TRACKER)
        record = self.sim.step_record(TRACKER)
        end = self._outcome.update(record)
        outcome = self._outcome.outcome() if end is not None else None
        opponent_distance = None
        if OPPONENT in self.sim.robots:
            opponent_distance = float(np.hypot(*(self.sim.robots[OPPONENT].pose[:2] - self.sim.robots[TRACKER].pose[:2])))
        reward = self._rewards.step(record, outcome, opponent_distance)
        self._done = end is not None
        info = self._info(record)
        if outcome is not None:
            info["outcome"] = outcome.to_dict()
            info["reference_length"] = self.episode.reference_length
        return obs, reward, end in ("collision", "lost", "target_stopped"), end == "max_steps", info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from comatrack.sim.render import render_frame

        return render_frame(self.sim)

    def close(self):
        self.sim.close()

    # -- helpers --------------------------------------------------------------------------------
    def _make_opponent(self, episode: Episode, seed: int) -> OpponentPolicy | None:
        if episode.opponent is None:
            return None
        mode = episode.opponent.mode
        if mode == "static":
            return StaticOpponent()
        if mode == "random":
            return RandomOpponent(np.random.default_rng([seed, 0x0990]))
        if self.opponent_policy_arg is not None:
            reset = getattr(self.opponent_policy_arg, "reset", None)
            if callable(reset):
                reset()
            return self.opponent_policy_arg
        return Expert(self.sim, OPPONENT, ExpertConfig(follow_distance=1.25))

    def _opponent_action(self) -> np.ndarray:
        policy = self._opponent
        if isinstance(policy, (StaticOpponent, RandomOpponent, Expert)):
            return policy(None, None)
        obs, masks = self.sim.observe(OPPONENT)
        info = self.sim.privileged(OPPONENT)
        info["segmentation"] = dict(masks)
        return policy(obs, info)

    def _info(self, record: StepRecord | None) -> dict[str, Any]:
        info = agent_info(self.sim, TRACKER, self.episode, self._masks, record)
        info["episode_index"] = self.episode_index
        return info

    def expert(self, robot: str = TRACKER, config: ExpertConfig | None = None) -> Expert:
        """A privileged expert bound to this env's simulation (it resets itself when a new episode starts)."""
        return Expert(self.sim, robot, config)
