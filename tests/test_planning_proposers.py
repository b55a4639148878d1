"""Pursuit and IBVS proposers, the velocity controller."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from comatrack.contract import (MAX_SPEED, CertifiedPlan, OpponentBelief, ProposerInput, RobotState, TargetBelief,
                                WaypointProposer)
from comatrack.planning.condition import ConditionConfig, condition_dim
from comatrack.planning.controller import VelocityController, VelocityControllerConfig
from comatrack.planning.flow_model import FlowModelConfig, FlowWaypointModel
from comatrack.planning.flow_proposer import FlowProposer, FlowProposerConfig
from comatrack.planning.ibvs import IBVSConfig, IBVSProposer
from comatrack.planning.pursuit import PursuitConfig, PursuitProposer
from comatrack.planning.sight import point_segment_distance, segments_blocked, wall_end_points, wall_segments
from comatrack.registry import build


def belief(x: float, y: float, vx: float = 0.0, vy: float = 0.0, box=None, view=None) -> TargetBelief:
    return TargetBelief(np.array([x, y]), np.array([vx, vy]), np.eye(4) * 0.01, True, 0, 1.0, box=box, view=view)


def make(window=(), features=None) -> ProposerInput:
    return ProposerInput(tuple(window), None, np.full(8, 5.0), np.linspace(-np.pi, np.pi, 8, endpoint=False), 10.0,
                         features or {})


def test_registry_builds_protocol_instances() -> None:
    for name in ("pursuit", "ibvs"):
        assert isinstance(build("proposer", name), WaypointProposer)


def test_pursuit_closes_in_with_limited_speed_and_faces_the_target() -> None:
    cfg = PursuitConfig(max_speed=1.0)
    plan = PursuitProposer(cfg).propose(make([belief(6.0, 0.0)]))
    steps = np.linalg.norm(np.diff(np.vstack([np.zeros(2), plan[:, :2]]), axis=0), axis=1)
    assert plan.shape == (5, 3) and np.allclose(steps, cfg.max_speed * cfg.dt)  # 3.75 m to close: full speed
    assert np.allclose(plan[:, 1], 0.0) and np.allclose(plan[:, 2], 0.0)


def test_pursuit_holds_the_follow_distance_and_backs_off() -> None:
    proposer = PursuitProposer(opponent_watch=0)
    at_distance = proposer.propose(make([belief(1.6, 0.0)]))
    assert np.allclose(at_distance, 0.0, atol=1e-9)
    too_close = proposer.propose(make([belief(1.0, 0.0)]))
    steps = np.diff(np.concatenate([[0.0], too_close[:, 0]]))
    assert steps[0] < 0 and np.all(steps <= 1e-9)  # reversing, still facing it, ...
    assert np.allclose(too_close[:, 2], 0.0) and too_close[-1, 0] == pytest.approx(1.0 - 1.6)  # ... back to 1.6 m


def test_pursuit_keeps_the_opponent_distance_while_watching_and_once_an_opponent_is_seen() -> None:
    opponent = OpponentBelief(np.array([1.0, 1.0]), np.zeros(2), np.eye(4) * 0.01, True, 0)
    alone = make([belief(2.25, 0.0)])
    duel = ProposerInput(alone.window, opponent, alone.lidar, alone.lidar_angles, alone.lidar_max_range)
    proposer = PursuitProposer(opponent_watch=2)
    # the first two steps: 2.25 m (an opponent may yet show up), then 1.6 m alone
    assert [proposer.advance(alone) for _ in range(3)] == [2.25, 2.25, 1.6]
    assert proposer.propose(alone)[-1, 0] > 0.3  # closes in to 1.6 m
    assert np.allclose(proposer.propose(duel), 0.0, atol=1e-9)  # 2.25 m with an opponent about ...
    assert np.allclose(proposer.propose(alone), 0.0, atol=1e-9)  # ... and after it went out of view
    proposer.reset()
    assert [proposer.advance(alone) for _ in range(3)] == [2.25, 2.25, 1.6]
    assert PursuitProposer(opponent_follow_distance=None).advance(duel) == 1.6


def test_pursuit_turns_toward_a_target_on_the_left_with_limited_rate() -> None:
    cfg = PursuitConfig()
    plan = PursuitProposer(cfg).propose(make([belief(0.0, 5.0)]))
    turns = np.diff(np.concatenate([[0.0], plan[:, 2]]))
    assert turns[0] > 0 and np.all(turns >= 0) and np.all(turns <= cfg.max_yaw_rate * cfg.dt + 1e-9)
    bearing = np.arctan2(5.0 - plan[-1, 1], 0.0 - plan[-1, 0])
    assert abs(plan[-1, 2] - bearing) < 1e-6  # facing the target once the turn is done
    assert plan[-1, 1] > 0.5  # moving left, toward the goal behind the target


def test_pursuit_uses_the_target_velocity_and_survives_bad_beliefs() -> None:
    still = PursuitProposer().propose(make([belief(4.0, 0.0)]))
    moving = PursuitProposer().propose(make([belief(4.0, 0.0, vx=0.0, vy=1.0)]))
    assert moving[-1, 1] > still[-1, 1] + 0.1
    nan = belief(np.nan, 0.0)
    assert np.allclose(PursuitProposer().propose(make([belief(4.0, 0.0), nan])), still)  # older finite belief
    assert np.array_equal(PursuitProposer().propose(make([nan])), np.zeros((5, 3)))
    assert np.array_equal(PursuitProposer().propose(make([])), np.zeros((5, 3)))


ANGLES = np.arange(120) * (2 * np.pi / 120)


def scan(walls: list[tuple[tuple[float, float], tuple[float, float]]], max_range: float = 8.0) -> np.ndarray:
    """Ranges (120,) of a 120-ray lidar at the origin among wall segments ``((x0, y0), (x1, y1))``."""
    ranges = np.full(len(ANGLES), max_range)
    for a, b in walls:
        a, b = np.asarray(a, float), np.asarray(b, float)
        for i, theta in enumerate(ANGLES):
            system = np.column_stack([[np.cos(theta), np.sin(theta)], a - b])
            if abs(np.linalg.det(system)) > 1e-9:
                t, u = np.linalg.solve(system, a)
                if t > 0 and 0 <= u <= 1:
                    ranges[i] = min(ranges[i], t)
    return ranges


def test_walls_join_neighbouring_returns_and_block_sight_between_rays() -> None:
    ranges = scan([((1.0, -3.0), (1.0, 0.3))])
    walls = wall_segments(ranges, ANGLES, 8.0)
    assert len(walls) > 5 and np.allclose(walls[..., 0], 1.0)  # every segment lies on the wall x = 1
    # a ray between two lidar rays, through the wall: blocked by the joined segments, not by single points
    assert segments_blocked(np.zeros((1, 2)), np.array([[2.5, 0.05]]), walls)[0]
    assert not segments_blocked(np.zeros((1, 2)), np.array([[0.5, 2.0]]), walls)[0]
    # the target's own returns are not a wall
    body = scan([((2.0, -0.2), (2.0, 0.2))])
    assert len(wall_segments(body, ANGLES, 8.0, ignore=np.array([2.0, 0.0]), ignore_radius=0.45)) == 0


def test_walls_leave_out_the_returns_along_an_ignored_segment() -> None:
    body = scan([((2.0, -0.2), (2.0, 0.2))])
    # the body at x = 2 is 1 m from the point (3, 0) but 0 m from the segment (2, 0) -> (3, 0)
    assert len(wall_segments(body, ANGLES, 8.0, ignore=np.array([3.0, 0.0]), ignore_radius=0.45)) > 0
    assert len(wall_segments(body, ANGLES, 8.0, ignore=np.array([[2.0, 0.0], [3.0, 0.0]]), ignore_radius=0.45)) == 0
    with pytest.raises(ValueError, match="ignore"):
        wall_segments(body, ANGLES, 8.0, ignore=np.zeros(3), ignore_radius=0.45)


def test_with_the_body_sweep_a_target_walking_away_does_not_hide_where_it_walks_to() -> None:
    # a target at 2 m walking straight away at 1 m/s: predicted 1 s ahead at 3 m, behind its own body
    body = scan([((1.8, -0.2), (1.8, 0.2))])
    walking = ProposerInput((belief(2.0, 0.0, vx=1.0),), None, body, ANGLES, 8.0)
    sweep = PursuitProposer(body_sweep=True)
    assert sweep.sight_plan(walking) is None
    assert np.allclose(sweep.propose(walking), PursuitProposer(seek_sight=False).propose(walking))
    assert PursuitProposer().sight_plan(walking) is not None  # without it: a viewpoint beside its path
    # someone else standing there still hides it
    other = scan([((1.8, -0.2), (1.8, 0.2)), ((2.5, -0.2), (2.5, 0.2))])
    assert sweep.sight_plan(ProposerInput((belief(3.5, 0.0),), None, other, ANGLES, 8.0)) is not None


def test_wall_end_points_hold_every_end_point_and_list_a_chains_joints_once() -> None:
    walls = wall_segments(scan([((1.0, -3.0), (1.0, 0.3)), ((3.0, 1.0), (5.0, 1.0))]), ANGLES, 8.0)
    points = wall_end_points(walls)
    assert {tuple(p) for p in points} == {tuple(p) for p in walls.reshape(-1, 2)}
    assert len(points) == len(np.unique(walls.reshape(-1, 2), axis=0))  # chains: each joint once
    # the clearance test: a segment passing 0.1 m from a wall's end point, no wall crossed
    end = walls[np.argmax(walls[:, 1, 1]), 1]  # the upper end of the wall at x = 1
    start, stop = end + np.array([-0.1, 0.5]), end + np.array([-0.1, -0.5])
    assert np.isclose(point_segment_distance(end[None], start[None], stop[None])[0, 0], 0.1)
    assert segments_blocked(start[None], stop[None], walls, clearance=0.15)[0]
    assert not segments_blocked(start[None], stop[None], walls, clearance=0.05)[0]


def test_pursuit_heads_for_a_view_past_the_wall_that_hides_the_target() -> None:
    # a wall at x = 1 from y = -3 to y = 0.3 hides a target at (2.5, 0); the way round is to the left (y > 0)
    hidden = belief(2.5, 0.0)
    inputs = ProposerInput((hidden,), None, scan([((1.0, -3.0), (1.0, 0.3))]), ANGLES, 8.0)
    plain = PursuitProposer(seek_sight=False).propose(inputs)
    assert np.allclose(plain[:, 1], 0.0)  # holds 2.25 m behind it, through the wall
    plan = PursuitProposer().propose(inputs)
    assert plan[-1, 1] > 0.5 and plan[-1, 0] < 1.0  # steps left toward the wall's free end, this side of it
    assert plan[-1, 2] < 0  # still turned toward the target (to its right)
    walls = wall_segments(inputs.lidar, ANGLES, 8.0)
    goal = plan[-1, :2]
    assert not segments_blocked(np.zeros((1, 2)), goal[None], walls, 0.35)[0]  # the path there is clear
    assert not segments_blocked(goal[None], np.array([[2.05, 0.0]]), walls)[0]  # and sees the target
    # a viewpoint on the ring nearest the distance kept is preferred: 3 m out when 3 m is kept
    far = PursuitProposer(follow_distance=3.0, opponent_watch=0).propose(inputs)[-1, :2]
    assert np.linalg.norm(far - goal) > 0.5 and far[0] < goal[0]


def test_pursuit_with_a_clear_view_ignores_the_walls() -> None:
    # the same wall, but the target stands in front of it: the plain pursuit plan comes back
    inputs = ProposerInput((belief(3.0, 2.0),), None, scan([((1.0, -3.0), (1.0, 0.3))]), ANGLES, 8.0)
    assert np.allclose(PursuitProposer().propose(inputs), PursuitProposer(seek_sight=False).propose(inputs))
    empty = ProposerInput((belief(3.0, 0.0),), None, np.zeros(0), np.zeros(0), 8.0)
    assert np.allclose(PursuitProposer().propose(empty), PursuitProposer(seek_sight=False).propose(empty))


def test_flow_defers_to_the_pursuit_viewpoint_only_while_walls_hide_the_target() -> None:
    condition = ConditionConfig(window=2, lidar_bins=8)
    torch.manual_seed(0)
    model = FlowWaypointModel(FlowModelConfig(cond_dim=condition_dim(condition), hidden=16, depth=1,
                                              time_features=4, cond_features=4))
    wall = scan([((1.0, -3.0), (1.0, 0.3))])
    hidden = ProposerInput((belief(2.5, 0.0),), None, wall, ANGLES, 8.0)
    seen = ProposerInput((belief(3.0, 2.0),), None, wall, ANGLES, 8.0)
    sighted = FlowProposer(FlowProposerConfig(n_steps=3, condition=condition), model=model)
    blind = FlowProposer(FlowProposerConfig(n_steps=3, condition=condition, seek_sight=False), model=model)
    plans = sighted.propose_batch([hidden, seen])
    assert sighted.last_deferred.tolist() == [True, False]
    assert np.allclose(plans[0], PursuitProposer().propose(hidden))  # the viewpoint plan past the wall
    assert np.allclose(plans[1], blind.propose(seen)) and not np.allclose(plans[0], blind.propose(hidden))
    assert not blind.last_deferred.any()
    # GRPO's sampler always samples the flow, hidden target or not
    assert sighted.propose_stochastic([hidden], noise_std=0.1).waypoints.shape == (1, 5, 3)
    with pytest.raises(ValueError, match="PursuitConfig"):
        FlowProposerConfig(sight={"follow_distance": 2.0})
    # the viewpoint ranking's per-episode state starts afresh with the proposer's
    watching = FlowProposer(FlowProposerConfig(n_steps=3, condition=condition, sight=PursuitConfig()), model=model)
    opponent = OpponentBelief(np.array([1.0, 1.0]), np.zeros(2), np.eye(4) * 0.01, True, 0)
    watching.propose(ProposerInput(hidden.window, opponent, wall, ANGLES, 8.0))
    assert watching._sight.opponent_seen
    watching.reset()
    assert not watching._sight.opponent_seen and watching._sight.steps == 0


def test_ibvs_servo_signs() -> None:
    proposer = IBVSProposer(IBVSConfig(desired_height=0.4))
    size = {"image_size": (640, 480)}
    centred = proposer.command(make(features={**size, "box": [300, 100, 340, 292], "view": "front"}))  # h = 0.4
    assert np.allclose(centred, 0.0, atol=1e-9)
    right_small = proposer.command(make(features={**size, "box": [500, 200, 540, 296], "view": "front"}))
    assert right_small[0] > 0 and right_small[2] < 0  # far (small box) and to the right
    big = proposer.command(make(features={**size, "box": [200, 0, 440, 480]}))
    assert big[0] < 0 and big[0] >= -0.5 * proposer.config.max_speed
    side = proposer.command(make([belief(0.0, 2.0, box=np.array([0, 0, 10, 10.0]), view="left")]))
    assert side[2] == proposer.config.max_yaw_rate
    plan = proposer.propose(make(features={**size, "box": [500, 200, 540, 296]}))
    assert plan.shape == (5, 3) and plan[-1, 2] < 0 and plan[-1, 0] > 0


def test_ibvs_without_box_turns_to_the_belief_or_stands_still() -> None:
    proposer = IBVSProposer()
    turn = proposer.command(make([belief(0.0, -3.0)]))
    assert turn[0] == 0 and turn[2] < 0
    assert np.array_equal(proposer.propose(make([])), np.zeros((5, 3)))
    assert np.array_equal(proposer.propose(make([belief(np.nan, 1.0)])), np.zeros((5, 3)))


@pytest.mark.parametrize("factory,field,value", [
    (PursuitConfig, "max_speed", 0.0), (PursuitConfig, "horizon", 0), (PursuitConfig, "follow_distance", -1.0),
    (PursuitConfig, "opponent_follow_distance", -1.0), (PursuitConfig, "opponent_watch", -1),
    (PursuitConfig, "sight_radii", ()), (PursuitConfig, "sight_radii", (1.0, -2.0)),
    (PursuitConfig, "sight_bearings", 0),
    (PursuitConfig, "path_clearance", -0.1),
    (IBVSConfig, "desired_height", 1.5), (IBVSConfig, "gain_yaw", -1.0), (IBVSConfig, "image_size", (0, 480)),
    (VelocityControllerConfig, "max_speed", (1.0, 0.0, 1.0)), (VelocityControllerConfig, "control_dt", 0.0),
])
def test_configs_reject_invalid_parameters(factory, field: str, value) -> None:
    with pytest.raises(ValueError, match=field):
        factory(**{field: value})


def test_controller_normalises_clips_and_rate_limits() -> None:
    plan = CertifiedPlan(np.array([[1.0, -0.5, 4.0]] + [[0.0, 0.0, 0.0]] * 4), np.zeros((5, 3)), True)
    action = VelocityController().command(plan, RobotState(np.zeros(3)))
    assert np.allclose(action, [1.0 / MAX_SPEED[0], -0.5 / MAX_SPEED[1], 1.0])
    limited = VelocityController(VelocityControllerConfig(rate_limit=True)).command(plan, RobotState(np.zeros(3)))
    assert np.allclose(limited, [0.4 / MAX_SPEED[0], -0.4 / MAX_SPEED[1], 0.8 / MAX_SPEED[2]])
    broken = CertifiedPlan(np.full((5, 3), np.nan), np.zeros((5, 3)), False)
    assert np.array_equal(VelocityController().command(broken, RobotState(np.zeros(3))), np.zeros(3))
