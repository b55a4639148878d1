"""TrackingPolicy: presets, swapping stages by config, custom stages, safe stops on bad input."""

from dataclasses import replace

import numpy as np
import pytest

from comatrack import registry
from comatrack.contract import N_WAYPOINTS, Obstacles, ProposerInput, RobotState, TargetBelief
from comatrack.planning.kinematics import rollout
from comatrack.planning.pursuit import PursuitProposer
from comatrack.policy import PolicyConfig, StageSpec, TrackingPolicy, load_policy, preset
from comatrack.sim.env import TrackEnv


def _run(policy, env, steps):
    obs, info = env.reset(seed=0)
    policy.reset()
    for _ in range(steps):
        action = policy(obs, info)
        assert action.shape == (3,) and np.all(np.abs(action) <= 1)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return policy.last_debug


@pytest.mark.parametrize("name", ["classical", "oracle"])
def test_preset_runs_an_episode(name, stt_episode):
    env = TrackEnv(suite="stt", split="val", episodes=[stt_episode], observe_segmentation=name == "oracle",
                   max_steps=25)
    debug = _run(TrackingPolicy(name), env, 25)
    assert debug.safe_stop is None, debug.safe_stop
    assert debug.certified is not None and debug.proposed.shape == (N_WAYPOINTS, 3)
    assert {"detector", "memory", "proposer", "safety", "controller", "total"} <= set(debug.timings)
    assert debug.memory.target is not None, "the target stands in front of the robot at the start"
    env.close()


def test_the_safety_filter_is_given_the_visible_target(stt_episode):
    env = TrackEnv(suite="stt", split="val", episodes=[stt_episode], max_steps=10)
    policy = TrackingPolicy("classical")
    passed = []
    certify = policy.safety.certify

    def spy(waypoints, state, obstacles):
        passed.append(obstacles.target)
        return certify(waypoints, state, obstacles)

    policy.safety.certify = spy
    obs, _ = env.reset(seed=0)
    policy.reset()
    for _ in range(10):
        obs, *_ = env.step(policy.act(obs))
        belief = policy.last_debug.memory.target
        assert passed[-1] is (belief if belief is not None and belief.visible else None)
    assert any(target is not None for target in passed), "the target stands in front of the robot"
    env.close()


def test_swapping_a_stage_by_config_changes_the_stage():
    base = TrackingPolicy("classical")
    swapped = TrackingPolicy(preset("classical").with_overrides(["safety=none", "proposer.follow_distance=1.5"]))
    assert type(base.safety).__name__ != type(swapped.safety).__name__
    assert swapped.proposer.config.follow_distance == 1.5
    with pytest.raises(KeyError, match="valid names"):
        TrackingPolicy(preset("classical").with_overrides(["proposer=teleport"]))
    with pytest.raises(ValueError, match="unknown stage slot"):
        preset("classical").with_overrides(["planner=pursuit"])


def test_naming_the_stage_already_in_a_slot_keeps_its_parameters():
    """``memory=kalman`` on a preset whose memory is a tuned ``kalman`` is a no-op (an ablation's
    baseline cell must be the preset itself); naming another stage drops the old parameters."""
    tuned = preset("classical").memory
    assert tuned.params  # the hsv presets tune their memory
    assert preset("classical").with_overrides(["memory=kalman"]).memory == tuned
    assert preset("classical").with_overrides(["memory=none"]).memory.params == {}


def test_config_file_round_trip(tmp_path):
    path = tmp_path / "policy.json"
    import json

    path.write_text(json.dumps(preset("oracle").to_dict()))
    assert PolicyConfig.from_file(path) == preset("oracle")
    (tmp_path / "p.yaml").write_text("detector: oracle\ngrounder: keyword\nmemory: none\nproposer: pursuit\nsafety: none\n")
    policy = load_policy(str(tmp_path / "p.yaml"), ["memory=kalman"])
    assert type(policy.memory).__name__ == "KalmanMemory"
    with pytest.raises(ValueError, match="lacks"):
        PolicyConfig.from_dict({"detector": "oracle"})


@pytest.mark.parametrize("bad, message", [
    ({"proposer": {"name": "pursuit", "param": {"speed": 1}}}, "must be a stage name or"),  # a misspelt key
    ({"proposer": {"name": "pursuit", "params": None}}, "must be a stage name or"),
    ({"obstacle_points": 0}, "obstacle_points must be an integer >= 1"),
    ({"obstacle_points": 2.7}, "obstacle_points must be an integer >= 1"),
])
def test_a_config_that_would_be_read_otherwise_than_written_is_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        PolicyConfig.from_dict({**preset("oracle").to_dict(), **bad})


def test_a_parameter_of_the_wrong_kind_is_refused_naming_it():
    """``--set proposer.seek_sight=False`` is not JSON, so it arrives as the text "False", which is truthy."""
    with pytest.raises(ValueError, match="PursuitConfig.seek_sight must be true or false, got 'False'"):
        load_policy("oracle", ["proposer.seek_sight=False"])
    with pytest.raises(ValueError, match="must be a number, got 'far'"):
        load_policy("oracle", ["safety.margin=far"])
    assert load_policy("oracle", ["proposer.seek_sight=false"]).proposer.config.seek_sight is False


class StandStill:
    """A user's own proposer: always holds position."""

    calls = 0

    def __init__(self, **params):
        self.params = params

    def propose(self, inputs: ProposerInput) -> np.ndarray:
        StandStill.calls += 1
        return np.zeros((N_WAYPOINTS, 3))


def test_registered_custom_stage_is_used(stt_episode):
    registry.register("proposer", "test-stand-still")(StandStill)
    config = replace(preset("classical"), proposer=StageSpec("test-stand-still", {"note": 1}))
    policy = TrackingPolicy(config)
    assert isinstance(policy.proposer, StandStill) and policy.proposer.params == {"note": 1}
    env = TrackEnv(suite="stt", split="val", episodes=[stt_episode], max_steps=3)
    _run(policy, env, 3)
    assert StandStill.calls >= 3
    env.close()


def test_a_taken_name_is_refused_unless_overwritten():
    class Again(StandStill):
        """The same stage defined again (a notebook cell run twice)."""

    registry.register("proposer", "test-again", overwrite=True)(StandStill)  # a rerun in this process too
    with pytest.raises(ValueError, match="already registered.*overwrite=True"):
        registry.register("proposer", "test-again")(Again)
    registry.register("proposer", "test-again", overwrite=True)(Again)
    assert registry.lookup("proposer", "test-again") is Again


def test_the_learned_preset_stops_clear_of_the_success_bands_floor():
    """A proposal that drives into a target standing 2 m ahead: the ``learned`` preset's safety filter stops
    it past the 1.0 m below which a stopped target fails the episode, with room for its floor points' bias."""
    safety = TrackingPolicy("learned").safety
    target = TargetBelief(np.array([2.0, 0.0]), np.zeros(2), np.eye(4) * 0.01, True, 0, 0.9)
    proposal = rollout(np.tile([1.5, 0.0, 0.0], (N_WAYPOINTS, 1)))
    plan = safety.certify(proposal, RobotState(np.array([1.5, 0.0, 0.0])), Obstacles(None, np.zeros((0, 2)), target))
    assert plan.success
    nearest = np.min(np.linalg.norm(plan.waypoints[:, :2] - target.position, axis=1))
    assert nearest >= 1.1 - safety.config.clearance_tolerance
    assert nearest < 1.3, "it still follows: the plan comes up to the keep-out"


def test_act_survives_missing_view_and_nan_lidar(stt_episode):
    env = TrackEnv(suite="stt", split="val", episodes=[stt_episode], max_steps=5)
    obs, info = env.reset(seed=0)
    policy = TrackingPolicy("classical")
    policy.reset()
    bad = dict(obs, lidar=np.where(np.arange(len(obs["lidar"])) == 3, np.nan, obs["lidar"]))
    assert np.all(policy(bad) == 0) and "NaN" in policy.last_debug.safe_stop
    no_rear = dict(obs, rgb=obs["rgb"][:2])
    assert np.all(policy(no_rear) == 0) and policy.last_debug.safe_stop
    assert np.all(policy({"lidar": []}) == 0) and "malformed" in policy.last_debug.safe_stop
    policy(obs)
    assert policy.last_debug.safe_stop is None
    for broken, reason in ((dict(obs, odometry=obs["odometry"][:2]), "odometry has shape (2,)"),
                           (dict(obs, lidar_angles=np.full_like(obs["lidar_angles"], np.nan)), "lidar_angles"),
                           (dict(obs, lidar_max_range=np.array([np.nan])), "lidar_max_range"),
                           (dict(obs, segmentation=np.zeros((0, 96, 128), np.int32)), None)):
        assert np.all(np.isfinite(policy(broken)))  # never raises, after a good step too
        assert (policy.last_debug.safe_stop is None) if reason is None else (reason in policy.last_debug.safe_stop)
    env.close()


class Broken:
    """A user's proposer that returns ``plan`` whatever it is given."""

    def __init__(self, plan):
        self.plan = plan

    def propose(self, inputs: ProposerInput):
        return self.plan


@pytest.mark.parametrize("plan, reason", [(None, "returned NoneType"), (np.zeros((3, 3, 1)), "shape (3, 3, 1)"),
                                          (np.zeros(15), "shape (15,)"), (np.full((5, 3), np.nan), "NaN")])
def test_a_proposer_that_returns_no_waypoints_stops_the_policy_saying_so(stt_episode, plan, reason):
    env = TrackEnv(suite="stt", split="val", episodes=[stt_episode], max_steps=5)
    obs, _ = env.reset(seed=0)
    policy = TrackingPolicy("classical", stages={"proposer": Broken(plan)})
    policy.reset()
    assert np.all(policy(obs) == 0) and reason in policy.last_debug.safe_stop
    env.close()


def test_a_policy_is_built_from_a_dict_and_refuses_unknown_stage_slots():
    as_dict = {**preset("classical").to_dict(), "proposer": "pursuit"}
    assert isinstance(TrackingPolicy(as_dict).proposer, PursuitProposer)
    with pytest.raises(ValueError, match="unknown slot.*propser"):
        TrackingPolicy("classical", stages={"propser": StandStill()})
    with pytest.raises(TypeError, match="config must be"):
        TrackingPolicy(3)


def test_the_obstacle_point_count_is_set_like_a_stage_parameter():
    assert load_policy("classical", ["obstacle_points=12"]).config.obstacle_points == 12
    with pytest.raises(ValueError, match="obstacle_points"):
        load_policy("classical", ["obstacle_points=0"])


def test_a_list_of_values_needs_a_list_and_becomes_a_tuple():
    with pytest.raises(ValueError, match="PursuitConfig.sight_radii must be a list of values"):
        load_policy("oracle", ["proposer.sight_radii=5"])
    assert load_policy("oracle", ["proposer.sight_radii=[2, 3]"]).proposer.config.sight_radii == (2, 3)
    palette = registry.build("grounder", "keyword", palette=[["red", [255, 0, 0]], ["blue", [0, 0, 255]]])
    assert [name for name, _ in palette.config.palette] == ["red", "blue"]  # a list of pairs, ragged for numpy


def test_a_nested_config_takes_a_dict_or_dotted_names():
    from comatrack.planning.flow_proposer import FlowProposerConfig

    flow = load_policy("learned", ['proposer.sight={"follow_distance": 2.0}', "proposer.sight.body_sweep=true"])
    sight = flow.proposer.config.sight
    assert (sight.follow_distance, sight.body_sweep) == (2.0, True)
    assert sight.target_radius == FlowProposerConfig().sight.target_radius  # the rest of the nested config stays
    from_file = TrackingPolicy({**preset("learned").to_dict(),
                                "proposer": {"name": "flow", "params": {"sight": {"sight_radii": [1.5, 2.5]}}}})
    assert from_file.proposer.config.sight.sight_radii == (1.5, 2.5)
    later = load_policy("learned", ["proposer.sight.follow_distance=2.0", 'proposer.sight={"follow_distance": 3.0}'])
    assert later.proposer.config.sight.follow_distance == 3.0  # items apply in the order given
    with pytest.raises(ValueError, match="FlowProposerConfig.sight: unknown PursuitConfig parameter.*nope"):
        load_policy("learned", ["proposer.sight.nope=1"])
    with pytest.raises(ValueError, match="FlowProposerConfig.sight: follow_distance must be"):
        load_policy("learned", ["proposer.sight.follow_distance=-1"])
    with pytest.raises(ValueError, match="sight must be a PursuitConfig or a dict"):
        load_policy("learned", ["proposer.sight=3"])


def test_numpy_scalars_reach_the_stages_as_python_numbers():
    flow = registry.build("proposer", "flow", n_steps=np.int64(4), temperature=np.float32(0.0))
    assert type(flow.config.n_steps) is int and type(flow.config.temperature) is float
    assert flow.propose(ProposerInput((), None, np.full(8, 5.0), np.linspace(-3, 3, 8), 10.0)).shape == (N_WAYPOINTS, 3)
