"""Planning benchmark: MPC safety-filter solve time vs casadi+ipopt, and flow-sampling latency.

    taskset -c 0 python benchmarks/planning.py [--episodes 5] [--steps 100] [--random 200] [--repeats 200]
                                               [--policy-episodes 2] [--policy-steps 150]

MPC problems come from closed-loop duel episodes on a tiny kinematic stand-in (not the simulator):
the tracker follows a walking target with the ``pursuit`` proposer through the ``mpc`` filter, an
opponent robot starts 0.5 m ahead and wanders, walls are lidar points. Every call's first QP is
recorded and re-solved, in episode order, by OSQP (the filter's own solver, warm-started) and by ipopt
on the same instances (:class:`~comatrack.planning.mpc_reference.IpoptReference`), in the same run:
each solver in its own passes over the instances, the passes alternating (see :func:`time_solvers`).
A second set of adversarial random instances (opponent placed on the proposed path) is timed the same
way. Policy-like instances: the same stand-in episodes with the obstacles ``TrackingPolicy`` passes (the
opponent belief and the 24 nearest returns of a 120-ray lidar in a room with pillars); and, with
``--policy-episodes``, the certify calls of the real ``classical`` policy in simulated STT and duel-random
episodes. For those, ``certify`` is timed end to end with OSQP and with ipopt as the QP solver (the same
SQP, checks and fallbacks; interleaved call by call), and every QP the calls solve with both solvers.
OSQP and ipopt are both warm-started at the linearisation point; one-time builds are excluded.
Flow latency: the default-size velocity network (untrained weights: latency does not depend on them),
Euler sampling at 5 and 10 steps, batch 1 and 16.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from comatrack.contract import CONTROL_DT, MAX_SPEED, Obstacles, OpponentBelief, ProposerInput, RobotState, TargetBelief
from comatrack.geometry import rotation, wrap_angle
from comatrack.planning.condition import ConditionConfig, condition_dim
from comatrack.planning.flow_model import FlowModelConfig, FlowWaypointModel
from comatrack.planning.flow_proposer import FlowProposer, FlowProposerConfig
from comatrack.planning.kinematics import rollout
from comatrack.planning.mpc import Linearization, MPCConfig, MPCSafetyFilter, QPSolution
from comatrack.planning.mpc_reference import IpoptReference
from comatrack.planning.pursuit import PursuitProposer


def room_points(half: float = 5.0, spacing: float = 0.1) -> np.ndarray:
    """World points (M, 2) on the walls of a square room centred at the origin."""
    s = np.arange(-half, half + 1e-9, spacing)
    return np.vstack([np.column_stack([s, np.full_like(s, -half)]), np.column_stack([s, np.full_like(s, half)]),
                      np.column_stack([np.full_like(s, -half), s]), np.column_stack([np.full_like(s, half), s])])


PILLARS = np.array([[1.0, -1.5, 0.3], [-1.0, 2.0, 0.4], [2.5, 1.5, 0.25]])  # furniture: (x, y, radius) m, world


def lidar_points(pose: np.ndarray, half: float = 5.0, rays: int = 120, max_range: float = 8.0,
                 count: int = 24) -> np.ndarray:
    """Robot-frame points (<= count, 2) of the ``count`` nearest returns of a 360-degree lidar (``rays``
    rays from angle 0) in the square room with :data:`PILLARS`, chosen as ``TrackingPolicy`` does."""
    angles = np.arange(rays) * (2 * np.pi / rays)
    world = pose[2] + angles
    c, s = np.cos(world), np.sin(world)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (half - pose[0]) / c, np.where(c < 0, (-half - pose[0]) / c, np.inf))
        ty = np.where(s > 0, (half - pose[1]) / s, np.where(s < 0, (-half - pose[1]) / s, np.inf))
    ranges = np.minimum(tx, ty)
    for px, py, pr in PILLARS:  # ray-circle intersections
        ox, oy = pose[0] - px, pose[1] - py
        b = ox * c + oy * s
        disc = b * b - (ox * ox + oy * oy - pr * pr)
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        ranges = np.where((disc >= 0) & (t > 0), np.minimum(ranges, t), ranges)
    hit = ranges < max_range - 1e-3
    order = np.argsort(ranges[hit])[:count]
    r, a = ranges[hit][order], angles[hit][order]
    return np.column_stack([r * np.cos(a), r * np.sin(a)])


def episode_problems(rng: np.random.Generator, mpc: MPCSafetyFilter, steps: int, lidar: bool = False,
                     calls: list | None = None) -> tuple[list, list[float], dict]:
    """Run one closed-loop episode; returns the first-QP instances, certify wall times and source counts.

    ``lidar``: obstacles as the policy passes them (the 24 nearest returns of a 120-ray lidar in a room
    with pillars, plus the opponent belief) instead of every wall point within 8 m. ``calls``: each
    certify call's inputs are appended to it (the first with ``reset=True``)."""
    walls = room_points()
    pose = np.array([-3.0, rng.uniform(-1, 1), 0.0])  # tracker (x, y, theta), world
    velocity = np.zeros(3)
    route = np.array([[rng.uniform(-1, 1), rng.uniform(-2, 2)], [3.5, rng.uniform(-3, 3)], [rng.uniform(-3, 3), 3.5]])
    target = pose[:2] + np.array([2.0, 0.0])
    leg = 0
    opp = pose[:2] + np.array([0.5 + 2 * 0.3, 0.0])  # 0.5 m gap ahead of the tracker, radii 0.3 m
    opp_vel = np.zeros(2)
    proposer = PursuitProposer()
    mpc.reset()
    problems, times, sources = [], [], {}
    for step in range(steps):
        # world -> robot frame
        R = rotation(pose[2])
        t_rel, o_rel = (target - pose[:2]) @ R, (opp - pose[:2]) @ R
        heading = route[leg] - target
        t_vel = 1.0 * heading / max(np.linalg.norm(heading), 1e-9)
        belief = TargetBelief(t_rel, t_vel @ R, np.eye(4) * 0.02, True, 0, 1.0)
        opponent = OpponentBelief(o_rel, opp_vel @ R, np.diag([0.01, 0.01, 0.04, 0.04]), True, 0)
        if lidar:
            points = lidar_points(pose)
        else:
            points = (walls - pose[:2]) @ R
            points = points[np.linalg.norm(points, axis=1) < 8.0]
        inputs = ProposerInput((belief,), opponent, np.zeros(1), np.zeros(1), 10.0)
        proposal = proposer.propose(inputs)
        obstacles = Obstacles(opponent, points)
        state = RobotState(velocity.copy())
        problems.append(mpc.linearize(proposal, state, obstacles))
        if calls is not None:
            calls.append((proposal, state, obstacles, step == 0))
        start = time.perf_counter()
        plan = mpc.certify(proposal, state, obstacles)
        times.append(time.perf_counter() - start)
        sources[plan.source] = sources.get(plan.source, 0) + 1
        # advance the world by one control step
        velocity = plan.velocities[0]
        pose = np.concatenate([pose[:2] + CONTROL_DT * rotation(pose[2] + 0.5 * CONTROL_DT * velocity[2]) @ velocity[:2],
                               [wrap_angle(pose[2] + CONTROL_DT * velocity[2])]])
        target = target + CONTROL_DT * t_vel
        if np.linalg.norm(route[leg] - target) < 0.2:
            leg = min(leg + 1, len(route) - 1)
        opp_vel = np.clip(opp_vel + rng.normal(0, 0.3, 2), -1.0, 1.0)
        opp = np.clip(opp + CONTROL_DT * opp_vel, -4.5, 4.5)
    return problems, times, sources


def random_problems(rng: np.random.Generator, mpc: MPCSafetyFilter, n: int) -> list[Linearization]:
    """Adversarial instances: the opponent placed (with noise) where a random smooth proposal will be."""
    vmax = np.array(MAX_SPEED)
    out = []
    for _ in range(n):
        v = np.array([rng.uniform(0.0, 1.8), rng.uniform(-0.5, 0.5), rng.uniform(-1.0, 1.0)])
        waypoints = rollout(np.clip(v + np.cumsum(rng.normal(0.0, 0.3, (5, 3)), axis=0), -vmax, vmax))
        k = int(rng.integers(1, 6))
        ov = rng.uniform(-1.0, 1.0, 2)
        opponent = OpponentBelief(waypoints[k - 1, :2] + rng.normal(0.0, 0.2, 2) - ov * 0.2 * k, ov,
                                  np.diag(rng.uniform(0.0, 0.02, 4)), True, 0)
        out.append(mpc.linearize(waypoints, RobotState(v), Obstacles(opponent, rng.uniform(-4, 4, (30, 2)))))
    return out


def timed_pass(solve, problems: list[Linearization], times: list[float]) -> list:
    """``solve`` each instance in order, appending each wall time (s) to ``times``; the answers."""
    answers = []
    for lin in problems:
        tick = time.perf_counter()
        answers.append(solve(lin))
        times.append(time.perf_counter() - tick)
    return answers


def time_solvers(mpc: MPCSafetyFilter, reference: IpoptReference, problems: list[Linearization],
                 rounds: int = 2) -> dict:
    """Wall time (s) per instance of OSQP (parameter update + warm-started solve, the instances in order)
    and of ipopt (warm-started at the same linearisation point), plus their agreement.

    Main figures: each solver in its own pass over the instances, the passes alternating for ``rounds``
    rounds so that machine noise loads both alike (times pooled). Also reported: one pass interleaved
    instance by instance, where ipopt's larger working set runs between two OSQP solves and OSQP pays
    for refilling the caches (about twice its own time on these problems)."""
    osqp_t, ipopt_t, ours, theirs = [], [], [], []
    for round_ in range(rounds):
        answers = timed_pass(mpc.solve_qp, problems, osqp_t)
        ours = answers if round_ == 0 else ours
        answers = timed_pass(reference.solve, problems, ipopt_t)
        theirs = answers if round_ == 0 else theirs
    osqp_i, ipopt_i = [], []
    for lin in problems:
        tick = time.perf_counter()
        mpc.solve_qp(lin)
        osqp_i.append(time.perf_counter() - tick)
        tick = time.perf_counter()
        reference.solve(lin)
        ipopt_i.append(time.perf_counter() - tick)
    agree = sum(ok == (sol.status == "solved") for sol, (_, _, _, ok) in zip(ours, theirs))
    disagree = [f"{sol.status}/ipopt {'ok' if ok else 'failed'}" for sol, (_, _, _, ok) in zip(ours, theirs)
                if ok != (sol.status == "solved")]
    diffs = [float(np.max(np.abs(sol.u - u_ref))) for sol, (u_ref, _, _, ok) in zip(ours, theirs)
             if ok and sol.status == "solved"]
    return {"osqp": np.array(osqp_t), "ipopt": np.array(ipopt_t), "osqp_interleaved": np.array(osqp_i),
            "ipopt_interleaved": np.array(ipopt_i), "max_diff": max(diffs, default=float("nan")),
            "agree": agree, "disagree": disagree, "n": len(problems), "solved": len(diffs)}


class IpoptQPFilter(MPCSafetyFilter):
    """The ``mpc`` filter with every QP solved by ipopt instead of OSQP (same SQP, checks and fallbacks),
    so its ``certify`` is the same problem as the OSQP filter's, solved by the baseline."""

    def __init__(self, config: MPCConfig, reference: IpoptReference) -> None:
        super().__init__(config)
        self._reference = reference

    def solve_qp(self, lin: Linearization) -> QPSolution:
        start = time.perf_counter()
        u, x, slack, ok = self._reference.solve(lin)
        return QPSolution(u, x, slack, "solved" if ok else "infeasible (ipopt)", time.perf_counter() - start)


def replay_certify(mpc: MPCSafetyFilter, calls: list) -> tuple[np.ndarray, list, list[int]]:
    """Wall time (s) of each recorded certify call, replayed in order (reset at episode starts), the
    plans, and the QPs solved per call."""
    times, plans, qps = [], [], []
    for proposal, state, obstacles, reset in calls:
        if reset:
            mpc.reset()
        start = time.perf_counter()
        plans.append(mpc.certify(proposal, state, obstacles))
        times.append(time.perf_counter() - start)
        qps.append(int(mpc.last_info.get("iterations", 0)))
    return np.array(times), plans, qps


def compare_certify(mpc: MPCSafetyFilter, reference: IpoptReference, calls: list) -> dict:
    """``certify`` on recorded calls with OSQP and with ipopt as the QP solver (interleaved call by call,
    each filter in its own episode order), and every QP those calls solve (all SQP iterates) timed
    with both solvers."""
    qps: list[Linearization] = []
    solve = mpc.solve_qp
    mpc.solve_qp = lambda lin: (qps.append(lin), solve(lin))[1]  # record every QP of a replay
    try:
        replay_certify(mpc, calls)
    finally:
        del mpc.solve_qp
    ipopt_filter = IpoptQPFilter(mpc.config, reference)
    osqp_t, osqp_plans, n_qp, ipopt_t, ipopt_plans = [], [], [], [], []
    for k in range(len(calls)):
        t, plans, n = replay_certify(mpc, calls[k:k + 1])
        osqp_t.append(t[0]), osqp_plans.append(plans[0]), n_qp.append(n[0])
        t, plans, _ = replay_certify(ipopt_filter, calls[k:k + 1])
        ipopt_t.append(t[0]), ipopt_plans.append(plans[0])
    same = sum(a.source == b.source for a, b in zip(osqp_plans, ipopt_plans))
    diff = max((float(np.max(np.abs(a.velocities - b.velocities))) for a, b in zip(osqp_plans, ipopt_plans)
                if a.source == b.source == "qp"), default=float("nan"))
    return {"certify_osqp": np.array(osqp_t), "certify_ipopt": np.array(ipopt_t), "qp": time_solvers(mpc, reference, qps),
            "qps_per_call": np.array(n_qp), "same_source": same, "plan_diff": diff, "n": len(calls),
            "points": float(np.mean([len(c[2].points) for c in calls]))}


def policy_like(rng: np.random.Generator, mpc: MPCSafetyFilter, reference: IpoptReference, episodes: int,
                steps: int) -> dict:
    """Policy-like instances: closed-loop duel episodes on the stand-in whose obstacles are what
    ``TrackingPolicy`` passes (the opponent belief and the 24 nearest lidar returns)."""
    calls: list = []
    for _ in range(episodes):
        episode_problems(rng, mpc, steps, lidar=True, calls=calls)
    return compare_certify(mpc, reference, calls)


def policy_calls(episodes: int, max_steps: int, suites: tuple[str, ...] = ("stt", "duel-random")) -> list:
    """The certify calls of the real ``classical`` TrackingPolicy in simulated episodes (test split)."""
    from comatrack.policy import TrackingPolicy, preset  # the simulator only for this optional set
    from comatrack.sim.env import TrackEnv

    calls: list = []
    for suite in suites:
        env = TrackEnv(suite=suite, split="test", max_steps=max_steps, episode_count=episodes)
        policy = TrackingPolicy(preset("classical"))
        certify, first = policy.safety.certify, [True]

        def record(waypoints, state, obstacles, certify=certify, first=first):
            calls.append((np.array(waypoints, dtype=float), state, obstacles, first[0]))
            first[0] = False
            return certify(waypoints, state, obstacles)

        policy.safety.certify = record
        for index in range(episodes):
            obs, info = env.reset(options={"episode_index": index})
            policy.reset()
            first[0] = True
            while True:
                obs, _, terminated, truncated, info = env.step(policy.act(obs))
                if terminated or truncated:
                    break
        env.close()
    return calls


def report_certify(name: str, result: dict) -> None:
    co, ci, n_qp = result["certify_osqp"], result["certify_ipopt"], result["qps_per_call"]
    print(f"  {name} ({result['n']} certify calls; opponent + {result['points']:.0f} obstacle points on "
          f"average; QPs per call: mean {n_qp.mean():.2f}, none for {np.mean(n_qp == 0):.0%}, max {n_qp.max()})")
    print(f"    certify() with OSQP            p50 {pct(co, 50):7.3f} ms   p99 {pct(co, 99):7.3f} ms")
    print(f"    certify() with ipopt as solver p50 {pct(ci, 50):7.3f} ms   p99 {pct(ci, 99):7.3f} ms   "
          f"(same plan source {result['same_source']}/{result['n']}; max |u_osqp - u_ipopt| "
          f"{result['plan_diff']:.1e})")
    print(f"    ratio ipopt/OSQP: p50 {np.percentile(ci, 50) / np.percentile(co, 50):6.1f}x   "
          f"p99 {np.percentile(ci, 99) / np.percentile(co, 99):6.1f}x")
    solving = n_qp > 0  # the p50 above falls among calls that solve nothing when most do: these are the others
    if solving.any():
        so, si = co[solving], ci[solving]
        print(f"    calls that solve a QP ({solving.sum()}): OSQP p50 {pct(so, 50):7.3f} ms  p99 {pct(so, 99):7.3f} ms; "
              f"ipopt p50 {pct(si, 50):7.3f} ms  p99 {pct(si, 99):7.3f} ms; ratio p50 "
              f"{np.percentile(si, 50) / np.percentile(so, 50):5.1f}x  p99 {np.percentile(si, 99) / np.percentile(so, 99):5.1f}x")
    report_mpc(f"{name}, every QP solved (all SQP iterates)", result["qp"])


def pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) * 1e3


def report_mpc(name: str, result: dict) -> None:
    o, i = result["osqp"], result["ipopt"]
    oi, ii = result["osqp_interleaved"], result["ipopt_interleaved"]
    print(f"  {name}: {result['n']} QPs ({result['solved']} feasible; OSQP and ipopt agree on feasibility "
          f"{result['agree']}/{result['n']}{' ' + str(result['disagree']) if result['disagree'] else ''}; "
          f"max |u_osqp - u_ipopt| = {result['max_diff']:.1e})")
    print(f"    OSQP   p50 {pct(o, 50):7.3f} ms   p99 {pct(o, 99):7.3f} ms")
    print(f"    ipopt  p50 {pct(i, 50):7.3f} ms   p99 {pct(i, 99):7.3f} ms")
    print(f"    ratio ipopt/OSQP: p50 {np.percentile(i, 50) / np.percentile(o, 50):6.1f}x   "
          f"p99 {np.percentile(i, 99) / np.percentile(o, 99):6.1f}x   (each solver in its own passes)")
    print(f"    interleaved instance by instance: OSQP p50 {pct(oi, 50):.3f} ms, ipopt p50 {pct(ii, 50):.3f} ms, "
          f"ratio p50 {np.percentile(ii, 50) / np.percentile(oi, 50):.1f}x (OSQP refills the caches ipopt evicted)")


def flow_latency(repeats: int) -> dict:
    """p50 latency (ms) of Euler sampling for (steps, batch) in {5, 10} x {1, 16}, and of ``propose``."""
    condition = ConditionConfig()
    torch.manual_seed(0)
    model = FlowWaypointModel(FlowModelConfig(cond_dim=condition_dim(condition))).eval()
    generator = torch.Generator().manual_seed(0)
    out = {}
    for steps in (5, 10):
        for batch in (1, 16):
            cond = torch.randn(batch, model.config.cond_dim, generator=generator)
            model.sample(cond, steps, generator)  # warm-up
            times = []
            for _ in range(repeats):
                start = time.perf_counter()
                model.sample(cond, steps, generator)
                times.append(time.perf_counter() - start)
            out[(steps, batch)] = (pct(np.array(times), 50), pct(np.array(times), 99))
    proposer = FlowProposer(FlowProposerConfig(n_steps=10), model=model)
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    inputs = ProposerInput(tuple(TargetBelief(np.array([3.0, 0.1 * i]), np.array([0.5, 0.0]), np.eye(4) * 0.02, True, 0,
                                              0.9) for i in range(8)),
                           OpponentBelief(np.array([1.0, 1.0]), np.zeros(2), np.eye(4) * 0.01, True, 0),
                           np.full(360, 6.0), angles, 10.0)
    proposer.propose(inputs)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        proposer.propose(inputs)
        times.append(time.perf_counter() - start)
    out["propose"] = (pct(np.array(times), 50), pct(np.array(times), 99))
    return out


def run(episodes: int = 5, steps: int = 100, random: int = 200, repeats: int = 200, seed: int = 0,
        policy_episodes: int = 0, policy_steps: int = 150) -> dict:
    """Run the benchmark, print its figures and return them."""
    torch.set_num_threads(1)
    rng = np.random.default_rng(seed)
    config = MPCConfig()
    mpc, reference = MPCSafetyFilter(config), IpoptReference(config)
    problems, certify_times, sources = [], [], {}
    for _ in range(episodes):
        p, t, s = episode_problems(rng, mpc, steps)
        problems += p
        certify_times += t
        for k, v in s.items():
            sources[k] = sources.get(k, 0) + v
    closed_loop = time_solvers(mpc, reference, problems)
    adversarial = time_solvers(mpc, reference, random_problems(rng, mpc, random))
    policy = policy_like(rng, mpc, reference, episodes, steps)
    real = compare_certify(mpc, reference, policy_calls(policy_episodes, policy_steps)) if policy_episodes else None
    flow = flow_latency(repeats)
    ct = np.array(certify_times)
    print(f"load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs (compare ratios, not ms)")
    print("MPC safety filter (casadi model, OSQP QP; H=5, dt=0.2 s)")
    print(f"  certify() wall time over {len(ct)} closed-loop calls: p50 {pct(ct, 50):.3f} ms  p99 {pct(ct, 99):.3f} ms"
          f"  (plans by source: {sources})")
    report_mpc("closed-loop duel episodes, first QP of each call", closed_loop)
    report_mpc("adversarial random instances", adversarial)
    report_certify("policy-like duel episodes on the stand-in", policy)
    if real is not None:
        report_certify("real classical TrackingPolicy, STT + duel-random", real)
    print("Flow proposer sampling latency (default net: hidden 256, depth 3; torch threads 1)")
    for (steps_, batch), (p50, p99) in ((k, v) for k, v in flow.items() if k != "propose"):
        print(f"  Euler {steps_:2d} steps, batch {batch:2d}: p50 {p50:6.2f} ms  p99 {p99:6.2f} ms")
    print(f"  FlowProposer.propose (encode + 10 steps, batch 1): p50 {flow['propose'][0]:.2f} ms  "
          f"p99 {flow['propose'][1]:.2f} ms")
    return {"certify": ct, "closed_loop": closed_loop, "adversarial": adversarial, "policy": policy, "real": real, "flow": flow,
            "sources": sources}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--random", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy-episodes", type=int, default=2,
                        help="episodes per suite (STT, duel-random) of the real classical policy whose certify calls "
                             "are replayed; 0 skips (it runs the simulator)")
    parser.add_argument("--policy-steps", type=int, default=150)
    args = parser.parse_args()
    run(args.episodes, args.steps, args.random, args.repeats, args.seed, args.policy_episodes, args.policy_steps)
