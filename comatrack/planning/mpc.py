"""The ``mpc`` safety filter: a minimally invasive MPC over the waypoint horizon (casadi model, OSQP QP).

Problem (one sequential-QP iterate, built once, parameters updated per call)::

    min  sum_k (u_k - u^p_k)' W_u (u_k - u^p_k) + w_p |p_k - p^p_k|^2 + w_th (th_k - th^p_k)^2
         + sum_k rho_1 s_k + rho_2 s_k^2
    s.t. x_{k+1} = f(xb_k, ub_k) + A_k (x_k - xb_k) + B_k (u_k - ub_k),  x_0 = 0        (dynamics)
         |u_k| <= MAX_SPEED,  |u_k - u_{k-1}| <= MAX_ACCEL * dt,  u_{-1} = current velocity
         g_j(a_j) + n_j' (p_k - a_j) + s_k >= R_j,  0 <= s_k <= max_slack  (keep-out row j of step k)

The keep-out rows of one step share that step's slack ``s_k``: the certificate only uses the largest
slack, and ``H`` slack variables instead of one per row keep the KKT system small (55 -> 35 variables,
95 -> 75 constraints with the defaults), which saves about a tenth of OSQP's time per QP.

``u^p``/``p^p``/``th^p`` are the proposal converted by the exact inverse kinematics; ``(xb, ub)`` the
linearisation point: the proposal projected onto the speed/acceleration limits (then the previous QP
iterate). ``f`` is :func:`~comatrack.planning.kinematics.casadi_step`; ``A_k, B_k`` and the keep-out
normals ``n_j = dg_j/dp`` (``g_j = |p - c_j|`` at the anchor ``a_j``) come from casadi Jacobians of
the same symbols. Keep-out rows, per step ``k``:
the opponent's predicted disc, with radius ``r_opp + ROBOT_RADIUS + margin`` inflated by
``covariance_scale`` times the standard deviation of the predicted position (largest eigenvalue) and
grown to cover both where it goes at constant velocity, ``c + v t_k``, and where it stops if it brakes
now at ``opponent_braking`` (:func:`predicted_opponent`); the target's predicted centre with radius
``target_distance`` (or the current distance, if nearer); and
the ``n_obstacle_points`` lidar points nearest the reference pose (at least ``point_separation`` apart)
with radius ``ROBOT_RADIUS + margin``.
Each disc is linearised at the point of the reference path's last chord nearest to it (so a clear
reference stays feasible); if the reference path crossed the disc earlier, at the last reference pose
before the crossing, so the half-space keeps the robot on its own side (:func:`tunnel_aware_anchors`).
A tangent half-space excludes the whole disc, so the linearised keep-out is conservative; the QP's radii
also carry a small ``backoff`` that absorbs the error of the linearised dynamics. The slack is soft
inside a small band and hard beyond it: needing more than ``max_slack`` makes the QP infeasible.

After each QP the velocities are rolled out through the nonlinear model; an iterate is certified if the
QP solved and the rollout keeps every keep-out radius (all obstacle points, not only the selected ones)
to within the slack used plus ``clearance_tolerance``. The problem is re-linearised at each iterate (at
the midpoint back toward the previous point when the iterate's rollout broke a radius: a damped step),
up to ``sqp_iterations``, stopping when the iterate repeats or a certified iterate no longer lowers the
best tracking cost by ``sqp_cost_tolerance``; the certified iterate of least tracking cost is returned.
The first linearisation point is the projected proposal, or, when that breaks a radius, the previous
certified plan shifted by one control step if it is still clear (``warm_linearization``). A reachable
proposal whose whole path clears every radius by ``backoff`` is the QP's unique optimum and is returned
without a solve (``skip_clear_qp``). Per call the QP's numbers (the Jacobians ``A_k, B_k``, offsets and
keep-out rows, on the fixed sparsity pattern) come from one casadi Function of those symbols, evaluated
in place on numpy buffers. The QP is solved in two OSQP stages (``eps_first``, then ``eps_abs`` only when
the first answer is not yet a KKT point to ``eps_abs``). When that SQP certifies nothing it runs once more
from the braking plan (``brake_restart``): the keep-out half-planes of an opponent linearised beside it
and of a wall on the other side can exclude each other where a plan behind the opponent clears both.
With ``detour_correction`` set (off by default), a plan that changes the proposal that much while the
proposal runs into the opponent's disc is compared with the SQP's answers from the proposal bent round
either side of the opponent (:func:`detour_waypoints`), and the one of least tracking cost is kept.
With still no certified iterate, the fallback chain runs: the previous certified plan shifted by one
control step if it is still clear of the current obstacles and reachable from the current velocity, else a
brake at the acceleration limits; both with ``success=False``. ``certify`` never raises.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from comatrack.contract import (
    CONTROL_DT, MAX_ACCEL, MAX_SPEED, N_WAYPOINTS, ROBOT_RADIUS, WAYPOINT_DT, CertifiedPlan, Obstacles,
    OpponentBelief, RobotState, TargetBelief,
)
from comatrack.planning import _checks
from comatrack.planning.kinematics import (
    brake_velocities, casadi_step, rollout, shift_velocities, unwrap_headings, waypoints_to_velocities,
)
from comatrack.planning.sight import point_segment_distance
from comatrack.registry import make_config, register

OSQP_INFTY = 1e30
"""OSQP's infinity: bounds at or beyond it are no bounds."""
MOVING_DISCS = 2
"""Keep-out rows per step for predicted discs: the opponent's, then the target's (inactive when absent)."""


@dataclass(frozen=True)
class MPCConfig:
    """Parameters of the MPC safety filter (units: m, s, rad)."""

    horizon: int = N_WAYPOINTS
    """Number of plan intervals ``H``."""
    dt: float = WAYPOINT_DT
    """Interval length (s)."""
    replan_dt: float = CONTROL_DT
    """Time between two ``certify`` calls (s); the fallback shifts the previous plan by this."""
    max_speed: tuple[float, float, float] = MAX_SPEED
    """Body-velocity bounds ``(vx, vy, wz)``."""
    max_accel: tuple[float, float, float] = MAX_ACCEL
    """Acceleration bounds; consecutive intervals differ by at most ``max_accel * dt``."""
    robot_radius: float = ROBOT_RADIUS
    """Radius of our own footprint disc (m)."""
    margin: float = 0.05
    """Extra clearance added to every keep-out radius (m)."""
    covariance_scale: float = 1.0
    """Opponent radius inflation per standard deviation of its predicted position (m/m)."""
    max_inflation: float = 0.5
    """Cap on that inflation (m)."""
    opponent_braking: float = 2.0
    """Deceleration (m/s^2) of the opponent's braking hypothesis: its keep-out disc at each step covers
    both the constant-velocity prediction and where it would be if it braked now at this rate (it may
    stop: its safety filter brakes when it finds no plan). 0: constant velocity only. With constant
    velocity alone, a robot behind the other planned into the space the braking leader had not vacated
    (duel-competitive test episode 52: the Kalman belief of the leader still moved at 1.35 m/s when it
    moved at 0.24). Half the robots' limit (``MAX_ACCEL``, 4.0): on duel-competitive val, against
    constant velocity's 79, SR was 68 at 4.0 and 71 at 2.0, with robot contact 5 -> 1 % at either
    (docs/experiments.md, "Results"). One disc round both hypotheses is conservative beside the opponent
    (a capsule round the segment between them would be exact)."""
    target_distance: float = 1.0
    """Closest the robot's centre may come to the target's predicted centre (m; 0: off), when the
    obstacles carry a target belief. EVT-Bench scores an episode whose target stops within 1 m as a
    failure (and one within 0.5 m as a collision); lidar points alone let the robot close to 0.55 m.
    When the robot is already nearer, the current distance is the limit (it may not come closer)."""
    n_obstacle_points: int = 4
    """Lidar points constrained per step (the nearest to the reference pose)."""
    obstacle_range: float = 3.0
    """Points farther than this from a reference pose are ignored (m)."""
    point_separation: float = 0.3
    """Points constrained at one step are at least this far apart (m); 0 keeps the plain nearest."""
    weight_velocity: tuple[float, float, float] = (1.0, 1.0, 0.1)
    """``W_u`` diagonal: cost of changing the proposed velocities."""
    weight_position: float = 1.0
    """``w_p``: cost of leaving the proposed waypoint positions (1/m^2)."""
    weight_heading: float = 0.1
    """``w_th``: cost of leaving the proposed headings (1/rad^2)."""
    slack_linear: float = 100.0
    """``rho_1``: L1 (exact) keep-out slack penalty (1/m)."""
    slack_quadratic: float = 100.0
    """``rho_2``: L2 slack penalty (1/m^2); > 0 keeps the QP strictly convex."""
    backoff: float = 0.01
    """The QP's keep-out radii exceed the certified ones by this (m), absorbing linearisation error."""
    max_slack: float = 0.01
    """Largest slack (m) still certified; above it the fallback runs."""
    clearance_tolerance: float = 1e-3
    """Allowed violation of a keep-out radius by the nonlinear rollout (m)."""
    sqp_iterations: int = 5
    """Most QP solves per call, each re-linearised at the last iterate (damped by half after a rollout that
    broke a radius); the certified iterate of least tracking cost is kept."""
    skip_clear_qp: bool = True
    """Return a reachable proposal whose whole path clears every keep-out radius by ``backoff`` without
    solving: it is provably the QP's unique optimum (see :meth:`MPCSafetyFilter._clear_proposal`)."""
    sqp_cost_tolerance: float = 0.01
    """Also stop when a certified iterate lowers the best tracking cost by less than this fraction."""
    warm_linearization: bool = True
    """Start the SQP at the previous certified plan (shifted by ``replan_dt``) when it tracks the proposal
    better than the proposal projected onto the bounds does (fewer iterations in closed loop)."""
    brake_restart: bool = True
    """When the SQP from the first point certifies nothing, run it again from the braking plan. Linearised
    beside the opponent, its keep-out half-plane faces away from a wall on the other side and the QP is
    infeasible, while a plan behind the opponent clears both (duel-competitive test episode 94)."""
    detour_correction: float = 0.0
    """Detour restarts (0: off): when the certified plan changes the proposed velocities by more than this
    (``CertifiedPlan.correction``, m/s) and the proposal runs into the opponent's keep-out disc, run the SQP
    again from the proposal bent around the disc on either side (:func:`detour_waypoints`) and keep the
    certified plan of least tracking cost. Linearised at a path through the opponent, its keep-out
    half-plane faces the robot, and the SQP can settle on a plan that stops or turns away where one round
    the opponent's other side follows the proposal (duel-competitive val episode 2, step 206). Off by
    default: in closed loop it helped the tracker only against an opponent without it (docs/experiments.md,
    "Results": where duel-competitive episodes fail)."""
    detour_clearance: float = 0.1
    """How far outside the opponent's keep-out radius a detour's waypoints are bent (m)."""
    sqp_tolerance: float = 1e-2
    """Stop iterating when the iterate moves the velocities by less than this (max abs, m/s or rad/s)."""
    eps_abs: float = 1e-6
    """OSQP absolute tolerance (1e-5 saves about a quarter of the ADMM iterations, but when polishing then
    fails the answer can be 4e-3 from the exact one: measured on the policy's QPs)."""
    eps_rel: float = 1e-6
    """OSQP relative tolerance."""
    eps_first: float = 1e-3
    """Tolerance (absolute and relative) of a first, looser OSQP stage. Its answer (polished, when polishing
    succeeded) is kept only when it is an optimum to ``eps_abs``: primal and dual residuals within
    ``eps_abs`` and every multiplier of the right sign for the bound its row sits at (OSQP also reports a
    polish as successful when it merely improves on ADMM's residuals, or when the identified active set
    holds a row at the wrong bound); otherwise ADMM continues from it to ``eps_abs``/``eps_rel``. On the
    stand-in's policy-like QPs the ADMM iterations are about 166 in one stage at 1e-6, 68 with a first stage
    at 1e-4 and 42 at 1e-3, at the same answers. ``eps_first <= eps_abs`` solves in one stage."""
    max_iter: int = 4000
    """OSQP iteration cap."""
    check_termination: int = 10
    """OSQP checks convergence every this many iterations."""
    polish: bool = True
    """OSQP solution polishing (active-set refinement)."""
    polish_refine_iter: int = 1
    """Iterative-refinement steps of the polished solution (OSQP's default is 3). On 600 closed-loop QPs
    one step moved the answer by at most 2e-8 from three's, and cut the polish time by about a third."""

    def __post_init__(self) -> None:
        for name in ("horizon", "n_obstacle_points", "sqp_iterations", "max_iter", "check_termination"):
            _checks.positive_int(name, getattr(self, name))
        _checks.non_negative_int("polish_refine_iter", self.polish_refine_iter)
        for name in ("dt", "robot_radius", "obstacle_range", "slack_linear", "slack_quadratic", "eps_abs", "sqp_tolerance",
                     "weight_position", "weight_heading", "eps_first"):
            _checks.positive(name, getattr(self, name))
        for name in ("replan_dt", "margin", "backoff", "target_distance", "point_separation", "sqp_cost_tolerance", "covariance_scale", "max_inflation", "max_slack",
                     "clearance_tolerance", "eps_rel", "detour_correction", "detour_clearance", "opponent_braking"):
            _checks.non_negative(name, getattr(self, name))
        if self.replan_dt > self.dt:
            raise ValueError(f"replan_dt must be <= dt ({self.dt}), got {self.replan_dt}")
        _checks.positive_vector("max_speed", self.max_speed, 3)
        _checks.positive_vector("max_accel", self.max_accel, 3)
        _checks.positive_vector("weight_velocity", self.weight_velocity, 3)


@dataclass(frozen=True)
class Linearization:
    """One instance of the QP: everything that changes between calls.

    ``u_prop`` (H, 3) proposed velocities, ``x_prop`` (H, 3) proposed poses (heading unwrapped);
    ``x_bar`` (H+1, 3) / ``u_bar`` (H, 3) the linearisation point (``x_bar[0] = 0``); ``v0`` (3,) the
    current velocity (clipped to the bounds). Keep-out rows ``j`` (R = H * (2 + n_obstacle_points): per
    step the opponent, the target, then the points):
    ``row_step`` (R,) the step ``k`` in 1..H they constrain, ``centres`` (R, 2) m, ``radii`` (R,) m
    (including ``backoff``), ``active`` (R,) bool (inactive rows are unconstrained), ``anchors`` (R, 2) the
    point where each row's distance is linearised (see :func:`tunnel_aware_anchors`).
    """

    u_prop: np.ndarray
    x_prop: np.ndarray
    x_bar: np.ndarray
    u_bar: np.ndarray
    v0: np.ndarray
    row_step: np.ndarray
    centres: np.ndarray
    radii: np.ndarray
    active: np.ndarray
    anchors: np.ndarray


@dataclass(frozen=True)
class QPSolution:
    """OSQP's answer: ``u`` (H, 3), ``x`` (H, 3) linearised poses, ``slack`` (H,) per step, OSQP status string,
    solve time (s, OSQP's own ``solve_time`` plus polish), ADMM iterations and rho updates."""

    u: np.ndarray
    x: np.ndarray
    slack: np.ndarray
    status: str
    solve_time: float
    iterations: int = 0
    rho_updates: int = 0


class _OSQPCore:
    """The per-call OSQP operations (update, warm start, solve) on OSQP's compiled solver object when the
    installed ``osqp`` exposes it (``OSQP._solver``, osqp >= 1.0), else through the public wrapper.

    The wrapper's ``solve`` copies every info field into a namespace and its ``update`` re-clips the bounds
    and keeps a derivative cache: together about a tenth of a policy QP's time here. Bounds passed to
    :meth:`update` are passed on as they are: the filter keeps them within ``[-OSQP_INFTY, OSQP_INFTY]``."""

    _METHODS = ("update_data_vec", "update_data_mat", "warm_start", "solve", "info", "solution")

    def __init__(self, solver: osqp.OSQP) -> None:
        self.solver = solver
        core = getattr(solver, "_solver", None)
        self.core = core if core is not None and all(hasattr(core, name) for name in self._METHODS) else None

    def update(self, q: np.ndarray, lo: np.ndarray, hi: np.ndarray, A_data: np.ndarray) -> None:
        if self.core is None:
            self.solver.update(q=q, l=lo, u=hi, Ax=A_data)
        else:
            self.core.update_data_vec(q=q, l=lo, u=hi)
            self.core.update_data_mat(P_x=None, P_i=None, A_x=A_data, A_i=None)

    def warm_start(self, x: np.ndarray) -> None:
        (self.core or self.solver).warm_start(x, None)

    def solve(self) -> tuple[np.ndarray, np.ndarray, Any]:
        """``(x, y, info)``: primal and dual solution; read ``info`` before the next solve (the compiled
        object's is live)."""
        if self.core is None:
            result = self.solver.solve(raise_error=False)
            return result.x, result.y, result.info
        self.core.solve()
        return self.core.solution.x, self.core.solution.y, self.core.info


class _CallData:
    """Per-call invariants of the SQP (see :meth:`MPCSafetyFilter._call_data`)."""

    __slots__ = ("u_prop", "x_prop", "v0", "centres", "radii", "active", "points")

    def __init__(self, u_prop, x_prop, v0, centres, radii, active, points) -> None:
        self.u_prop, self.x_prop, self.v0 = u_prop, x_prop, v0
        self.centres, self.radii, self.active, self.points = centres, radii, active, points


class _VectorFunction:
    """Evaluate a casadi Function of one dense vector to one dense vector at low overhead.

    With casadi's ``Function.buffer`` (casadi >= 3.6) the Function reads and writes two numpy arrays in
    place (about 2 us for the QP data here, against about 30 us for a call through DM); otherwise a
    plain call. ``__call__(*parts)`` concatenates the parts into the argument and returns a new array."""

    def __init__(self, function: ca.Function) -> None:
        self.function = function
        self.arg = np.zeros(function.nnz_in(0))
        self.res = np.zeros(function.nnz_out(0))
        self._trigger = None
        if hasattr(function, "buffer"):
            buffer, self._trigger = function.buffer()
            buffer.set_arg(0, memoryview(self.arg))
            buffer.set_res(0, memoryview(self.res))
            self._buffer = buffer  # keeps the buffer (and so the trigger's target) alive

    def __call__(self, *parts: np.ndarray) -> np.ndarray:
        np.concatenate(parts, out=self.arg, casting="unsafe")
        if self._trigger is None:
            return self.function(self.arg).full().reshape(-1)
        self._trigger()
        return self.res.copy()


def keepout_function() -> ca.Function:
    """casadi Function ``keepout(p (2,), c (2,)) -> (g, dg/dp (1, 2))`` with ``g = |p - c|`` (m)."""
    p = ca.SX.sym("p", 2)
    c = ca.SX.sym("c", 2)
    g = ca.norm_2(p - c)
    return ca.Function("keepout", [p, c], [g, ca.jacobian(g, p)], ["p", "c"], ["g", "dg_dp"])


def predicted_opponent(opponent: OpponentBelief, times: np.ndarray, config: MPCConfig) -> tuple[np.ndarray, np.ndarray]:
    """The opponent's keep-out discs: centres (K, 2) at ``times`` (K,) s and radii (K,) m.

    The base radius is ``opponent.radius + robot_radius + margin + min(covariance_scale * std,
    max_inflation)`` with ``std`` the square root of the largest eigenvalue of the constant-velocity
    predicted position covariance ``S_pp + t (S_pv + S_vp) + t^2 S_vv`` (a (2, 2) covariance is read as
    position-only); when the opponent is nearer than that now, its current distance, but never less than
    the contact distance ``opponent.radius + robot_radius``, as for the target: the plan may not come
    nearer, and may still move aside (inside the radius the QP would be infeasible, and braking beside a
    standing robot never ends). Both hypotheses lie on the ray ``c + v s``: at constant velocity ``s = t``,
    braking now at ``opponent_braking`` (a) ``s = tau(t) = t - a t^2 / (2 |v|)`` until it stands, at
    ``|v| / (2 a)``. The disc is centred between them, at ``c + v (t + tau) / 2``, and its radius grows by
    half their distance, ``|v| (t - tau) / 2``, so it holds the base disc of either. The growth comes after
    the clamp to the current distance: beside an opponent that moves, the grown disc can reach the robot's
    own position, and the plan must then move off. Any velocity the belief reports counts: the Kalman
    belief of a standing robot moves a little, and its disc grows with it.
    """
    t = np.asarray(times, dtype=float).reshape(-1)
    position = np.asarray(opponent.position, float)[:2]
    velocity = np.asarray(opponent.velocity, float)[:2]
    speed = float(np.hypot(*velocity))
    travel = t  # how far the disc's centre moves along v, in seconds of v
    spread = np.zeros_like(t)  # half the distance between the two hypotheses, in seconds of v
    if config.opponent_braking > 0 and speed > 0:
        a = config.opponent_braking
        with np.errstate(over="ignore"):  # a subnormal speed overflows the branch np.where drops
            tau = np.where(t < speed / a, t - a * t * t / (2 * speed), speed / (2 * a))
        travel, spread = 0.5 * (t + tau), 0.5 * (t - tau)
    centres = position[None, :] + travel[:, None] * velocity[None, :]
    cov = np.asarray(opponent.covariance, dtype=float)
    if cov.shape == (4, 4):
        pp, pv, vv = cov[:2, :2], cov[:2, 2:], cov[2:, 2:]
        pv = pv + cov[2:, :2]
    else:
        pp, pv, vv = cov.reshape(2, 2), np.zeros((2, 2)), np.zeros((2, 2))
    sigma = pp[None] + t[:, None, None] * pv[None] + (t * t)[:, None, None] * vv[None]
    a, d = sigma[:, 0, 0], sigma[:, 1, 1]
    b = 0.5 * (sigma[:, 0, 1] + sigma[:, 1, 0])
    largest = 0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + b * b)  # closed-form eigenvalue of a 2x2
    inflation = np.minimum(config.covariance_scale * np.sqrt(np.maximum(largest, 0.0)), config.max_inflation)
    contact = float(opponent.radius) + config.robot_radius
    radii = inflation + contact + config.margin
    now = float(np.linalg.norm(position))
    return centres, np.maximum(np.minimum(radii, now), contact) + speed * spread


MIN_TARGET_RADIUS = 0.01
"""The smallest target keep-out radius (m) :func:`moving_discs` keeps (the target is nearer than this
only when perception puts it inside the robot)."""


def predicted_target(target: TargetBelief, times: np.ndarray, config: MPCConfig) -> tuple[np.ndarray, float]:
    """Constant-velocity prediction of the target: centres (K, 2) at ``times`` (K,) s and the keep-out
    radius (m), ``target_distance`` or, when the target is nearer now, its current distance."""
    t = np.asarray(times, dtype=float).reshape(-1)
    position = np.asarray(target.position, float).reshape(2)
    centres = position[None, :] + t[:, None] * np.asarray(target.velocity, float).reshape(2)[None, :]
    return centres, min(config.target_distance, float(np.linalg.norm(position)))


def moving_discs(obstacles: Obstacles, times: np.ndarray, config: MPCConfig) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """The ``MOVING_DISCS`` predicted discs in keep-out row order, the opponent's then the target's, each as
    centres (K, 2) m and radii (K,) m at ``times`` (K,) s, or ``None`` when absent (the target also when
    ``target_distance`` is 0, or when it stands within ``MIN_TARGET_RADIUS`` of the robot: a disc that
    small keeps nothing out, and its row, linearised about a point on the robot, would push it back)."""
    opponent = None if obstacles.opponent is None else predicted_opponent(obstacles.opponent, times, config)
    target = None
    if obstacles.target is not None and config.target_distance > 0:
        centres, radius = predicted_target(obstacles.target, times, config)
        if radius >= MIN_TARGET_RADIUS:
            target = (centres, np.full(len(centres), radius))
    return [opponent, target]


def step_discs(obstacles: Obstacles, config: MPCConfig) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """:func:`moving_discs` at the horizon's steps ``k * dt``, k = 1..H (what one ``certify`` call uses)."""
    return moving_discs(obstacles, np.arange(1, config.horizon + 1) * config.dt, config)


def keepout_targets(obstacles: Obstacles, config: MPCConfig,
                    discs: list[tuple[np.ndarray, np.ndarray] | None] | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every keep-out disc the plan must respect, for the clearance check.

    Returns ``steps`` (K,) in 1..H, ``centres`` (K, 2) m, ``radii`` (K,) m: the opponent's and the
    target's predicted discs (``discs``: their :func:`step_discs`, if already computed)
    and each obstacle point within ``obstacle_range`` of the origin plus the distance the plan can travel.
    """
    H = config.horizon
    steps_all = np.arange(1, H + 1)
    steps, centres, radii = [], [], []
    for disc in step_discs(obstacles, config) if discs is None else discs:
        if disc is not None:
            steps.append(steps_all)
            centres.append(disc[0])
            radii.append(disc[1])
    points = _finite_points(obstacles.points)
    reach = config.obstacle_range + H * config.dt * max(config.max_speed[:2])
    points = points[np.linalg.norm(points, axis=1) <= reach]
    if len(points):
        steps.append(np.repeat(steps_all, len(points)))
        centres.append(np.tile(points, (H, 1)))
        radii.append(np.full(H * len(points), config.robot_radius + config.margin))
    if not steps:
        return np.zeros(0, int), np.zeros((0, 2)), np.zeros(0)
    return np.concatenate(steps), np.vstack(centres), np.concatenate(radii)


def clearance(poses: np.ndarray, steps: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Signed clearance (K,) m of the poses (H, 3) to keep-out discs: ``|p_k - c| - r`` (< 0 is a violation)."""
    if len(steps) == 0:
        return np.zeros(0)
    return np.linalg.norm(poses[steps - 1, :2] - centres, axis=1) - radii


def _finite_points(points: np.ndarray | None) -> np.ndarray:
    if points is None:
        return np.zeros((0, 2))
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    return pts[np.all(np.isfinite(pts), axis=1)]


def project_velocities(u: np.ndarray, v0: np.ndarray, config: MPCConfig) -> np.ndarray:
    """Clip a velocity plan (H, 3) in sequence onto the speed and acceleration bounds, starting from ``v0``."""
    vmax = config.max_speed
    dv = [a * config.dt for a in config.max_accel]
    rows = []
    prev = [float(v) for v in v0]
    for step in np.asarray(u, dtype=float).tolist():
        prev = [max(-vm, min(vm, max(p - d, min(p + d, x)))) for x, p, d, vm in zip(step, prev, dv, vmax)]
        rows.append(prev)
    return np.array(rows).reshape(-1, 3)


def select_points(points: np.ndarray, dist: np.ndarray, count: int, max_range: float, separation: float) -> np.ndarray:
    """Indices of up to ``count`` points nearest first (``dist`` (P,) m), within ``max_range``, each at
    least ``separation`` from those already chosen (so one wall patch does not take every row)."""
    scan = min(8 * count, len(dist))  # scanning the nearest few suffices, and bounds the work
    order = np.argpartition(dist, scan - 1)[:scan] if scan < len(dist) else np.arange(len(dist))
    order = order[np.argsort(dist[order])]
    order = order[dist[order] <= max_range]
    if len(order) == 0:
        return order
    candidates = points[order]
    apart = np.linalg.norm(candidates[:, None] - candidates[None], axis=2) >= separation
    available = np.ones(len(order), dtype=bool)
    chosen: list[int] = []
    while len(chosen) < count and available.any():
        first = int(np.argmax(available))  # nearest still available
        chosen.append(first)
        available &= apart[first]
    return order[chosen]


def select_points_per_step(points: np.ndarray, dist: np.ndarray, count: int, max_range: float,
                           separation: float) -> np.ndarray:
    """:func:`select_points` for every step at once: ``dist`` (H, P) m -> indices (H, count) into
    ``points`` (P, 2), ``-1`` where a step has fewer eligible points. The same greedy choice (nearest
    first among the nearest ``8 * count`` within ``max_range``, each at least ``separation`` from those
    already chosen; equal distances in index order): one sort of all steps, then a walk down each
    step's order that stops once ``count`` are chosen (Python floats: a few dozen points)."""
    H, P = dist.shape
    chosen = np.full((H, count), -1, dtype=int)
    if P == 0 or count == 0:
        return chosen
    d = np.where(dist <= max_range, dist, np.inf)
    scan = min(8 * count, P)
    if scan < P:  # only the nearest few are candidates (bounds the work, as select_points does)
        kth = np.partition(dist, scan - 1, axis=1)[:, scan - 1:scan]
        d[dist > kth] = np.inf
    order, d_rows, pts = np.argsort(d, axis=1, kind="stable").tolist(), d.tolist(), points.tolist()
    sep2 = separation * separation
    out = chosen.tolist()
    for h in range(H):
        row, picks = d_rows[h], []
        for j in order[h]:
            if not row[j] < math.inf:
                break  # the rest are out of range (or not among the nearest few)
            px, py = pts[j]
            for qx, qy in picks:
                if (px - qx) * (px - qx) + (py - qy) * (py - qy) < sep2:
                    break  # too near one already chosen
            else:
                out[h][len(picks)] = j
                picks.append((px, py))
                if len(picks) == count:
                    break
    return np.array(out, dtype=int).reshape(H, count)


def tunnel_aware_anchors(path: np.ndarray, row_step: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Linearisation points (R, 2) of keep-out rows on the reference polyline ``path`` (H+1, 2).

    Row ``j`` constrains pose ``k = row_step[j]``. If no chord ``[path[i-1], path[i]]``, ``i <= k``, comes
    within ``radii[j]`` of ``centres[j]``, the anchor is the point of chord ``k`` nearest the centre (its
    tangent half-space contains that chord, so a clear reference stays feasible). Otherwise the reference
    tunnelled through the disc at the first such chord ``i``: the anchor is ``path[i-1]``, the last pose on
    the robot's side. The radii are the certified ones, so a plan that just clears a disc keeps its
    anchor from one SQP iteration to the next.
    """
    start, end = path[:-1], path[1:]  # chords (H, 2)
    seg = end - start
    rel = centres[:, None, :] - start[None, :, :]  # (R, H, 2)
    along = np.clip(np.einsum("rhi,hi->rh", rel, seg) / np.maximum(np.einsum("hi,hi->h", seg, seg), 1e-12), 0.0, 1.0)
    nearest = start[None] + along[..., None] * seg[None]  # (R, H, 2)
    hits = np.linalg.norm(nearest - centres[:, None, :], axis=2) < radii[:, None]
    hits &= np.arange(1, len(seg) + 1)[None, :] <= row_step[:, None]
    rows = np.arange(len(row_step))
    anchors = nearest[rows, row_step - 1]
    tunnelled = hits.any(axis=1)
    first = np.argmax(hits, axis=1)
    anchors[tunnelled] = path[first[tunnelled]]
    return anchors


def detour_waypoints(waypoints: np.ndarray, centres: np.ndarray, radii: np.ndarray, side: float) -> np.ndarray | None:
    """The waypoints (H, 3) with each one inside its step's disc (centres (H, 2), radii (H,), m) moved
    sideways, across the direction from the robot to the last waypoint, to the disc's edge on the
    ``side`` (+1 left, -1 right) of the path; headings unchanged. ``None`` when no waypoint is inside a
    disc or the path is too short (under 1 cm) to have sides."""
    w = np.array(waypoints, dtype=float).reshape(-1, 3)
    heading = w[-1, :2]
    length = float(np.hypot(*heading))
    offset = w[:, :2] - centres
    square = np.einsum("ij,ij->i", offset, offset)
    inside = square < radii ** 2
    if length < 0.01 or not inside.any():
        return None
    normal = side * np.array([-heading[1], heading[0]]) / length
    along = offset @ normal
    # the shift s >= 0 along the normal that puts the waypoint on the circle: |offset + s n| = r
    shift = -along + np.sqrt(np.maximum(along ** 2 - square + radii ** 2, 0.0))
    w[inside, :2] += shift[inside, None] * normal
    return w


def plan_cost(u: np.ndarray, poses: np.ndarray, lin: Linearization, config: MPCConfig) -> float:
    """The QP's tracking cost (without slack terms) of velocities (H, 3) reaching poses (H, 3)."""
    du = (u - lin.u_prop) ** 2 @ np.asarray(config.weight_velocity)
    dp = np.sum((poses[:, :2] - lin.x_prop[:, :2]) ** 2, axis=1)
    dth = (unwrap_headings(poses) - lin.x_prop[:, 2]) ** 2
    return float(np.sum(du) + config.weight_position * np.sum(dp) + config.weight_heading * np.sum(dth))


@register("safety", "mpc")
class MPCSafetyFilter:
    """Minimally invasive MPC safety filter; see the module docstring for the problem.

    ``certify(waypoints (H, 3), state, obstacles) -> CertifiedPlan``: velocities (H, 3) and the poses
    they reach; ``correction`` is the Frobenius norm of (certified - proposed) velocities (m/s and rad/s
    mixed), ``slack`` the largest keep-out slack used (m). Call once per control step (``replan_dt``) and
    :meth:`reset` at episode start. ``last_info`` holds the last call's diagnostics (SQP iterations, OSQP
    status, solve time, clearance, fallback reason); ``stats`` counts calls and plans by source.
    """

    def __init__(self, config: MPCConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(MPCConfig, config, overrides)
        cfg = self.config
        H, M = cfg.horizon, cfg.n_obstacle_points
        per_step = MOVING_DISCS + M
        self.n_rows = H * per_step
        self._row_step = np.repeat(np.arange(1, H + 1), per_step)
        self._row_step.setflags(write=False)
        self._step_rows = np.arange(H) * per_step  # each step's first row: its moving discs, then its points
        self._point_rows = self._step_rows[:, None] + MOVING_DISCS + np.arange(M)[None, :]  # (H, M)
        self._vmax = np.asarray(cfg.max_speed, float)
        self._build_qp()
        self._previous: CertifiedPlan | None = None
        self.last_info: dict = {}
        self.stats = {"calls": 0, "qp": 0, "previous": 0, "brake": 0}

    # ----------------------------------------------------------------------------------------------
    # QP construction (once) and parameter update (per call)
    # ----------------------------------------------------------------------------------------------
    def _build_qp(self) -> None:
        cfg = self.config
        H, R = cfg.horizon, self.n_rows
        nx = nu = 3 * H
        self.n_var = nx + nu + H
        self._ix = lambda k, i: 3 * (k - 1) + i  # state x_k (k = 1..H), component i
        self._iu = lambda k, i: nx + 3 * k + i  # input u_k (k = 0..H-1)
        self._is = lambda k: nx + nu + k - 1  # slack s_k of step k = 1..H
        rows: list[int] = []
        cols: list[int] = []
        row = 0
        # dynamics: x_{k+1} - A_k x_k - B_k u_k = d_k ; A/B entries are dense 3x3 blocks (fixed pattern)
        self._dyn_row0 = row
        for k in range(H):
            for i in range(3):
                rows.append(row + 3 * k + i), cols.append(self._ix(k + 1, i))
        for k in range(1, H):
            for i in range(3):
                for j in range(3):
                    rows.append(row + 3 * k + i), cols.append(self._ix(k, j))
        for k in range(H):
            for i in range(3):
                for j in range(3):
                    rows.append(row + 3 * k + i), cols.append(self._iu(k, j))
        row += 3 * H
        # keep-out: n_j . p_k + s_j >= rhs ; the constrained step of each row is fixed: row j -> step j // (1+M) + 1
        self._ko_row0 = row
        for j in range(R):
            k = int(self._row_step[j])
            rows += [row + j, row + j, row + j]
            cols += [self._ix(k, 0), self._ix(k, 1), self._is(k)]
        row += R
        # speed bounds on u, acceleration bounds on u_k - u_{k-1}
        self._box_row0 = row
        for k in range(H):
            for i in range(3):
                rows.append(row + 3 * k + i), cols.append(self._iu(k, i))
        row += 3 * H
        self._acc_row0 = row
        for k in range(H):
            for i in range(3):
                rows.append(row + 3 * k + i), cols.append(self._iu(k, i))
                if k:
                    rows.append(row + 3 * k + i), cols.append(self._iu(k - 1, i))
        row += 3 * H
        self._slack_row0 = row
        for k in range(1, H + 1):
            rows.append(row + k - 1), cols.append(self._is(k))
        row += H
        self.n_con = row
        entries = np.array(rows) * self.n_var + np.array(cols)
        if len(np.unique(entries)) != len(entries):
            raise RuntimeError("duplicate entries in the QP pattern")  # a bug in this builder, not an input
        pattern = sp.csc_matrix((np.ones(len(rows)), (rows, cols)), shape=(self.n_con, self.n_var))
        pattern.sort_indices()
        # position of each entry (in build order) inside the CSC data array
        order = np.lexsort((np.array(rows), np.array(cols)))
        self._entry_pos = np.empty(len(rows), dtype=int)
        self._entry_pos[order] = np.arange(len(rows))
        self._A_pattern = pattern
        self._A_rows = pattern.indices  # row and column of each CSC entry (for A x in _is_optimal)
        self._A_cols = np.repeat(np.arange(self.n_var), np.diff(pattern.indptr))
        # cost: 0.5 z'Pz + q'z with P diagonal
        wu = np.tile(np.asarray(cfg.weight_velocity, float), H)
        wx = np.tile([cfg.weight_position, cfg.weight_position, cfg.weight_heading], H)
        self._p_diag = 2.0 * np.concatenate([wx, wu, np.full(H, cfg.slack_quadratic)])
        self._qp_data = _VectorFunction(self._qp_data_function())
        self._constant_bounds()
        self._two_stage = cfg.eps_first > cfg.eps_abs
        self._setup_solver()

    def _setup_solver(self) -> None:
        """A fresh OSQP solver on the nominal instance. OSQP keeps its last iterate (primal and dual) and its
        adapted ``rho`` from solve to solve; set up anew at :meth:`reset`, an episode's answers do not depend
        on the episodes solved before it in the same process."""
        cfg = self.config
        q, A_data, lo, hi = self._parameters(self._nominal())
        first_abs, first_rel = (cfg.eps_first, cfg.eps_first) if self._two_stage else (cfg.eps_abs, cfg.eps_rel)
        pattern = self._A_pattern
        self._solver = osqp.OSQP()
        self._solver.setup(
            sp.diags(self._p_diag, format="csc"), q,
            sp.csc_matrix((A_data, pattern.indices, pattern.indptr), shape=pattern.shape), lo, hi,
            verbose=False, eps_abs=first_abs, eps_rel=first_rel, max_iter=cfg.max_iter,
            polishing=cfg.polish, polish_refine_iter=cfg.polish_refine_iter, warm_starting=True,
            check_termination=cfg.check_termination,
        )
        self._osqp = _OSQPCore(self._solver)

    def _nominal(self) -> Linearization:
        H, R = self.config.horizon, self.n_rows
        return Linearization(np.zeros((H, 3)), np.zeros((H, 3)), np.zeros((H + 1, 3)), np.zeros((H, 3)),
                             np.zeros(3), self._row_step.copy(), np.full((R, 2), 1e3), np.zeros(R),
                             np.zeros(R, dtype=bool), np.zeros((R, 2)))

    def _qp_data_function(self) -> ca.Function:
        """casadi Function ``theta -> [A data in CSC order; dynamics offsets d (3H); keep-out rhs (R)]``.

        ``theta`` packs ``x_bar[1:]`` (3H), ``u_bar`` (3H), keep-out anchors (2R), centres (2R), radii (R)
        and the active mask (R). ``A_k, B_k`` are casadi Jacobians of :func:`casadi_step`, the keep-out normals
        Jacobians of :func:`keepout_function`; inactive rows get zero normals (if_else, no NaN leaks).
        """
        cfg = self.config
        H, R = cfg.horizon, self.n_rows
        step, keepout = casadi_step(cfg.dt), keepout_function()
        theta = ca.SX.sym("theta", 6 * H + 6 * R)
        xb = ca.reshape(theta[:3 * H], 3, H)
        ub = ca.reshape(theta[3 * H:6 * H], 3, H)
        anchors = ca.reshape(theta[6 * H:6 * H + 2 * R], 2, R)
        centres = ca.reshape(theta[6 * H + 2 * R:6 * H + 4 * R], 2, R)
        radii = theta[6 * H + 4 * R:6 * H + 5 * R]
        active = theta[6 * H + 5 * R:]
        xs, us = ca.SX.sym("x", 3), ca.SX.sym("u", 3)
        nxt = step(xs, us)
        jac = ca.Function("step_jacobians", [xs, us], [nxt, ca.jacobian(nxt, xs), ca.jacobian(nxt, us)])
        g_fun = keepout
        a_blocks, b_blocks, offsets = [], [], []
        for k in range(H):
            x_prev = ca.DM.zeros(3) if k == 0 else xb[:, k - 1]
            f, ja, jb = jac(x_prev, ub[:, k])
            offsets.append(f - ca.mtimes(ja, x_prev) - ca.mtimes(jb, ub[:, k]))
            if k:
                a_blocks += [-ja[i, j] for i in range(3) for j in range(3)]
            b_blocks += [-jb[i, j] for i in range(3) for j in range(3)]
        ko_values, ko_rhs = [], []
        for j in range(R):
            pb = anchors[:, j]
            g, dg = g_fun(pb, centres[:, j])
            n0, n1 = ca.if_else(active[j], dg[0], 0), ca.if_else(active[j], dg[1], 0)
            ko_values += [n0, n1, ca.SX(1.0)]
            ko_rhs.append(ca.if_else(active[j], radii[j] - g + n0 * pb[0] + n1 * pb[1], 0))
        ones = [ca.SX(1.0)] * (3 * H)
        acc = [ca.SX(v) for v in self._acc_values(H)]
        values = ones + a_blocks + b_blocks + ko_values + ones + acc + [ca.SX(1.0)] * H
        csc = [None] * len(values)
        for entry, position in enumerate(self._entry_pos):
            csc[position] = values[entry]
        return ca.Function("qp_data", [theta], [ca.densify(ca.vertcat(*csc, *offsets, *ko_rhs))])

    def _parameters(self, lin: Linearization) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``q``, A's data (CSC order), ``l``, ``u`` of the QP for one linearisation."""
        H = self.config.horizon
        A_data, d, ko_rhs = self._qp_data_values(lin)
        lo, hi = self._lo.copy(), self._hi.copy()
        lo[:3 * H] = hi[:3 * H] = d
        lo[self._ko_row0:self._box_row0] = np.where(lin.active, ko_rhs, -OSQP_INFTY)
        lo[self._acc_row0:self._acc_row0 + 3] += lin.v0
        hi[self._acc_row0:self._acc_row0 + 3] += lin.v0
        q = self._q.copy()
        q[:3 * H] *= lin.x_prop.reshape(-1)
        q[3 * H:6 * H] *= lin.u_prop.reshape(-1)
        return q, A_data, lo, hi

    def _qp_data_values(self, lin: Linearization) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A's data (CSC order), dynamics offsets (3H) and keep-out rhs (R): the casadi Function of the
        model's symbols (:meth:`_qp_data_function`) evaluated at the linearisation."""
        H, R = self.config.horizon, self.n_rows
        out = self._qp_data(lin.x_bar[1:].reshape(-1), lin.u_bar.reshape(-1), lin.anchors.reshape(-1),
                            lin.centres.reshape(-1), lin.radii, lin.active)
        n_a = len(out) - 3 * H - R  # one output: A data, then d (3H), then keep-out rhs (R)
        return out[:n_a], out[n_a:n_a + 3 * H], out[n_a + 3 * H:]

    def _constant_bounds(self) -> None:
        """Bounds and linear-cost factors that do not change between calls."""
        cfg = self.config
        H, R = cfg.horizon, self.n_rows
        vmax = np.tile(np.asarray(cfg.max_speed, float), H)
        dv = np.tile(np.asarray(cfg.max_accel, float) * cfg.dt, H)
        self._lo = np.concatenate([np.zeros(3 * H), np.full(R, -OSQP_INFTY), -vmax, -dv, np.zeros(H)])
        self._hi = np.concatenate([np.zeros(3 * H), np.full(R, OSQP_INFTY), vmax, dv, np.full(H, cfg.max_slack)])
        wu = np.asarray(cfg.weight_velocity, float)
        wx = np.array([cfg.weight_position, cfg.weight_position, cfg.weight_heading])
        self._q = np.concatenate([np.tile(-2.0 * wx, H), np.tile(-2.0 * wu, H), np.full(H, cfg.slack_linear)])

    @staticmethod
    def _acc_values(H: int) -> list[float]:
        vals: list[float] = []
        for k in range(H):
            for _ in range(3):
                vals += [1.0] if k == 0 else [1.0, -1.0]
        return vals

    # ----------------------------------------------------------------------------------------------
    def linearize(self, waypoints: np.ndarray, state: RobotState, obstacles: Obstacles,
                  u_bar: np.ndarray | None = None) -> Linearization:
        """The QP instance for a proposal (H, 3) at the linearisation point ``u_bar`` (H, 3)
        (default: the proposal projected onto the speed/acceleration bounds)."""
        return self._linearize_at(self._call_data(waypoints, state, obstacles), u_bar)

    def _call_data(self, waypoints: np.ndarray, state: RobotState, obstacles: Obstacles,
                   discs: list[tuple[np.ndarray, np.ndarray] | None] | None = None) -> _CallData:
        """What every SQP iterate of one call shares: the proposal, the current velocity, the opponent's
        and the target's rows (``discs``: their :func:`step_discs`, if already computed) and the usable
        obstacle points."""
        cfg = self.config
        H = cfg.horizon
        w = np.asarray(waypoints, dtype=float).reshape(H, 3)
        v0 = np.clip(np.asarray(state.velocity, dtype=float).reshape(3), -self._vmax, self._vmax)
        u_prop = waypoints_to_velocities(w, cfg.dt)
        x_prop = np.column_stack([w[:, :2], unwrap_headings(w)])
        R = self.n_rows
        centres = np.zeros((R, 2))
        radii = np.zeros(R)
        active = np.zeros(R, dtype=bool)
        for offset, disc in enumerate(step_discs(obstacles, cfg) if discs is None else discs):
            if disc is not None:
                rows = self._step_rows + offset
                centres[rows], radii[rows], active[rows] = disc[0], disc[1] + cfg.backoff, True
        return _CallData(u_prop, x_prop, v0, centres, radii, active, _finite_points(obstacles.points))

    def _linearize_at(self, call: _CallData, u_bar: np.ndarray | None) -> Linearization:
        cfg = self.config
        M = cfg.n_obstacle_points
        if u_bar is None:
            u_bar = project_velocities(call.u_prop, call.v0, cfg)
        x_bar = np.vstack([np.zeros(3), rollout(u_bar, cfg.dt, wrap=False)])
        centres, radii, active = call.centres.copy(), call.radii.copy(), call.active.copy()
        points = call.points
        if len(points):
            gap = points[None, :, :] - x_bar[1:, None, :2]
            dist = np.sqrt(np.einsum("hpc,hpc->hp", gap, gap))  # (H, P)
            chosen = select_points_per_step(points, dist, M, cfg.obstacle_range, cfg.point_separation)  # (H, M)
            use = chosen >= 0
            rows = self._point_rows[use]
            centres[rows], active[rows] = points[chosen[use]], True
            radii[rows] = cfg.robot_radius + cfg.margin + cfg.backoff
        anchors = tunnel_aware_anchors(x_bar[:, :2], self._row_step, centres,
                                       radii - cfg.backoff - cfg.clearance_tolerance)
        # an anchor on a centre has no normal: step off it toward the start (or backwards)
        off = anchors - centres
        bad = active & (np.einsum("rc,rc->r", off, off) < 1e-12)
        if np.any(bad):
            away = -centres[bad]
            norm = np.linalg.norm(away, axis=1, keepdims=True)
            away = np.where(norm > 1e-6, away / np.maximum(norm, 1e-12), np.array([[-1.0, 0.0]]))
            anchors[bad] = centres[bad] + 1e-3 * away
        return Linearization(call.u_prop, call.x_prop, x_bar, u_bar, call.v0, self._row_step, centres, radii, active,
                             anchors)

    def solve_qp(self, lin: Linearization) -> QPSolution:
        """Update the QP's parameters to ``lin``, warm-start from the linearisation point, solve with OSQP.

        With ``eps_first > eps_abs`` the solve runs in two stages: to ``eps_first``, then, unless polishing
        succeeded or the residuals already meet ``eps_abs``, on from that iterate to ``eps_abs``/``eps_rel``."""
        cfg = self.config
        H = cfg.horizon
        q, A_data, lo, hi = self._parameters(lin)
        self._osqp.update(q, lo, hi, A_data)
        guess = np.concatenate([lin.x_bar[1:].reshape(-1), lin.u_bar.reshape(-1), np.zeros(H)])
        self._osqp.warm_start(guess)
        x, y, info = self._osqp.solve()
        solve_time, iterations, rho_updates = info.solve_time + info.polish_time, info.iter, info.rho_updates
        if self._two_stage and info.status in ("solved", "solved inaccurate") \
                and not self._is_optimal(x, y, info, A_data, lo, hi):
            self._solver.update_settings(eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel)
            x, _, info = self._osqp.solve()
            self._solver.update_settings(eps_abs=cfg.eps_first, eps_rel=cfg.eps_first)
            solve_time, iterations = solve_time + info.solve_time + info.polish_time, iterations + info.iter
            rho_updates += info.rho_updates
        z = np.asarray(x, dtype=float)
        if z.shape != (self.n_var,) or not np.all(np.isfinite(z)):
            z = np.full(self.n_var, np.nan)
        return QPSolution(u=z[3 * H:6 * H].reshape(H, 3), x=z[:3 * H].reshape(H, 3), slack=z[6 * H:],
                          status=str(info.status), solve_time=float(solve_time), iterations=int(iterations),
                          rho_updates=int(rho_updates))

    def _is_optimal(self, x: np.ndarray, y: np.ndarray, info: Any, A_data: np.ndarray, lo: np.ndarray,
                    hi: np.ndarray) -> bool:
        """Whether OSQP's answer ``(x, y)`` is a KKT point to ``eps_abs``: its primal and dual residuals
        (of the polished point when polishing succeeded) are within it, and each multiplier has the sign of
        the bound its row sits at (``y_i > 0`` only at ``hi_i``, ``y_i < 0`` only at ``lo_i``). An ADMM
        iterate has the right signs by construction (its ``y`` is ``rho`` times the step its projection
        onto the bounds removed); a polished point is checked."""
        tol = self.config.eps_abs
        if max(info.prim_res, info.dual_res) > tol:
            return False
        if info.status_polish != 1:
            return True
        ax = np.bincount(self._A_rows, weights=A_data * x[self._A_cols], minlength=self.n_con)
        gap = np.where(y > 0.0, hi - ax, ax - lo)  # distance from the bound the multiplier's sign names
        return np.count_nonzero((np.abs(y) > tol) & (gap > tol)) == 0  # (count_nonzero: the cheapest any())

    # ----------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous certified plan and the solver's state (call at episode start)."""
        self._previous = None
        self.last_info = {}
        self._setup_solver()

    def certify(self, waypoints: np.ndarray, state: RobotState, obstacles: Obstacles) -> CertifiedPlan:
        """Certified velocity plan for a proposal (H, 3); never raises (fallback on any failure)."""
        self.stats["calls"] += 1
        start = time.perf_counter()
        try:
            plan, info = self._certify(waypoints, state, obstacles)
        except Exception as error:  # noqa: BLE001 - the filter must never raise inside an episode
            plan, info = None, {"reason": f"{type(error).__name__}: {error}", "iterations": 0}
        if plan is None:
            plan = self._fallback(state, obstacles, waypoints)
            info.setdefault("reason", "unknown")
        self.stats[plan.source] = self.stats.get(plan.source, 0) + 1
        info.update(source=plan.source, success=plan.success, wall_time=time.perf_counter() - start)
        self.last_info = info
        self._previous = plan
        return plan

    def _certify(self, waypoints: np.ndarray, state: RobotState, obstacles: Obstacles) -> tuple[CertifiedPlan | None, dict]:
        cfg = self.config
        w = np.asarray(waypoints, dtype=float)
        if w.shape != (cfg.horizon, 3) or not np.all(np.isfinite(w)):
            return None, {"reason": f"proposal must be finite with shape ({cfg.horizon}, 3), got {w.shape}", "iterations": 0}
        velocity = np.asarray(state.velocity, dtype=float)
        if velocity.shape != (3,):
            return None, {"reason": f"robot velocity must have shape (3,), got {velocity.shape}", "iterations": 0}
        if not np.all(np.isfinite(velocity)):
            return None, {"reason": "robot velocity is not finite", "iterations": 0}
        opp = obstacles.opponent
        if opp is not None and not (np.all(np.isfinite(opp.position)) and np.all(np.isfinite(opp.velocity))
                                    and np.all(np.isfinite(opp.covariance))):
            return None, {"reason": "opponent belief is not finite", "iterations": 0}
        target = obstacles.target
        if target is not None and not (np.all(np.isfinite(target.position)) and np.all(np.isfinite(target.velocity))):
            return None, {"reason": "target belief is not finite", "iterations": 0}
        discs = step_discs(obstacles, cfg)
        steps, centres, radii = keepout_targets(obstacles, cfg, discs)
        call = self._call_data(w, state, obstacles, discs)
        info: dict = {"iterations": 0, "solve_time": 0.0}
        if cfg.skip_clear_qp:
            plan = self._clear_proposal(call, steps, centres, radii)
            if plan is not None:
                info.update(status="proposal clear (QP optimum known, not solved)", cost=0.0, best_iteration=0,
                            clearance=float(np.min(clearance(plan.waypoints, steps, centres, radii), initial=np.inf)))
                return plan, info
        best = self._sqp(call, self._first_linearization(call, (steps, centres, radii)), steps, centres, radii, info)
        if best is None and cfg.brake_restart:
            first = dict(info)
            best = self._sqp(call, brake_velocities(call.v0, cfg.horizon, cfg.dt, cfg.max_accel), steps, centres,
                             radii, info)
            info["restart"] = {k: first[k] for k in ("iterations", "status", "reason") if k in first}
        if cfg.detour_correction > 0 and discs[0] is not None and (
                best is None or best.correction > cfg.detour_correction):
            best = self._detour(call, w, discs[0], best, steps, centres, radii, info)
        if best is not None:
            info.pop("reason", None)
        return best, info

    def _sqp(self, call: _CallData, u_bar: np.ndarray, steps: np.ndarray, centres: np.ndarray, radii: np.ndarray,
             info: dict) -> CertifiedPlan | None:
        """The certified iterate of least tracking cost of an SQP run from the linearisation point ``u_bar``
        (H, 3), or ``None``; ``info`` gets the iterations, OSQP status, solve time and cost."""
        cfg = self.config
        before = None
        best: CertifiedPlan | None = None
        best_cost = np.inf
        for iteration in range(cfg.sqp_iterations):
            lin = self._linearize_at(call, u_bar)
            sol = self.solve_qp(lin)
            info.update(iterations=iteration + 1, status=sol.status, solve_time=info["solve_time"] + sol.solve_time)
            slack = float(np.max(sol.slack, initial=0.0)) if np.all(np.isfinite(sol.slack)) else np.inf
            if sol.status not in ("solved", "solved inaccurate") or not np.all(np.isfinite(sol.u)) \
                    or slack > cfg.max_slack + 1e-6:
                info["reason"] = f"OSQP status {sol.status!r}" if sol.status not in ("solved", "solved inaccurate") \
                    else f"keep-out slack {slack:.3f} m > max_slack"
                break
            u = project_velocities(sol.u, lin.v0, cfg)  # removes solver-tolerance excursions only
            poses = rollout(u, cfg.dt)
            worst = float(np.min(clearance(poses, steps, centres, radii), initial=np.inf))
            certified = worst >= -(max(slack, 0.0) + cfg.clearance_tolerance)
            stalled = False
            if certified:
                cost = plan_cost(u, poses, lin, cfg)
                stalled = best is not None and cost > (1.0 - cfg.sqp_cost_tolerance) * best_cost
                if best is None or cost < best_cost:
                    best, best_cost = CertifiedPlan(u, poses, True, float(np.linalg.norm(u - lin.u_prop)),
                                                    max(slack, 0.0), "qp"), cost
                    info.update(clearance=worst, cost=cost, best_iteration=iteration + 1)
                if stalled:
                    break  # a certified iterate that barely improves on the best: the SQP has settled
            else:
                info["reason"] = f"rollout violates a keep-out radius by {-worst:.4f} m"
            if np.max(np.abs(u - lin.u_bar)) <= cfg.sqp_tolerance:
                break  # converged: the linearisation point reproduces itself
            if before is not None and np.max(np.abs(u - before)) <= cfg.sqp_tolerance:
                break  # a 2-cycle (the anchors switch back and forth): the best of the two is kept
            before, u_bar = lin.u_bar, (u if certified else 0.5 * (lin.u_bar + u))
        return best

    def _detour(self, call: _CallData, waypoints: np.ndarray, opponent: tuple[np.ndarray, np.ndarray],
                best: CertifiedPlan | None, steps: np.ndarray, centres: np.ndarray, radii: np.ndarray,
                info: dict) -> CertifiedPlan | None:
        """``best`` or a certified plan of lower tracking cost from an SQP run at the proposal ``waypoints``
        (H, 3) bent around the ``opponent`` disc (centres (H, 2), radii (H,)) on its left or its right;
        ``info`` gets their solve time and, when one wins, ``detour`` (+1 left, -1 right)."""
        cfg = self.config
        best_cost = info.get("cost", math.inf) if best is not None else math.inf
        for side in (1.0, -1.0):
            bent = detour_waypoints(waypoints, opponent[0], opponent[1] + cfg.detour_clearance, side)
            if bent is None:
                return best  # the proposal stays out of the disc: nothing to go around
            trial: dict = {"iterations": 0, "solve_time": 0.0}
            u_bar = project_velocities(waypoints_to_velocities(bent, cfg.dt), call.v0, cfg)
            plan = self._sqp(call, u_bar, steps, centres, radii, trial)
            info["solve_time"] += trial["solve_time"]
            if plan is not None and trial["cost"] < best_cost:
                best, best_cost = plan, trial["cost"]
                info.update(detour=side, cost=trial["cost"], clearance=trial["clearance"], status=trial["status"])
        return best

    def _clear_proposal(self, call: _CallData, steps: np.ndarray, centres: np.ndarray,
                        radii: np.ndarray) -> CertifiedPlan | None:
        """The proposal itself, certified, when the QP's optimum is known to be it; else ``None``.

        That is the case when the proposal is reachable (its velocities already satisfy the speed and
        acceleration bounds) and every chord of its path up to each keep-out row's step stays at least
        the QP's radius (``radius + backoff``) from that row's centre, for every keep-out disc of the
        clearance check (a superset of the QP's rows). Linearised at the proposal the dynamics are
        exact and no anchor is tunnelled, each tangent half-space contains its chord, so the proposal is
        feasible with zero slack at zero cost: the unique optimum of the strictly convex QP. Its rollout
        clears every radius by ``backoff``, so it also passes the certification test.
        """
        cfg = self.config
        u = call.u_prop
        if np.max(np.abs(project_velocities(u, call.v0, cfg) - u)) > 1e-9:
            return None
        poses = rollout(u, cfg.dt)
        if len(steps):
            path = np.vstack([np.zeros(2), poses[:, :2]])
            dist = point_segment_distance(centres, path[:-1], path[1:]).T  # (K, H): each disc to each chord
            dist[np.arange(1, cfg.horizon + 1)[None, :] > steps[:, None]] = np.inf  # only chords up to the row's step
            if np.any(dist.min(axis=1) < radii + cfg.backoff):
                return None
        return CertifiedPlan(u.copy(), poses, True, 0.0, 0.0, "qp")

    def _first_linearization(self, call: _CallData, targets: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
        """The first SQP linearisation point: the proposal projected onto the bounds, unless its rollout
        breaks a keep-out radius, ``warm_linearization`` is on and the previous certified plan shifted by
        ``replan_dt`` (projected from the current velocity) is still clear: then that plan, which in
        closed loop is near this call's answer (fewer SQP iterations). A clear proposal is always the
        first point, so a safe plan comes back exactly."""
        cfg = self.config
        projected = project_velocities(call.u_prop, call.v0, cfg)
        prev = self._previous
        if not cfg.warm_linearization or prev is None or not prev.success or len(targets[0]) == 0:
            return projected
        if np.min(clearance(rollout(projected, cfg.dt), *targets)) >= -cfg.clearance_tolerance:
            return projected
        shifted = project_velocities(shift_velocities(prev.velocities, cfg.replan_dt, cfg.dt, cfg.max_accel), call.v0, cfg)
        if np.min(clearance(rollout(shifted, cfg.dt), *targets)) >= -cfg.clearance_tolerance:
            return shifted
        return projected

    def _fallback(self, state: RobotState, obstacles: Obstacles, waypoints: np.ndarray) -> CertifiedPlan:
        """The previous plan (certified, or itself a fallback) shifted by ``replan_dt`` if it is still clear
        and reachable from the current velocity, else a brake."""
        cfg = self.config
        velocity = np.asarray(state.velocity, dtype=float).reshape(-1)
        v0 = np.nan_to_num(velocity, nan=0.0, posinf=0.0, neginf=0.0) if velocity.shape == (3,) else np.zeros(3)
        v0 = np.clip(v0, -np.asarray(cfg.max_speed), np.asarray(cfg.max_speed))
        try:
            proposal = waypoints_to_velocities(np.asarray(waypoints, dtype=float).reshape(cfg.horizon, 3), cfg.dt)
            proposal = np.nan_to_num(proposal, nan=0.0, posinf=0.0, neginf=0.0)
        except Exception:  # noqa: BLE001
            proposal = np.zeros((cfg.horizon, 3))
        try:
            steps, centres, radii = keepout_targets(obstacles, cfg)
        except Exception:  # noqa: BLE001
            steps = None
        if self._previous is not None and steps is not None:
            u = shift_velocities(self._previous.velocities, cfg.replan_dt, cfg.dt, cfg.max_accel)
            dv = np.asarray(cfg.max_accel) * cfg.dt
            steps_ok = np.all(np.abs(np.diff(np.vstack([v0, u]), axis=0)) <= dv + 1e-9)
            poses = rollout(u, cfg.dt)
            if steps_ok and np.all(np.isfinite(poses)) and np.min(
                    clearance(poses, steps, centres, radii), initial=np.inf) >= -cfg.clearance_tolerance:
                return CertifiedPlan(u, poses, False, float(np.linalg.norm(u - proposal)), 0.0, "previous")
        u = brake_velocities(v0, cfg.horizon, cfg.dt, cfg.max_accel)
        return CertifiedPlan(u, rollout(u, cfg.dt), False, float(np.linalg.norm(u - proposal)), 0.0, "brake")
