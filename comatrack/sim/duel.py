"""PettingZoo ``ParallelEnv`` for duel suites: agents ``tracker`` and ``opponent`` act together.

Both agents see their own sensors (the observation space of :class:`comatrack.sim.env.TrackEnv`) and
send normalised body-velocity actions. The tracker is rewarded for holding 2.25 m behind the target,
the opponent for holding 1.25 m (it contests the target); robot-robot contact is a collision for both.
An episode ends for both agents when the tracker's episode ends (DESIGN §3).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from comatrack.contract import SUITES
from comatrack.sim.env import EpisodeSet, agent_info, checked_max_steps, observation_space, step_cap, validate_action
from comatrack.sim.episodes import Episode
from comatrack.sim.metrics import OutcomeTracker
from comatrack.sim.rewards import OPPONENT_REWARD, TRACKER_REWARD, RewardTracker
from comatrack.sim.sensors import CameraConfig
from comatrack.sim.tracking import OPPONENT, TRACKER, SimConfig, TrackingSim


class DuelEnv(ParallelEnv):
    """Tracker versus opponent on a duel suite (``duel-static``, ``duel-random``, ``duel-competitive``).

    Whatever the episode's mode, here the opponent is an agent: its actions come through :meth:`step`.
    The episode ends for both when the tracker's ends (the benchmark judges the tracker); an opponent whose
    own episode had not ended by then is judged as at the cap (success: following on its last step).
    """

    metadata = {"render_modes": ["rgb_array"], "name": "comatrack_duel_v0", "render_fps": 10}

    def __init__(self, suite: str = "duel-random", split: str = "test",
                 episodes: Sequence[Episode] | str | Path | None = None, render_mode: str | None = None,
                 sensors: str = "all", metric_source: str = "segmentation", image_size: tuple[int, int] = (128, 96),
                 max_steps: int | None = None, episode_count: int = 100, generator_seed: int = 0) -> None:
        if not suite.startswith("duel"):
            raise ValueError(f"DuelEnv needs a duel suite, got {suite!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is not 'rgb_array' or None")
        self.config = SimConfig(camera=CameraConfig(width=image_size[0], height=image_size[1]), sensors=sensors,
                                metric_source=metric_source)
        self.episodes = EpisodeSet(suite, split, episodes, episode_count, generator_seed,
                                   suites=[s for s in SUITES if s.startswith("duel")])  # any duel: here all are agents
        self.render_mode = render_mode
        self.max_steps_override = checked_max_steps(max_steps)
        self.possible_agents = [TRACKER, OPPONENT]
        self.agents: list[str] = []
        self.sim = TrackingSim(self.config)
        self._obs_space = observation_space(self.config, False)
        self._act_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
        self._trackers: dict[str, OutcomeTracker] = {}
        self._rewards: dict[str, RewardTracker] = {}
        self._rng = np.random.default_rng()
        self.episode: Episode | None = None

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = options or {}
        index = options.get("episode_index")
        if index is None:
            index = int(self._rng.integers(len(self.episodes)))
        episode = self.episodes[index]
        cap = step_cap(self.max_steps_override, episode)
        self.agents = []  # until the episode is loaded: a failed load leaves nothing to step
        self.episode = episode
        self.sim.load(episode, int(self._rng.integers(2 ** 31)) if seed is not None else episode.seed)
        self._trackers = {agent: OutcomeTracker(cap) for agent in self.possible_agents}
        self._rewards = {TRACKER: RewardTracker(TRACKER_REWARD), OPPONENT: RewardTracker(OPPONENT_REWARD)}
        self.agents = list(self.possible_agents)
        observed = {agent: self.sim.observe(agent) for agent in self.agents}
        infos = {agent: agent_info(self.sim, agent, self.episode, observed[agent][1], None) for agent in self.agents}
        return {agent: obs for agent, (obs, _) in observed.items()}, infos

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called with no live agents; call reset() first")
        missing = [agent for agent in self.agents if agent not in actions]
        if missing:
            raise ValueError(f"actions lack agents {missing}")
        self.sim.step({agent: validate_action(actions[agent]) for agent in self.agents})
        gap = float(np.hypot(*(self.sim.robots[TRACKER].pose[:2] - self.sim.robots[OPPONENT].pose[:2])))
        rewards, terminations, truncations, infos = {}, {}, {}, {}
        # observe first: each front view rendered for the observation is the one the step record's metric reads
        observed = {agent: self.sim.observe(agent) for agent in self.agents}
        observations = {agent: obs for agent, (obs, _) in observed.items()}
        records = {agent: self.sim.step_record(agent) for agent in self.agents}
        ends = {agent: self._trackers[agent].update(records[agent]) if self._trackers[agent].end_reason is None
                else None for agent in self.agents}
        end_for_all = ends.get(TRACKER)  # the tracker's ending ends the episode for both
        for agent in self.agents:
            # an agent whose episode ends with the tracker's gets the terminal reward of the outcome it is
            # judged by (its ``infos`` "outcome"), not only one that ended of itself this step
            ending = ends[agent] is not None or (end_for_all is not None and self._trackers[agent].end_reason is None)
            outcome = self._trackers[agent].outcome() if ending else None
            rewards[agent] = self._rewards[agent].step(records[agent], outcome, gap)
        for agent in self.agents:
            infos[agent] = agent_info(self.sim, agent, self.episode, observed[agent][1], records[agent])
            terminations[agent] = end_for_all in ("collision", "lost", "target_stopped")
            truncations[agent] = end_for_all == "max_steps"
            if end_for_all is not None:
                infos[agent]["outcome"] = self._trackers[agent].outcome().to_dict()
                infos[agent]["reference_length"] = self.episode.reference_length
        if end_for_all is not None:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from comatrack.sim.render import render_frame

        return render_frame(self.sim)

    def close(self):
        self.sim.close()
