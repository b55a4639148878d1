"""Gymnasium and PettingZoo environments, determinism, action handling, the expert and gt-servo."""

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test

import comatrack.sim  # noqa: F401  (registers comatrack/Track-v0)
from comatrack.contract import Observation
from comatrack.sim.baselines import GTServo
from comatrack.sim.duel import DuelEnv
from comatrack.sim.env import TrackEnv
from comatrack.sim.generate import sample_episode


def test_check_env(stt_episode):
    env = gymnasium.make("comatrack/Track-v0", suite="stt", split="val", episodes=[stt_episode],
                         image_size=(48, 32), max_steps=30)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    assert not [str(w.message) for w in caught if "Box observation space" in str(w.message)]  # finite bounds
    env.close()


def _log(env, seed, steps=60):
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    log = [obs["rgb"].tobytes(), obs["lidar"].tobytes()]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 3))
        log += [obs["rgb"].tobytes(), obs["lidar"].tobytes(), obs["odometry"].tobytes(), repr(reward),
                repr(info["step_record"]), info["target_pose"].tobytes()]
        if terminated or truncated:
            break
    return log


def test_same_seed_same_episode_log_bit_for_bit(dt_episode):
    env = TrackEnv(suite="dt", split="val", episodes=[dt_episode], image_size=(48, 32), odometry_noise=0.02)
    first, second = _log(env, seed=4), _log(env, seed=4)
    other = TrackEnv(suite="dt", split="val", episodes=[dt_episode], image_size=(48, 32), odometry_noise=0.02)
    assert first == second == _log(other, seed=4)
    assert _log(env, seed=5) != first
    env.close()
    other.close()


def test_observation_converts_to_the_contract(stt_episode):
    env = TrackEnv(suite="stt", split="val", episodes=[stt_episode], image_size=(64, 48), observe_segmentation=True)
    obs, info = env.reset(seed=0)
    observation = Observation.from_dict(obs)
    assert set(observation.images) == {"front", "left", "rear", "right"}
    assert observation.images["front"].shape == (48, 64, 3)
    assert observation.segmentation["front"].shape == (48, 64)
    # the target stands ahead of the robot at the start: its pixels are in the front mask
    assert np.count_nonzero(observation.segmentation["front"] == info["target_seg_id"]) > 0
    # project the target's true floor point: it falls inside its mask's columns
    from comatrack.geometry import world_to_body

    local = world_to_body(info["target_pose"][:2], info["robot_pose"])
    uv, depth = observation.cameras["front"].project(np.r_[local, 1.0][None])
    cols = np.flatnonzero(np.any(observation.segmentation["front"] == info["target_seg_id"], axis=0))
    assert depth[0] > 0 and cols.min() - 2 <= uv[0, 0] <= cols.max() + 2
    assert np.all(observation.lidar > 0) and np.all(observation.lidar <= observation.lidar_max_range)
    env.close()


def test_actions_nan_raises_and_out_of_range_is_clipped(stt_episode):
    env = TrackEnv(suite="stt", split="val", episodes=[stt_episode], sensors="none", metric_source="analytic")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(2))
    env.step(np.array([50.0, 0.0, 0.0]))
    assert env.sim.robots["tracker"].velocity[0] == pytest.approx(0.4)  # clipped to 1, then accel-limited
    env.close()


def test_expert_follows_an_stt_episode(stt_episode):
    env = TrackEnv(suite="stt", split="val", episodes=[stt_episode], sensors="none")
    env.reset(seed=0)
    expert = env.expert()
    while True:
        step = expert.act()
        assert step.waypoints.shape == (5, 3)
        _, _, terminated, truncated, info = env.step(step.action)
        if terminated or truncated:
            break
    assert info["outcome"]["success"], info["outcome"]
    env.close()


def _expert_actions(env, expert, steps=150):
    actions = []
    for _ in range(steps):
        action = expert(None, None)
        actions.append(action)
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return np.array(actions)


def test_an_expert_never_reset_follows_the_next_episode_as_a_fresh_one(dt_episode):
    first = sample_episode("dt", "val", 0, seed=0)
    env = TrackEnv(suite="dt", split="val", episodes=[first, dt_episode], sensors="none")
    env.reset(options={"episode_index": 0})
    kept = env.expert()  # wrapped in a lambda by a user, so nobody calls its reset
    _expert_actions(env, kept)
    fresh_runs = []
    for expert in (kept, None):
        env.reset(options={"episode_index": 1})
        fresh_runs.append(_expert_actions(env, expert or env.expert()))
    np.testing.assert_array_equal(fresh_runs[0], fresh_runs[1])
    env.reset(options={"episode_index": 1})  # the same episode restarted
    np.testing.assert_array_equal(_expert_actions(env, kept), fresh_runs[1])
    env.close()


def test_gt_servo_runs_and_needs_segmentation(stt_episode):
    env = TrackEnv(suite="stt", split="val", episodes=[stt_episode], image_size=(64, 48), max_steps=20)
    obs, info = env.reset(seed=0)
    policy = GTServo()
    action = policy(obs, info)
    assert action.shape == (3,) and np.all(np.abs(action) <= 1)
    with pytest.raises(ValueError, match="segmentation"):
        policy(obs, {"target_seg_id": 1})
    env.close()


def test_render_rgb_array(stt_episode):
    env = TrackEnv(suite="stt", split="val", episodes=[stt_episode], render_mode="rgb_array", image_size=(64, 48))
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    env.close()


def test_duel_parallel_api_and_seed(duel_episode):
    make = lambda: DuelEnv(suite="duel-random", split="val", episodes=[duel_episode], image_size=(32, 24),  # noqa: E731
                           max_steps=25)
    env = make()
    parallel_api_test(env, num_cycles=30)
    env.close()
    parallel_seed_test(make, num_cycles=15)


def test_duel_infos_give_what_track_env_infos_do(duel_episode):
    """Masks for the ground-truth servo, each step's metric record, and the reference length at the end."""
    env = DuelEnv(suite="duel-random", split="val", episodes=[duel_episode], image_size=(32, 24), max_steps=4)
    observations, infos = env.reset(seed=0)
    assert all(info["segmentation"]["front"].shape == (24, 32) for info in infos.values())
    servo = {agent: GTServo() for agent in env.possible_agents}
    while env.agents:
        actions = {agent: servo[agent](observations[agent], infos[agent]) for agent in env.agents}
        observations, _, _, _, infos = env.step(actions)
        for info in infos.values():
            assert set(info["step_record"]) >= {"distance", "following", "robot_contact"}
    assert all(info["reference_length"] == duel_episode.reference_length and "outcome" in info
               for info in infos.values())
    env.close()


def test_competitive_opponent_policy_is_called(duel_episode):
    from dataclasses import replace

    from comatrack.sim.episodes import OpponentSpec

    episode = replace(duel_episode, suite="duel-competitive",
                      opponent=OpponentSpec(duel_episode.opponent.start, "competitive"))
    calls = []

    def opponent(obs, info):
        calls.append(info["robot_pose"])
        return np.array([-0.5, 0.0, 0.0])

    env = TrackEnv(suite="duel-competitive", split="val", episodes=[episode], image_size=(32, 24),
                   opponent_policy=opponent, max_steps=5)
    env.reset(seed=0)
    start = env.sim.robots["opponent"].pose.copy()
    for _ in range(3):
        env.step(np.zeros(3))
    assert len(calls) == 3 and not np.allclose(env.sim.robots["opponent"].pose, start)
    env.close()


def test_expert_view_goals_keep_a_person_out_of_the_line_of_sight(dt_episode):
    from comatrack.sim.expert import ExpertConfig

    env = TrackEnv(suite="dt", split="val", episodes=[dt_episode], sensors="none")
    env.reset(seed=0)
    plain, view = env.expert(), env.expert(config=ExpertConfig(view_goals=True))
    for _ in range(40):  # walk a while, so the target has a trail to stand on
        env.step(plain.act().action)
    target = env.sim.target.position
    goal = plain.goal()
    assert np.array_equal(view.goal(), goal) or not view._sees_target(goal)  # same goal while it sees
    blocker = env.sim.walkers[1]
    blocker.position = 0.5 * (goal + target)  # a distractor steps into the line of sight
    assert np.array_equal(plain.goal(), goal) and plain._sees_target(goal)  # the plain expert ignores people
    moved = view.goal()
    assert not view._sees_target(goal) and view._sees_target(moved)
    assert 0.9 < np.linalg.norm(moved - target) < 2.5  # still in the success band, beside or nearer
    env.close()


def test_episodes_of_another_suite_are_refused(stt_episode, dt_episode, duel_episode):
    with pytest.raises(ValueError, match="episodes are of stt"):
        TrackEnv(suite="dt", split="val", episodes=[dt_episode, stt_episode], sensors="none")
    from dataclasses import replace

    static = replace(duel_episode, suite="duel-static")  # DuelEnv plays any duel's episodes: both robots are agents
    env = DuelEnv(suite="duel-random", split="val", episodes=[duel_episode, static])
    assert len(env.episodes) == 2
    env.close()
    with pytest.raises(ValueError, match="episodes are of stt"):
        DuelEnv(suite="duel-random", split="val", episodes=[stt_episode])


def test_a_sim_config_beside_sensor_arguments_is_refused(stt_episode):
    from comatrack.sim.tracking import SimConfig

    with pytest.raises(ValueError, match="sim_config holds observe_segmentation, image_size too"):
        TrackEnv(suite="stt", split="val", episodes=[stt_episode], sim_config=SimConfig(), observe_segmentation=True,
                 image_size=(64, 48))


def test_a_robot_driven_into_is_in_contact_too():
    """The tracker stands still and the opponent (0.5 m ahead, same heading) backs into it: robot-robot
    contact is a collision for both, whichever of them moved."""
    env = DuelEnv(suite="duel-static", sensors="none", metric_source="analytic")
    env.reset(options={"episode_index": 0})
    for _ in range(40):
        _, _, terminated, _, infos = env.step({"tracker": np.zeros(3), "opponent": np.array([-1.0, 0.0, 0.0])})
        if terminated["tracker"]:
            break
    assert infos["tracker"]["step_record"]["robot_contact"] and infos["opponent"]["step_record"]["robot_contact"]
    assert infos["tracker"]["outcome"]["collision"] and infos["tracker"]["outcome"]["end_reason"] == "collision"
    env.close()


def test_the_opponent_ending_with_the_tracker_gets_the_reward_of_its_outcome():
    """The tracker spins on the spot and loses the target while the opponent stands still and has not
    ended: the tracker's ending ends the episode for both, and the opponent's last reward is computed with
    the outcome its info reports (before, with none: no terminal term whatever that outcome said)."""
    env = DuelEnv(suite="duel-static", sensors="none", metric_source="analytic")
    env.reset(options={"episode_index": 0})
    given = []
    rewards = env._rewards["opponent"]
    step = rewards.step
    rewards.step = lambda record, outcome, gap=None: (given.append(outcome), step(record, outcome, gap))[1]
    for _ in range(80):
        _, _, terminated, truncated, infos = env.step({"tracker": np.array([0.0, 0.0, 1.0]), "opponent": np.zeros(3)})
        if terminated["tracker"] or truncated["tracker"]:
            break
    env.close()
    assert infos["tracker"]["outcome"]["end_reason"] == "lost"
    assert infos["opponent"]["outcome"]["end_reason"] == "max_steps"  # not ended of itself: judged as at the cap
    assert all(outcome is None for outcome in given[:-1])
    assert given[-1] is not None and given[-1].to_dict() == infos["opponent"]["outcome"]


def test_a_bad_start_or_step_cap_is_refused_and_a_failed_reset_leaves_nothing_to_step(stt_episode):
    from dataclasses import replace

    env = TrackEnv(episodes=[stt_episode], suite="stt", sensors="none", metric_source="analytic")
    env.reset(options={"episode_index": 0})
    with pytest.raises(ValueError, match="tracker starts at .* outside"):
        env.reset(options={"episode": replace(stt_episode, tracker_start=(-40.0, -40.0, 0.0))})
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(3))
    with pytest.raises(TypeError, match="episode index must be an integer"):
        env.reset(options={"episode_index": 0.5})
    env.max_steps_override = 0
    with pytest.raises(ValueError, match="max_steps must be an integer >= 1"):
        env.reset(options={"episode_index": 0})
    env.close()
    with pytest.raises(ValueError, match="max_steps"):
        TrackEnv(suite="stt", sensors="none", max_steps=-1)
    with pytest.raises(ValueError, match="max_steps"):
        DuelEnv(suite="duel-static", sensors="none", max_steps=0)
