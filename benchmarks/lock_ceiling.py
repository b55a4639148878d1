"""What a perfect target lock would buy: a pipeline policy in closed loop, as is and with its memory's lock
forced onto the track nearest the true target (privileged), or the expert at another follow distance.

    taskset -c 0 python benchmarks/lock_ceiling.py --policy oracle --suite at --episodes 40 [--truth-lock]
                                                  [--set proposer.follow_distance=1.6] [--split val]
    taskset -c 0 python benchmarks/lock_ceiling.py --expert-follow-distance 1.6 --suite at --episodes 40
    taskset -c 0 python benchmarks/lock_ceiling.py --policy learned --suite at --episodes 40 --trace
    taskset -c 0 python benchmarks/lock_ceiling.py --policy learned --suite at --episodes 40 --truth-lock --ending

Runs ``--episodes`` episodes of the split from ``--start`` (default 0) in this process (one torch thread)
and prints SR / TR / CR and how the failures ended. With ``--truth-lock``, after each memory update the
lock moves to the live track (seen within the last 40 steps) nearest the true target when one lies within
0.6 m of it; otherwise the memory's own choice stands. Everything else (perception, proposer, safety
filter) runs unchanged. In duel-competitive the opponent is the ``--policy`` preset as shipped (``--set``
changes the tracker alone).
With ``--trace`` the lock is only watched: each failed episode prints where its lock first left the
true target (:func:`first_slip`) and how. With ``--ending`` each failed episode that ended with the target
stopped prints where the robot stood then (:func:`ending`): the success band asks for 1-3 m with the target
in the front camera's view.
"""

from __future__ import annotations

import argparse
from collections import Counter
from dataclasses import dataclass

import numpy as np
import torch

import comatrack.pipelines  # noqa: F401  (registers the pipeline policies with the bench)
from comatrack.geometry import world_to_body
from comatrack.memory.frames import Frame
from comatrack.policy import TrackingPolicy, preset
from comatrack.sim.bench import BenchConfig, make_env, run_episode
from comatrack.sim.env import TrackEnv
from comatrack.sim.expert import Expert, ExpertConfig

TRUTH_REACH = 0.6
"""Largest distance (m) from the true target at which a track may take the lock."""
TRUTH_MAX_UNSEEN = 40
"""Tracks unseen for longer than this (steps) never take the lock."""
SLIP_ERROR = 1.0
"""Distance (m) between the locked track and the true target above which the lock counts as off target."""
SLIP_STEPS = 5
"""Consecutive off-target steps that make a slip."""
SIGHT_REACH = 0.35
"""Distance (m) from the straight line robot -> target within which another person counts as in the way."""


class TruthLock:
    """Drives ``policy`` with its ``kalman`` memory's target selector wrapped so that the lock follows the
    true target (a bench policy: ``reset()``, ``(observation, info) -> action``). With ``force=False`` the
    lock is left alone and only watched: ``trace`` holds one :class:`LockStep` per memory update."""

    def __init__(self, policy: TrackingPolicy, env: TrackEnv, force: bool = True) -> None:
        self.policy, self.memory, self.env, self.force = policy, policy.memory, env, force
        self._select = self.memory.selector.step
        self.odometry = np.zeros(3)
        self.trace: list[LockStep] = []
        self.memory.selector.step = self.step

    def true_target(self) -> np.ndarray:
        """The true target (2,) in the memory's odometry frame (m)."""
        in_robot = world_to_body(self.env.sim.target.position[None], self.env.sim.robots["tracker"].pose)
        return Frame(self.odometry).points_to_odom(in_robot)[0]

    def __call__(self, observation, info) -> np.ndarray:
        """The policy's action, with this step's odometry noted for :meth:`true_target`."""
        self.odometry = np.asarray(observation["odometry"], float)
        return self.policy(observation, info)

    def reset(self) -> None:
        self.policy.reset()
        self.trace = []

    def step(self, tracks, rival_d2, informative):
        chosen = self._select(tracks, rival_d2, informative)
        live = [t for t in tracks if t.time_since_update <= TRUTH_MAX_UNSEEN]
        truth = self.true_target()
        nearest = min(live, key=lambda t: float(np.linalg.norm(t.x[:2] - truth))) if live else None
        if nearest is not None and np.linalg.norm(nearest.x[:2] - truth) >= TRUTH_REACH:
            nearest = None
        self.trace.append(LockStep.seen(chosen, nearest, truth))
        if not self.force or nearest is None:
            return chosen
        selector = self.memory.selector
        selector.lock_id, selector.last_xy, selector.last_seen_step = nearest.id, nearest.x[:2].copy(), nearest.last_seen_step
        return nearest


@dataclass(frozen=True)
class LockStep:
    """One memory update as :class:`TruthLock` saw it: the locked track's id, its distance to the true
    target (m; NaN without a lock) and steps since it was last updated, and the track nearest the true
    target within ``TRUTH_REACH`` (None: no such track, the target is not tracked) with its steps unseen
    and its age (steps since it was born)."""

    lock: int | None
    error: float
    lock_unseen: int | None
    target_track: int | None
    target_unseen: int | None
    target_age: int | None

    @classmethod
    def seen(cls, lock, target, truth: np.ndarray) -> "LockStep":
        """The step of a locked track ``lock`` and the track ``target`` holding the true target (either
        may be None), ``truth`` (2,) the true target in the odometry frame (m)."""
        return cls(lock=None if lock is None else lock.id,
                   error=float("nan") if lock is None else float(np.linalg.norm(lock.x[:2] - truth)),
                   lock_unseen=None if lock is None else int(lock.time_since_update),
                   target_track=None if target is None else target.id,
                   target_unseen=None if target is None else int(target.time_since_update),
                   target_age=None if target is None else int(target.age))


def first_slip(trace: list[LockStep]) -> str | None:
    """Where the lock first stayed ``SLIP_STEPS`` steps more than ``SLIP_ERROR`` from the true target, and
    how it got there; ``None`` when it never did. Read at the slip's first step:

    * ``coasting``: the locked track went unmatched and its prediction drifted off the target;
    * ``took another detection``: the locked track was matched to someone else's detection;
    * ``no lock``: the memory held no target;

    each followed by where the true target's detections went: to another track (with its age; a young one
    was most likely born from them once they stopped matching the lock), or nowhere (undetected)."""
    off = [not (step.error <= SLIP_ERROR) for step in trace]
    start = next((t for t in range(len(off) - SLIP_STEPS + 1) if all(off[t:t + SLIP_STEPS])), None)
    if start is None:
        return None
    step = trace[start]
    if step.lock is None:
        lock = "no lock"
    else:
        how = f"coasting ({step.lock_unseen} steps unmatched)" if step.lock_unseen else "took another detection"
        lock = f"lock {step.lock} {how}, {step.error:.2f} m off"
    # TRUTH_REACH < SLIP_ERROR: the track near the target is never the lock here
    target = "target not tracked" if step.target_track is None else \
        f"target on track {step.target_track} ({step.target_age} steps old, {step.target_unseen} unmatched)"
    return f"step {start}: {lock}; {target}"


def people_in_the_way(robot: np.ndarray, target: np.ndarray, others: np.ndarray, reach: float = SIGHT_REACH) -> int:
    """How many of ``others`` (N, 2) stand between ``robot`` and ``target`` (2,), within ``reach`` (m) of the
    straight line joining them (world frame, m)."""
    others = np.asarray(others, float).reshape(-1, 2)
    segment = np.asarray(target, float) - np.asarray(robot, float)
    along = (others - robot) @ segment / max(float(segment @ segment), 1e-12)
    beside = np.linalg.norm(others - (robot + along[:, None] * segment), axis=1)
    return int(np.sum((along > 0.0) & (along < 1.0) & (beside < reach)))


def ending(env: TrackEnv) -> str:
    """Where the tracker stands at the simulator's current (last) step: distance to the target (m), the
    target's bearing off the robot's heading (deg) and how many other people are in the way."""
    sim = env.sim
    pose, target = sim.robots["tracker"].pose, sim.target.position
    offset = target - pose[:2]
    bearing = float(np.degrees(np.arctan2(offset[1], offset[0]) - pose[2]))
    others = np.array([w.position for w in sim.walkers if w is not sim.target]).reshape(-1, 2)
    return (f"{float(np.hypot(*offset)):.2f} m from the target, {(bearing + 180.0) % 360.0 - 180.0:+.0f} deg off "
            f"the heading, {people_in_the_way(pose[:2], target, others)} people in the way")


def run_pipeline(args: argparse.Namespace) -> list[dict]:
    # in duel-competitive the opponent is the preset as shipped: --set changes the tracker alone
    env = make_env(BenchConfig(suite=args.suite, split=args.split, policy=args.policy, opponent_policy=args.policy))
    policy = TrackingPolicy(preset(args.policy).with_overrides(args.set))
    watch = args.truth_lock or args.trace
    driver = TruthLock(policy, env, force=args.truth_lock) if watch else policy
    records = []
    for index in range(args.start, args.start + args.episodes):
        records.append(run_episode(env, driver, index))
        if args.trace and not records[-1]["success"]:
            slip = first_slip(driver.trace) or "the lock stayed on target"
            print(f"episode {index} ({records[-1]['end_reason']}): {slip}")
        if args.ending and not records[-1]["success"] and records[-1]["end_reason"] == "target_stopped":
            print(f"episode {index} ended with the target stopped: {ending(env)}")
    env.close()
    return records


def run_expert(args: argparse.Namespace) -> list[dict]:
    env = TrackEnv(suite=args.suite, split=args.split, sensors="none")
    expert = Expert(env.sim, config=ExpertConfig(follow_distance=args.expert_follow_distance))
    records = [run_episode(env, expert, index) for index in range(args.start, args.start + args.episodes)]
    env.close()
    return records


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="oracle", help="pipeline preset (oracle, learned, classical, ...)")
    parser.add_argument("--suite", default="at")
    parser.add_argument("--split", default="val")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--start", type=int, default=0, help="index of the first episode run")
    parser.add_argument("--set", action="append", default=[], help="stage override, e.g. proposer=pursuit")
    parser.add_argument("--truth-lock", action="store_true", help="force the lock onto the true target's track")
    parser.add_argument("--trace", action="store_true", help="print where each failed episode's lock left the target")
    parser.add_argument("--ending", action="store_true",
                        help="print where the robot stood in each failed episode that ended with the target stopped")
    parser.add_argument("--expert-follow-distance", type=float, default=None,
                        help="run the privileged expert at this distance (m) instead of a pipeline")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.start < 0:
        parser.error(f"--episodes must be at least 1 and --start at least 0, got {args.episodes} and {args.start}")
    expert = args.expert_follow_distance is not None
    if expert and (args.trace or args.truth_lock or args.ending):
        parser.error("--trace, --truth-lock and --ending watch a pipeline; use them without --expert-follow-distance")
    torch.set_num_threads(1)
    records = run_expert(args) if expert else run_pipeline(args)
    following = sum(r["following_steps"] for r in records)
    steps = sum(max(r["steps"], r["reference_length"]) for r in records)
    ended = Counter(r["end_reason"] for r in records if not r["success"])
    name = f"expert at {args.expert_follow_distance} m" if expert else \
        " ".join([args.policy, *args.set] + (["truth-lock"] if args.truth_lock else []))
    print(f"{name} on {args.suite}/{args.split}, {len(records)} episodes: "
          f"SR {100 * np.mean([r['success'] for r in records]):.1f}  TR {100 * following / steps:.1f}  "
          f"CR {100 * np.mean([r['collision'] for r in records]):.1f}  failures: {dict(ended)}")


if __name__ == "__main__":
    main()
