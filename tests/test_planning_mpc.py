"""MPC safety filter: OSQP vs ipopt, keep-out guarantee, fallback chain, minimal invasiveness."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from comatrack.contract import (
    MAX_ACCEL, MAX_SPEED, ROBOT_RADIUS, CertifiedPlan, Controller, Obstacles, OpponentBelief, RobotState, SafetyFilter,
    TargetBelief,
)
from comatrack.planning.kinematics import (
    brake_velocities, casadi_step, lidar_points, rollout, shift_velocities, waypoints_to_velocities,
)
from comatrack.planning.mpc import MPCConfig, MPCSafetyFilter, detour_waypoints, predicted_opponent
from comatrack.planning.mpc_reference import IpoptReference
from comatrack.planning.passthrough import PassthroughFilter
from comatrack.registry import build, names

VMAX = np.array(MAX_SPEED)
CFG = MPCConfig()


@pytest.fixture(scope="module")
def mpc() -> MPCSafetyFilter:
    return MPCSafetyFilter(CFG)


@pytest.fixture(scope="module")
def reference() -> IpoptReference:
    return IpoptReference(CFG)


def conflict_instance(rng: np.random.Generator, n_points: int = 0):
    """A smooth proposal and an opponent placed (with noise) where the proposal will be at some step."""
    v = np.array([rng.uniform(0.0, 1.8), rng.uniform(-0.5, 0.5), rng.uniform(-1.0, 1.0)])
    u = np.clip(v + np.cumsum(rng.normal(0.0, 0.3, (5, 3)), axis=0), -VMAX, VMAX)
    waypoints = rollout(u)
    k = int(rng.integers(1, 6))
    opp_vel = rng.uniform(-1.0, 1.0, 2)
    opp_pos = waypoints[k - 1, :2] + rng.normal(0.0, 0.2, 2) - opp_vel * 0.2 * k
    opponent = OpponentBelief(opp_pos, opp_vel, np.diag(rng.uniform(0.0, 0.02, 4)), True, 0)
    points = rng.uniform(-4.0, 4.0, (n_points, 2))
    return waypoints, RobotState(v), Obstacles(opponent, points)


def braking_stop(opponent: OpponentBelief, t: np.ndarray, decel: float) -> np.ndarray:
    """Where the opponent is at times ``t`` (K,) s if it brakes now at ``decel`` m/s^2 (K, 2), written out
    again from the kinematics: s(t) = v t - a t^2 / 2 until it stands."""
    v = np.asarray(opponent.velocity, float)[:2]
    speed = np.linalg.norm(v)
    if decel == 0 or speed == 0:
        return opponent.position + t[:, None] * v
    moved = np.where(t < speed / decel, speed * t - 0.5 * decel * t**2, speed**2 / (2 * decel))
    return opponent.position + moved[:, None] * v / speed


def opponent_clearance(velocities: np.ndarray, opponent: OpponentBelief, config: MPCConfig) -> np.ndarray:
    """Independent check: distance of the rolled-out plan to the predicted opponent, minus the safety radius
    (capped at the opponent's current distance, never below contact), the smaller of its two hypotheses:
    at constant velocity and braking now at ``opponent_braking``."""
    t = np.arange(1, 6) * config.dt
    poses = np.zeros((6, 3))
    for k in range(5):  # Euler-midpoint model written out again
        vx, vy, wz = velocities[k]
        heading = poses[k, 2] + 0.5 * config.dt * wz
        poses[k + 1, 0] = poses[k, 0] + config.dt * (np.cos(heading) * vx - np.sin(heading) * vy)
        poses[k + 1, 1] = poses[k, 1] + config.dt * (np.sin(heading) * vx + np.cos(heading) * vy)
        poses[k + 1, 2] = poses[k, 2] + config.dt * wz
    centres = opponent.position + t[:, None] * opponent.velocity
    cov = opponent.covariance
    std = np.array([np.sqrt(np.linalg.eigvalsh(cov[:2, :2] + ti * (cov[:2, 2:] + cov[2:, :2]) + ti**2 * cov[2:, 2:])[-1])
                    for ti in t])
    radius = opponent.radius + config.robot_radius + config.margin + np.minimum(config.covariance_scale * std,
                                                                                config.max_inflation)
    # an opponent already nearer (not touching): no nearer than it is now
    radius = np.maximum(np.minimum(radius, np.linalg.norm(opponent.position)), opponent.radius + config.robot_radius)
    stops = braking_stop(opponent, t, config.opponent_braking)
    return np.minimum(np.linalg.norm(poses[1:, :2] - centres, axis=1),
                      np.linalg.norm(poses[1:, :2] - stops, axis=1)) - radius


def test_registry_names_and_protocols() -> None:
    assert {"mpc", "none"} <= set(names("safety"))
    assert isinstance(build("safety", "mpc"), MPCSafetyFilter)
    assert isinstance(build("safety", "mpc"), SafetyFilter) and isinstance(build("safety", "none"), SafetyFilter)
    assert "velocity" in names("controller") and isinstance(build("controller", "velocity"), Controller)


@pytest.mark.slow
def test_benchmark_runs_with_a_tiny_budget() -> None:
    spec = importlib.util.spec_from_file_location("planning_benchmark", Path(__file__).parents[1] / "benchmarks" / "planning.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    result = module.run(episodes=1, steps=10, random=5, repeats=3)
    assert len(result["certify"]) == 10 and result["closed_loop"]["agree"] == 10
    assert set(result["flow"]) == {(5, 1), (5, 16), (10, 1), (10, 16), "propose"}


def test_casadi_model_matches_numpy_rollout_and_inverse() -> None:
    rng = np.random.default_rng(0)
    step = casadi_step(0.2)
    u = rng.uniform(-1, 1, (5, 3)) * VMAX
    x = np.zeros(3)
    for k in range(5):
        x = np.asarray(step(x, u[k])).ravel()
    assert np.allclose(x, rollout(u, wrap=False)[-1], atol=1e-12)
    assert np.allclose(waypoints_to_velocities(rollout(u)), u, atol=1e-9)


def test_shift_brake_and_lidar_helpers() -> None:
    u = np.array([[1.0, 0, 0], [2.0, 0, 0], [2.0, 0, 0], [0.0, 0, 0], [0.0, 0, 0]])
    assert np.allclose(shift_velocities(u, 0.1, 0.2)[:, 0], [1.5, 2.0, 1.0, 0.0, 0.0])
    brake = brake_velocities(np.array([1.0, -0.5, 2.0]), 5, 0.2)
    assert np.allclose(brake[0], [1.0 - 0.8, 0.0, 2.0 - 1.6]) and np.all(brake[2:] == 0)
    pts = lidar_points(np.array([1.0, 5.0, np.nan]), np.array([0.0, np.pi / 2, 1.0]), max_range=5.0)
    assert np.allclose(pts, [[1.0, 0.0]])


@pytest.mark.parametrize("n_points", [0, 30])
def test_osqp_matches_ipopt_on_random_instances(mpc: MPCSafetyFilter, reference: IpoptReference, n_points: int) -> None:
    rng = np.random.default_rng(10 + n_points)
    solved = moved = 0
    for _ in range(40):
        waypoints, state, obstacles = conflict_instance(rng, n_points)
        lin = mpc.linearize(waypoints, state, obstacles)
        ours = mpc.solve_qp(lin)
        u_ref, x_ref, s_ref, ok = reference.solve(lin)
        assert ok == (ours.status == "solved")  # both find the same instances infeasible
        if not ok:
            continue
        solved += 1
        assert np.max(np.abs(ours.u - u_ref)) < 1e-3
        assert np.max(np.abs(ours.x - x_ref)) < 1e-3
        assert np.max(np.abs(ours.slack - s_ref)) < 1e-3
        moved += np.max(np.abs(ours.u - lin.u_bar)) > 1e-2
    assert solved >= 10 and moved >= 8  # keep-out constraints were active, not a copy of the proposal


def test_compiled_osqp_path_gives_the_wrapper_answers() -> None:
    """The filter drives OSQP's compiled solver directly; the public wrapper gives the same QP answers."""
    compiled, wrapped = MPCSafetyFilter(), MPCSafetyFilter()
    assert compiled._osqp.core is not None  # the installed osqp exposes it: the fast path is the one tested
    wrapped._osqp.core = None
    rng = np.random.default_rng(4)
    statuses = set()
    for _ in range(30):
        lin = compiled.linearize(*conflict_instance(rng, 20))
        ours, theirs = compiled.solve_qp(lin), wrapped.solve_qp(lin)
        statuses.add(ours.status)
        assert ours.status == theirs.status and ours.iterations == theirs.iterations
        assert np.array_equal(ours.u, theirs.u, equal_nan=True) and np.array_equal(ours.slack, theirs.slack, equal_nan=True)
    assert "solved" in statuses and len(statuses) >= 2  # feasible and infeasible instances both compared


def test_certified_plan_keeps_radius_whenever_feasible(mpc: MPCSafetyFilter, reference: IpoptReference) -> None:
    rng = np.random.default_rng(3)
    feasible = feasible_certified = certified = 0
    for _ in range(60):
        waypoints, state, obstacles = conflict_instance(rng)
        mpc.reset()
        plan = mpc.certify(waypoints, state, obstacles)
        # feasibility of the first QP, decided by the independent solver
        _, _, _, ok = reference.solve(mpc.linearize(waypoints, state, obstacles))
        feasible += ok
        feasible_certified += ok and plan.success
        if plan.success:
            certified += 1
            assert plan.source == "qp"
            assert np.min(opponent_clearance(plan.velocities, obstacles.opponent, CFG)) >= -CFG.clearance_tolerance
            assert np.all(np.abs(plan.velocities) <= VMAX + 1e-9)
            steps = np.diff(np.vstack([state.velocity, plan.velocities]), axis=0)
            assert np.all(np.abs(steps) <= np.array(MAX_ACCEL) * CFG.dt + 1e-6)
            assert np.allclose(plan.waypoints, rollout(plan.velocities), atol=1e-9)
        else:
            assert plan.source in ("previous", "brake")
    # the SQP could lose a feasible instance to linearisation error (it would fall back, never certify
    # an unsafe plan); on these adversarial instances that is rare (about 1 in 100 on other seeds)
    assert feasible >= 20 and feasible_certified >= 0.95 * feasible


def test_keeps_clear_of_lidar_points(mpc: MPCSafetyFilter) -> None:
    # a wall across the path at x = 1.5 m: the straight 2 m/s proposal would run through it
    wall = np.column_stack([np.full(31, 1.5), np.linspace(-1.5, 1.5, 31)])
    proposal = rollout(np.tile([2.0, 0.0, 0.0], (5, 1)))
    mpc.reset()
    plan = mpc.certify(proposal, RobotState(np.array([2.0, 0.0, 0.0])), Obstacles(None, wall))
    assert plan.success
    dist = np.min(np.linalg.norm(plan.waypoints[:, None, :2] - wall[None], axis=2), axis=1)
    assert np.all(dist >= ROBOT_RADIUS + CFG.margin - CFG.clearance_tolerance)
    assert plan.waypoints[-1, 0] <= 1.5 - ROBOT_RADIUS - CFG.margin + CFG.clearance_tolerance


@pytest.mark.parametrize("start,speed", [(2.0, 1.5), (0.8, 0.5)])
def test_keeps_the_following_distance_to_the_target(mpc: MPCSafetyFilter, start: float, speed: float) -> None:
    """A proposal that drives into a standing target: the certified plan stops ``target_distance`` short
    of it (or, already nearer, comes no closer), where without the target only the contact radius of its
    lidar returns would stop it."""
    target = TargetBelief(np.array([start, 0.0]), np.zeros(2), np.eye(4) * 0.01, True, 0, 0.9)
    body = target.position + 0.2 * np.column_stack([np.cos(np.linspace(2, 4.3, 9)), np.sin(np.linspace(2, 4.3, 9))])
    proposal = rollout(np.tile([speed, 0.0, 0.0], (5, 1)))
    state = RobotState(np.array([speed, 0.0, 0.0]))
    mpc.reset()
    plan = mpc.certify(proposal, state, Obstacles(None, body, target))
    assert plan.success and plan.source == "qp"
    limit = min(CFG.target_distance, start)
    assert np.all(np.linalg.norm(plan.waypoints[:, :2] - target.position, axis=1) >= limit - CFG.clearance_tolerance)
    mpc.reset()
    unaware = mpc.certify(proposal, state, Obstacles(None, body))
    assert np.min(np.linalg.norm(unaware.waypoints[:, :2] - target.position, axis=1)) < limit - 0.1
    off = MPCSafetyFilter(MPCConfig(target_distance=0.0)).certify(proposal, state, Obstacles(None, body, target))
    np.testing.assert_allclose(off.velocities, unaware.velocities, atol=1e-6)


def test_standing_opponent_inside_the_margin_is_passed_not_braked_for(mpc: MPCSafetyFilter) -> None:
    """A standing robot 0.72 m to the left, inside the keep-out radius (contact 0.6 m, plus margin and
    inflation) but not touching: the plan may go on as long as it comes no nearer (braking there never
    ends, duel-static test episode 40); nearer than contact distance, the plan moves off to it."""
    proposal = rollout(np.tile([1.0, 0.0, 0.0], (5, 1)))
    state = RobotState(np.array([0.5, 0.0, 0.0]))
    beside = OpponentBelief(np.array([0.0, 0.72]), np.zeros(2), np.eye(4) * 0.01, True, 0)
    mpc.reset()
    plan = mpc.certify(proposal, state, Obstacles(beside, None))
    assert plan.success and plan.source == "qp"
    assert np.all(np.linalg.norm(plan.waypoints[:, :2] - beside.position, axis=1) >= 0.72 - CFG.clearance_tolerance)
    assert plan.waypoints[-1, 0] > 0.3  # it moved on past the robot
    closer = OpponentBelief(np.array([0.0, 0.55]), np.zeros(2), np.eye(4) * 0.01, True, 0)
    mpc.reset()
    away = mpc.certify(proposal, state, Obstacles(closer, None))
    assert np.all(np.linalg.norm(away.waypoints[:, :2] - closer.position, axis=1)
                  >= closer.radius + CFG.robot_radius - CFG.clearance_tolerance)  # nearer than contact: it moves off


def test_squeezed_between_an_opponent_and_a_wall_it_falls_in_behind_instead_of_braking() -> None:
    """Duel-competitive test episode 94, step 25: the opponent 0.8 m to the right drifts left toward a wall
    corner 0.8 m to the left. Linearised at the proposal (beside the opponent) the QP is infeasible; from
    the braking plan the SQP certifies a plan that drops behind the opponent and keeps clear of both. (At
    constant velocity, ``opponent_braking=0``, as the restart was made for; with the disc that also covers
    the opponent braking, the restart's certified plan turns aside and gets 0.1 m on.)"""
    state = RobotState(np.array([0.94, 0.3, -0.12]))
    proposal = np.array([[0.29, 0.09, -0.03], [0.58, 0.17, -0.06], [0.86, 0.26, -0.09], [1.15, 0.34, -0.12],
                         [1.44, 0.43, -0.14]])
    opponent = OpponentBelief(np.array([0.35, -0.72]), np.array([1.0, 0.38]), np.diag([9e-4, 1.2e-3, 0.01, 0.01]),
                              True, 0)
    side = np.column_stack([np.linspace(0.03, 0.6, 16), np.linspace(-0.57, -0.54, 16)])  # the opponent's flank
    corner = np.column_stack([np.linspace(0.62, 0.41, 8), np.linspace(0.55, 0.8, 8)])
    obstacles = Obstacles(opponent, np.vstack([side, corner]))
    steady = MPCConfig(opponent_braking=0.0)
    plain = MPCSafetyFilter(MPCConfig(brake_restart=False, opponent_braking=0.0))
    assert plain.certify(proposal, state, obstacles).source in ("brake", "previous")
    mpc = MPCSafetyFilter(steady)
    plan = mpc.certify(proposal, state, obstacles)
    assert plan.success and plan.source == "qp" and "restart" in mpc.last_info
    assert np.min(opponent_clearance(plan.velocities, opponent, steady)) >= -CFG.clearance_tolerance
    dist = np.linalg.norm(plan.waypoints[:, None, :2] - corner[None], axis=-1)
    assert np.all(dist >= ROBOT_RADIUS + CFG.margin - CFG.clearance_tolerance)
    assert plan.waypoints[-1, 0] < opponent.position[0] + 5 * CFG.dt * opponent.velocity[0]  # behind it
    assert plan.waypoints[-1, 0] > 0.2  # but still moving on
    mpc = MPCSafetyFilter(CFG)  # the default's braking disc: a plan clear of both hypotheses and the corner
    plan = mpc.certify(proposal, state, obstacles)
    assert plan.success and plan.source == "qp" and "restart" in mpc.last_info
    assert np.min(opponent_clearance(plan.velocities, opponent, CFG)) >= -CFG.clearance_tolerance
    dist = np.linalg.norm(plan.waypoints[:, None, :2] - corner[None], axis=-1)
    assert np.all(dist >= ROBOT_RADIUS + CFG.margin - CFG.clearance_tolerance)


def test_detour_waypoints_move_only_the_waypoints_inside_the_disc_to_its_edge() -> None:
    waypoints = rollout(np.tile([1.5, 0.0, 0.0], (5, 1)))
    centres, radii = np.tile([0.9, 0.1], (5, 1)), np.full(5, 0.7)
    for side in (1.0, -1.0):
        bent = detour_waypoints(waypoints, centres, radii, side)
        inside = np.linalg.norm(waypoints[:, :2] - centres, axis=1) < radii
        np.testing.assert_allclose(np.linalg.norm(bent[inside, :2] - centres[inside], axis=1), radii[inside])
        assert np.all(side * (bent[inside, 1] - centres[inside, 1]) > 0)  # on that side of the heading (+x)
        np.testing.assert_array_equal(bent[~inside], waypoints[~inside])
        np.testing.assert_array_equal(bent[:, [0, 2]], waypoints[:, [0, 2]])  # sideways only
    assert detour_waypoints(waypoints, centres + [0.0, 3.0], radii, 1.0) is None


def test_detour_restart_passes_an_opponent_the_local_plan_stops_behind() -> None:
    """Duel-competitive val episode 2, step 206 (inputs rounded): the opponent cuts in 0.7 m ahead, a wall
    0.6 m behind. Linearised at the proposal, through the opponent, the SQP settles on a plan that turns
    away and covers 0.9 m; from the proposal bent round its left it follows the proposal's heading 1.2 m
    (at constant velocity, ``opponent_braking=0``, as the detour was made for)."""
    proposal = np.array([[0.32, -0.02, -0.3], [0.74, -0.02, -0.28], [1.13, -0.12, -0.31], [1.4, -0.22, -0.39],
                         [1.56, -0.36, -0.29]])
    state = RobotState(np.array([0.9, 0.34, 1.06]))
    opponent = OpponentBelief(np.array([0.71, -0.2]), np.array([1.28, 0.93]),
                              np.diag([0.002, 0.004, 0.065, 0.082]), True, 0)
    x = [0.6, 0.59, 0.61, 0.59, 0.61, 0.58, 0.58, -0.6, 0.57, 0.56, -0.62, -0.61, 0.56, -0.63, -0.64, -0.7, -0.65,
         -0.67, -0.78, -0.69, -0.71, -0.9, -0.74, -0.77]
    y = [-0.09, -0.13, -0.06, -0.16, -0.03, -0.19, -0.22, 0.16, -0.25, -0.29, 0.13, 0.2, -0.32, 0.24, 0.28, 0.11,
         0.33, 0.39, 0.08, 0.45, 0.52, 0.05, 0.6, 0.69]
    obstacles = Obstacles(opponent, np.column_stack([x, y]))
    local = MPCSafetyFilter(MPCConfig(opponent_braking=0.0)).certify(proposal, state, obstacles)
    config = MPCConfig(detour_correction=0.5, opponent_braking=0.0)
    mpc = MPCSafetyFilter(config)
    plan = mpc.certify(proposal, state, obstacles)
    assert local.success and np.linalg.norm(local.waypoints[-1, :2]) < 1.0
    assert plan.success and mpc.last_info["detour"] == 1.0 and plan.correction < local.correction
    assert plan.waypoints[-1, 0] > 1.1
    assert np.min(opponent_clearance(plan.velocities, opponent, config)) >= -config.clearance_tolerance
    dist = np.linalg.norm(plan.waypoints[:, None, :2] - obstacles.points[None], axis=-1)
    assert np.all(dist >= ROBOT_RADIUS + config.margin - config.clearance_tolerance)


def test_safe_plan_is_returned_unchanged(mpc: MPCSafetyFilter) -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        v = rng.uniform(-0.5, 0.5, 3) * VMAX
        u = np.clip(v + np.cumsum(rng.uniform(-0.1, 0.1, (5, 3)), axis=0) * VMAX, -VMAX, VMAX)
        proposal = rollout(u)
        far = OpponentBelief(np.array([6.0, 6.0]), np.zeros(2), np.eye(4) * 0.01, True, 0)
        points = np.array([[-5.0, 5.0], [5.0, -5.5]])
        mpc.reset()
        plan = mpc.certify(proposal, RobotState(v), Obstacles(far, points))
        assert plan.success and plan.source == "qp"
        assert np.allclose(plan.velocities, u, atol=1e-5)
        assert np.allclose(plan.waypoints, proposal, atol=1e-5)
        assert plan.correction < 1e-4 and plan.slack < 1e-6


def test_curved_plan_around_a_pillar_is_left_alone(mpc: MPCSafetyFilter) -> None:
    # a tight left arc (radius 0.5 m) around a pillar at its centre: 0.5 m from every waypoint, so safe,
    # although the straight line from the start to the last waypoint passes 0.27 m from the pillar
    u = np.tile([1.0, 0.0, 2.0], (5, 1))
    proposal = rollout(u)
    pillar = np.array([[0.0, 0.5]])
    mpc.reset()
    plan = mpc.certify(proposal, RobotState(u[0]), Obstacles(None, pillar))
    assert plan.success and np.allclose(plan.velocities, u, atol=1e-5)


def _head_on():
    """Robot at full speed toward an opponent 0.8 m ahead coming at it: no plan keeps the radius."""
    state = RobotState(np.array([2.0, 0.0, 0.0]))
    proposal = rollout(np.tile([2.0, 0.0, 0.0], (5, 1)))
    opponent = OpponentBelief(np.array([0.8, 0.0]), np.array([-1.5, 0.0]), np.eye(4) * 1e-4, True, 0)
    return proposal, state, Obstacles(opponent, np.zeros((0, 2)))


def test_infeasible_instance_brakes_without_success(mpc: MPCSafetyFilter) -> None:
    mpc.reset()
    plan = mpc.certify(*_head_on())
    assert not plan.success and plan.source == "brake"
    assert "infeasible" in mpc.last_info["reason"]
    assert np.allclose(plan.velocities, brake_velocities(np.array([2.0, 0, 0]), 5, 0.2))


def test_fallback_uses_previous_plan_when_still_clear(mpc: MPCSafetyFilter) -> None:
    mpc.reset()
    state = RobotState(np.array([1.0, 0.0, 0.0]))
    first = mpc.certify(rollout(np.tile([1.0, 0.0, 0.2], (5, 1))), state, Obstacles(None, np.zeros((0, 2))))
    assert first.success
    bad = np.full((5, 3), np.nan)  # the proposer produced garbage: the QP cannot even be posed
    plan = mpc.certify(bad, state, Obstacles(None, np.zeros((0, 2))))
    assert not plan.success and plan.source == "previous"
    assert np.allclose(plan.velocities, shift_velocities(first.velocities, CFG.replan_dt, CFG.dt))


def test_a_robot_velocity_of_the_wrong_shape_brakes_and_says_why(mpc: MPCSafetyFilter) -> None:
    mpc.reset()
    forward = rollout(np.tile([1.0, 0.0, 0.0], (5, 1)))
    plan = mpc.certify(forward, RobotState(np.zeros(2)), Obstacles(None, np.zeros((0, 2))))
    assert not plan.success and plan.source == "brake" and np.all(np.isfinite(plan.velocities))
    assert "shape (3,)" in mpc.last_info["reason"]


def test_a_target_inside_the_robot_does_not_push_it_back(mpc: MPCSafetyFilter) -> None:
    mpc.reset()
    forward = rollout(np.tile([0.8, 0.0, 0.0], (5, 1)))
    at_robot = TargetBelief(np.zeros(2), np.zeros(2), np.eye(4) * 0.01, True, 0, 1.0)
    plan = mpc.certify(forward, RobotState(np.array([0.8, 0.0, 0.0])), Obstacles(None, np.zeros((0, 2)), at_robot))
    assert plan.success and np.allclose(plan.velocities, waypoints_to_velocities(forward, CFG.dt))


def test_previous_plan_rejected_when_no_longer_clear(mpc: MPCSafetyFilter) -> None:
    mpc.reset()
    state = RobotState(np.array([1.0, 0.0, 0.0]))
    mpc.certify(rollout(np.tile([1.0, 0.0, 0.0], (5, 1))), state, Obstacles(None, np.zeros((0, 2))))
    blocker = OpponentBelief(np.array([0.5, 0.0]), np.zeros(2), np.eye(4) * 1e-4, True, 0)
    plan = mpc.certify(np.full((5, 3), np.nan), state, Obstacles(blocker, np.zeros((0, 2))))
    assert plan.source == "brake" and not plan.success


@pytest.mark.parametrize("case", ["nan_state", "bad_shape", "nan_opponent", "nan_target", "nan_points", "none_points"])
def test_never_raises_on_bad_input(mpc: MPCSafetyFilter, case: str) -> None:
    proposal = rollout(np.tile([1.0, 0.0, 0.0], (5, 1)))
    state = RobotState(np.array([1.0, 0.0, 0.0]))
    obstacles = Obstacles(None, np.zeros((0, 2)))
    if case == "nan_state":
        state = RobotState(np.array([np.nan, 0.0, 0.0]))
    elif case == "bad_shape":
        proposal = np.zeros((3, 2))
    elif case == "nan_opponent":
        obstacles = Obstacles(OpponentBelief(np.array([np.nan, 1.0]), np.zeros(2), np.eye(4), True, 0), np.zeros((0, 2)))
    elif case == "nan_target":
        target = TargetBelief(np.array([2.0, 0.0]), np.array([np.nan, 0.0]), np.eye(4), True, 0, 0.9)
        obstacles = Obstacles(None, np.zeros((0, 2)), target)
    elif case == "nan_points":
        obstacles = Obstacles(None, np.array([[np.nan, 1.0], [5.0, 5.0]]))
    else:
        obstacles = Obstacles(None, None)  # type: ignore[arg-type]
    mpc.reset()
    plan = mpc.certify(proposal, state, obstacles)
    assert isinstance(plan, CertifiedPlan) and np.all(np.isfinite(plan.velocities))
    if case in ("nan_points", "none_points"):
        assert plan.success  # unusable points are dropped, the rest is certified
    else:
        assert not plan.success and plan.source == "brake"


@pytest.mark.parametrize("field,value", [("horizon", 0), ("dt", -0.1), ("margin", -1.0), ("max_speed", (1.0, 1.0)),
                                         ("replan_dt", 0.5), ("slack_quadratic", 0.0), ("weight_velocity", (1, 0, 1)),
                                         ("polish_refine_iter", 1.5), ("polish_refine_iter", -1),
                                         ("target_distance", -0.5), ("detour_correction", -0.1),
                                         ("detour_clearance", -0.1), ("opponent_braking", -1.0),
                                         ("opponent_braking", math.nan)])
def test_config_rejects_invalid_parameters(field: str, value) -> None:
    with pytest.raises(ValueError, match=field):
        MPCConfig(**{field: value})


def test_passthrough_filter() -> None:
    proposal = rollout(np.tile([3.0, 0.0, 0.0], (5, 1)))  # too fast, but "none" vouches for nothing
    plan = PassthroughFilter().certify(proposal, RobotState(np.zeros(3)), Obstacles(None, np.zeros((0, 2))))
    assert plan.success and plan.source == "passthrough" and np.allclose(plan.velocities[:, 0], 3.0)
    plan = PassthroughFilter().certify(np.full((5, 3), np.nan), RobotState(np.ones(3)), Obstacles(None, np.zeros((0, 2))))
    assert not plan.success and plan.source == "brake"


def test_scalar_kinematics_equal_the_vectorised_formulas_bit_for_bit() -> None:
    """rollout, waypoints_to_velocities and unwrap_headings loop over Python floats; they must give exactly
    what the array formulas of the model give (the MPC's certificates compare them). geometry.norm2 is
    np.linalg.norm's formula: equal, or one ulp away where numpy's dot product uses FMA."""
    from comatrack.geometry import norm2, wrap_angle
    from comatrack.planning.kinematics import unwrap_headings

    def rollout_arrays(u: np.ndarray, dt: float) -> np.ndarray:
        theta = np.concatenate([[0.0], np.cumsum(dt * u[:, 2])])
        heading = theta[:-1] + 0.5 * dt * u[:, 2]
        c, s = np.cos(heading), np.sin(heading)
        step = dt * np.column_stack([c * u[:, 0] - s * u[:, 1], s * u[:, 0] + c * u[:, 1]])
        return np.column_stack([np.cumsum(step, axis=0), theta[1:]])

    def inverse_arrays(w: np.ndarray, dt: float) -> np.ndarray:
        prev = np.vstack([np.zeros(3), w[:-1]])
        dtheta = np.asarray(wrap_angle(w[:, 2] - prev[:, 2]), dtype=float).reshape(-1)
        heading = prev[:, 2] + 0.5 * dtheta
        dp = (w[:, :2] - prev[:, :2]) / dt
        c, s = np.cos(heading), np.sin(heading)
        return np.column_stack([c * dp[:, 0] + s * dp[:, 1], -s * dp[:, 0] + c * dp[:, 1], dtheta / dt])

    rng = np.random.default_rng(7)
    for _ in range(300):
        u = rng.normal(size=(int(rng.integers(1, 9)), 3)) * rng.uniform(0.1, 4.0)
        w = rollout(u, 0.2)
        assert np.array_equal(rollout(u, 0.2, wrap=False), rollout_arrays(u, 0.2))
        assert np.array_equal(waypoints_to_velocities(w, 0.2), inverse_arrays(w, 0.2))
        assert np.array_equal(unwrap_headings(w), np.cumsum(wrap_angle(np.diff(np.concatenate([[0.0], w[:, 2]])))))
        x, y = (float(v) for v in rng.normal(size=2) * rng.uniform(0.01, 100.0))
        assert abs(norm2(x, y) - float(np.linalg.norm(np.array([x, y])))) <= math.ulp(norm2(x, y))


def test_vectorised_point_selection_matches_per_step_selection() -> None:
    from comatrack.planning.mpc import select_points, select_points_per_step
    rng = np.random.default_rng(4)
    for _ in range(100):
        n = int(rng.integers(0, 60))
        points, poses = rng.uniform(-4.0, 4.0, (n, 2)), rng.uniform(-1.0, 1.0, (5, 2))
        dist = np.linalg.norm(points[None] - poses[:, None], axis=2)
        chosen = select_points_per_step(points, dist, 4, 3.0, 0.3)
        for k in range(5):
            expected = select_points(points, dist[k], 4, 3.0, 0.3) if n else np.zeros(0, int)
            assert np.array_equal(chosen[k][chosen[k] >= 0], expected)
    # equal distances go in index order; a point at another's spot is too near it
    points = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [2.0, 0.0]])
    dist = np.linalg.norm(points[None] - np.zeros((2, 1, 2)), axis=2)
    assert select_points_per_step(points, dist, 4, 3.0, 0.0).tolist() == [[0, 1, 2, 3]] * 2
    assert select_points_per_step(points, dist, 4, 3.0, 0.3).tolist() == [[0, 2, 3, -1]] * 2
    assert select_points_per_step(points, dist, 2, 1.5, 0.3).tolist() == [[0, 2]] * 2


def finite_difference_jacobians(x: np.ndarray, u: np.ndarray, dt: float, eps: float = 1e-6):
    """d step / dx and d step / du (3, 3) of the midpoint model by central differences."""
    step = casadi_step(dt)
    f = lambda x_, u_: np.asarray(step(x_, u_)).reshape(-1)
    ja = np.column_stack([(f(x + eps * e, u) - f(x - eps * e, u)) / (2 * eps) for e in np.eye(3)])
    jb = np.column_stack([(f(x, u + eps * e) - f(x, u - eps * e)) / (2 * eps) for e in np.eye(3)])
    return f(x, u), ja, jb


@pytest.mark.parametrize("seed", [6, 7])
def test_qp_data_are_the_linearised_model_and_tangent_half_spaces(mpc: MPCSafetyFilter, seed: int) -> None:
    """The QP's rows, checked without the filter's casadi Function: the dynamics rows are the first-order
    expansion of the model at the linearisation point (finite differences), each active keep-out row the
    tangent half-space of its disc at its anchor, and inactive rows unbounded."""
    rng = np.random.default_rng(seed)
    cfg, H = mpc.config, mpc.config.horizon
    waypoints, state, obstacles = conflict_instance(rng, 24)
    lin = mpc.linearize(waypoints, state, obstacles, u_bar=rng.uniform(-1.0, 1.0, (H, 3)) * VMAX)
    assert lin.active.sum() > H  # opponent rows and some obstacle rows
    q, A_data, lo, hi = mpc._parameters(lin)
    pattern = mpc._A_pattern
    A = sp.csc_matrix((A_data, pattern.indices, pattern.indptr), shape=pattern.shape).toarray()
    for k in range(H):
        rows = slice(3 * k, 3 * k + 3)
        x_start = lin.x_bar[k]
        f, ja, jb = finite_difference_jacobians(x_start, lin.u_bar[k], cfg.dt)
        assert np.allclose(A[rows, mpc._ix(k + 1, 0):mpc._ix(k + 1, 0) + 3], np.eye(3))
        if k:
            assert np.allclose(-A[rows, mpc._ix(k, 0):mpc._ix(k, 0) + 3], ja, atol=1e-8)
        assert np.allclose(-A[rows, mpc._iu(k, 0):mpc._iu(k, 0) + 3], jb, atol=1e-8)
        assert np.allclose(lo[rows], f - (ja @ x_start if k else 0.0) - jb @ lin.u_bar[k], atol=1e-8)
        assert np.array_equal(lo[rows], hi[rows])
    for j in range(mpc.n_rows):
        row, k = mpc._ko_row0 + j, int(lin.row_step[j])
        if not lin.active[j]:
            assert lo[row] <= -1e29 and hi[row] >= 1e29
            continue
        offset = lin.anchors[j] - lin.centres[j]
        normal = offset / np.linalg.norm(offset)
        assert np.allclose(A[row, mpc._ix(k, 0):mpc._ix(k, 0) + 2], normal, atol=1e-12)
        assert A[row, mpc._is(k)] == 1.0
        # n . p >= r - |a - c| + n . a: the tangent of the disc of radius r, moved to the anchor's distance
        assert lo[row] == pytest.approx(lin.radii[j] - np.linalg.norm(offset) + normal @ lin.anchors[j], abs=1e-12)


def test_clear_proposal_skips_the_qp_with_the_same_answer() -> None:
    rng = np.random.default_rng(7)
    fast, slow = MPCSafetyFilter(CFG), MPCSafetyFilter(CFG, skip_clear_qp=False)
    skipped = 0
    for i in range(40):
        waypoints, state, obstacles = conflict_instance(rng, 24)
        if i % 2:  # half of them clear: the opponent far away, the proposal started from its own first velocity
            opp = obstacles.opponent
            obstacles = Obstacles(OpponentBelief(opp.position + 6.0, opp.velocity, opp.covariance, True, 0), obstacles.points)
            state = RobotState(waypoints_to_velocities(waypoints)[0])
        fast.reset(), slow.reset()
        a, b = fast.certify(waypoints, state, obstacles), slow.certify(waypoints, state, obstacles)
        assert a.success == b.success and a.source == b.source
        if a.success:
            assert np.allclose(a.velocities, b.velocities, atol=1e-4)
        skipped += fast.last_info["iterations"] == 0
        if fast.last_info["iterations"] == 0:
            assert np.allclose(a.velocities, waypoints_to_velocities(waypoints)) and slow.last_info["iterations"] == 1
    assert skipped >= 3


def test_proposal_whose_chord_cuts_a_disc_is_not_skipped() -> None:
    # both poses next to a lidar point clear its keep-out radius, the chord between them does not
    proposal = rollout(np.tile([2.0, 0.0, 0.0], (5, 1)))  # poses every 0.4 m along x
    point = np.array([[0.6, 0.3]])  # 0.36 m from the poses at x = 0.4 and 0.8, 0.30 m from the chord
    dist = np.linalg.norm(proposal[:, :2] - point, axis=1)
    assert np.all(dist >= ROBOT_RADIUS + CFG.margin + CFG.backoff)
    mpc = MPCSafetyFilter(CFG)
    plan = mpc.certify(proposal, RobotState(np.array([2.0, 0.0, 0.0])), Obstacles(None, point))
    assert mpc.last_info["iterations"] >= 1  # the QP ran and handled the chord
    if plan.success:
        assert not np.allclose(plan.velocities, waypoints_to_velocities(proposal), atol=1e-3)


def closest_to_a_braking_leader(config: MPCConfig, lag: int, gap: float = 0.95, speed: float = 1.4) -> float:
    """Closed loop behind a robot 0.95 m ahead, both at 1.4 m/s, that brakes at 4 m/s^2 from the first step
    while its belief reports the velocity of ``lag`` control steps ago (the Kalman belief lags a braking
    robot: duel-competitive test episode 52). Returns the smallest centre distance (m) over 10 ms substeps."""
    mpc = MPCSafetyFilter(config)
    pose, velocity = np.zeros(3), np.array([speed, 0.0, 0.0])
    lead, lead_speed = np.array([gap, 0.0]), speed
    speeds = [speed] * (lag + 1)
    closest = math.inf
    for _ in range(20):
        c, s = np.cos(pose[2]), np.sin(pose[2])
        rot = np.array([[c, -s], [s, c]])
        belief = OpponentBelief((lead - pose[:2]) @ rot, np.array([speeds[-1 - lag], 0.0]) @ rot,
                                np.eye(4) * 1e-3, True, 0)
        plan = mpc.certify(rollout(np.tile([speed, 0.0, 0.0], (5, 1))), RobotState(velocity),
                           Obstacles(belief, np.zeros((0, 2))))
        velocity = plan.velocities[0]
        for _ in range(10):
            pose = pose + np.array([*(0.01 * rot @ velocity[:2]), 0.01 * velocity[2]])
            lead_speed = max(0.0, lead_speed - 4.0 * 0.01)
            lead = lead + np.array([0.01 * lead_speed, 0.0])
            closest = min(closest, float(np.linalg.norm(lead - pose[:2])))
        speeds.append(lead_speed)
    return closest


def test_a_follower_keeps_clear_of_a_braking_leader_its_belief_lags() -> None:
    contact = ROBOT_RADIUS + OpponentBelief(np.zeros(2), np.zeros(2), np.eye(4), True, 0).radius
    steady = MPCConfig(opponent_braking=0.0)
    assert closest_to_a_braking_leader(steady, lag=0) > contact  # a belief that keeps up is enough
    assert closest_to_a_braking_leader(steady, lag=3) < contact  # constant velocity drives into it
    for lag in (0, 3):
        assert closest_to_a_braking_leader(CFG, lag) > contact + 0.05


def test_the_opponent_disc_holds_both_hypotheses() -> None:
    """``predicted_opponent``: each step's disc contains the constant-velocity and the braking base discs;
    a standing opponent, or ``opponent_braking=0``, keeps the plain constant-velocity disc."""
    t = np.arange(1, 6) * CFG.dt
    moving = OpponentBelief(np.array([1.2, 0.4]), np.array([1.3, -0.5]), np.eye(4) * 1e-3, True, 0)
    steady = MPCConfig(opponent_braking=0.0)
    base_centres, base = predicted_opponent(moving, t, steady)
    np.testing.assert_allclose(base_centres, moving.position + t[:, None] * moving.velocity)
    centres, radii = predicted_opponent(moving, t, CFG)
    for hypothesis in (base_centres, braking_stop(moving, t, CFG.opponent_braking)):
        assert np.all(np.linalg.norm(centres - hypothesis, axis=1) + base <= radii + 1e-12)
    assert radii[-1] > base[-1] + 0.3  # a long way apart by the horizon's end
    standing = OpponentBelief(moving.position, np.zeros(2), moving.covariance, True, 0)
    for got, want in zip(predicted_opponent(standing, t, CFG), predicted_opponent(standing, t, steady)):
        np.testing.assert_array_equal(got, want)


def test_closed_loop_without_reset_keeps_clear_of_a_crossing_opponent() -> None:
    # receding horizon with the warm linearisation: the opponent crosses the robot's path, calls are not reset
    mpc = MPCSafetyFilter(CFG)
    pose, velocity = np.zeros(3), np.zeros(3)
    opp, opp_vel = np.array([2.0, -1.5]), np.array([0.0, 0.8])
    certified = 0
    for _ in range(40):
        c, s = np.cos(pose[2]), np.sin(pose[2])
        rot = np.array([[c, -s], [s, c]])
        rel = (opp - pose[:2]) @ rot
        belief = OpponentBelief(rel, opp_vel @ rot, np.eye(4) * 1e-3, True, 0)
        proposal = rollout(np.tile([1.5, 0.0, 0.0], (5, 1)))
        plan = mpc.certify(proposal, RobotState(velocity), Obstacles(belief, np.zeros((0, 2))))
        if plan.success:
            certified += 1
            assert np.min(opponent_clearance(plan.velocities, belief, CFG)) >= -CFG.clearance_tolerance
        velocity = plan.velocities[0]
        pose = pose + np.array([*(0.1 * rot @ velocity[:2]), 0.1 * velocity[2]])
        opp = opp + 0.1 * opp_vel
    assert certified >= 30


def test_an_episode_after_reset_does_not_depend_on_the_episodes_before_it() -> None:
    """OSQP keeps its last iterate and adapted rho between solves; ``reset`` starts a fresh solver, so an
    episode's plans are bit-identical whatever the same filter solved before (bench workers run episodes
    in whatever order they are handed them)."""
    rng = np.random.default_rng(7)
    episode = [conflict_instance(rng, n_points=6) for _ in range(25)]
    before = [conflict_instance(rng, n_points=6) for _ in range(25)]

    def run(mpc: MPCSafetyFilter) -> list[np.ndarray]:
        mpc.reset()
        return [mpc.certify(*call).velocities for call in episode]

    fresh = run(MPCSafetyFilter(CFG))
    used = MPCSafetyFilter(CFG)
    for call in before:
        used.certify(*call)
    assert used.stats["qp"] > 0
    for a, b in zip(fresh, run(used)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("eps_first", [1e-3, 2e-3])
def test_a_loose_first_stage_keeps_only_kkt_points(eps_first: float) -> None:
    """A first OSQP stage at a loose tolerance gives the one-stage answer: a polished point that is not a
    KKT point to eps_abs (OSQP calls a polish successful when it merely improves on ADMM) goes on to
    eps_abs. Instances from the policy-like benchmark's regime: opponent on the path, 24 lidar points."""
    rng = np.random.default_rng(21)
    one_stage, two_stage = MPCSafetyFilter(CFG, eps_first=CFG.eps_abs), MPCSafetyFilter(CFG, eps_first=eps_first)
    compared = 0
    for _ in range(400):  # OSQP's own acceptance of the polish gives 2 or 3 wrong answers among these
        waypoints, state, obstacles = conflict_instance(rng, 24)
        lin = one_stage.linearize(waypoints, state, obstacles)
        a, b = one_stage.solve_qp(lin), two_stage.solve_qp(lin)
        if a.status == b.status == "solved":
            assert np.max(np.abs(a.u - b.u)) < 2e-5
            compared += 1
    assert compared > 100


def test_vector_function_without_a_buffer_gives_the_same_values() -> None:
    import casadi as ca

    from comatrack.planning.mpc import _VectorFunction

    x = ca.SX.sym("x", 3)
    function = ca.Function("f", [x], [ca.densify(ca.vertcat(ca.sin(x[0]) * x[1], 0, x[2] ** 2))])
    fast, plain = _VectorFunction(function), _VectorFunction(function)
    plain._trigger = None  # as with a casadi that lacks Function.buffer
    parts = (np.array([0.3, 2.0]), np.array([True]))
    assert np.array_equal(fast(*parts), [np.sin(0.3) * 2.0, 0.0, 1.0])
    assert np.array_equal(fast(*parts), plain(*parts))
    first = fast(*parts)
    fast(np.array([1.0, 1.0]), np.array([3.0]))
    assert first[0] == np.sin(0.3) * 2.0  # a returned array is the caller's, not the reused buffer
