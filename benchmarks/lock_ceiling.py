"""What a perfect target lock would buy: a pipeline policy in closed loop, as is and with its memory's lock
forced onto the track nearest the true target (privileged), or the expert at another follow distance.

    taskset -c 0 python benchmarks/lock_ceiling.py --policy oracle --suite at --episodes 40 [--truth-lock]
                                                  [--set proposer.follow_distance=1.6] [--split val]
    taskset -c 0 python benchmarks/lock_ceiling.py --expert-follow-distance 1.6 --suite at --episodes 40

Runs the first ``--episodes`` episodes of the split in this process (one torch thread) and prints SR / TR
/ CR and how the failures ended. With ``--truth-lock``, after each memory update the lock moves to the live
track (seen within the last 40 steps) nearest the true target when one lies within 0.6 m of it; otherwise
the memory's own choice stands. Everything else (perception, proposer, safety filter) runs unchanged.
"""

from __future__ import annotations

import argparse
from collections import Counter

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


class TruthLock:
    """Drives ``policy`` with its ``kalman`` memory's target selector wrapped so that the lock follows the
    true target (a bench policy: ``reset()``, ``(observation, info) -> action``)."""

    def __init__(self, policy: TrackingPolicy, env: TrackEnv) -> None:
        self.policy, self.memory, self.env = policy, policy.memory, env
        self._select = self.memory.selector.step
        self.odometry = np.zeros(3)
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

    def step(self, tracks, rival_d2, informative):
        chosen = self._select(tracks, rival_d2, informative)
        live = [t for t in tracks if t.time_since_update <= TRUTH_MAX_UNSEEN]
        if not live:
            return chosen
        truth = self.true_target()
        nearest = min(live, key=lambda t: float(np.linalg.norm(t.x[:2] - truth)))
        if np.linalg.norm(nearest.x[:2] - truth) >= TRUTH_REACH:
            return chosen
        selector = self.memory.selector
        selector.lock_id, selector.last_xy, selector.last_seen_step = nearest.id, nearest.x[:2].copy(), nearest.last_seen_step
        return nearest


def run_pipeline(args: argparse.Namespace) -> list[dict]:
    env = make_env(BenchConfig(suite=args.suite, split=args.split, policy=args.policy))
    policy = TrackingPolicy(preset(args.policy).with_overrides(args.set))
    driver = TruthLock(policy, env) if args.truth_lock else policy
    records = [run_episode(env, driver, index) for index in range(args.episodes)]
    env.close()
    return records


def run_expert(args: argparse.Namespace) -> list[dict]:
    env = TrackEnv(suite=args.suite, split=args.split, sensors="none")
    expert = Expert(env.sim, config=ExpertConfig(follow_distance=args.expert_follow_distance))
    records = [run_episode(env, expert, index) for index in range(args.episodes)]
    env.close()
    return records


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="oracle", help="pipeline preset (oracle, learned, classical, ...)")
    parser.add_argument("--suite", default="at")
    parser.add_argument("--split", default="val")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--set", action="append", default=[], help="stage override, e.g. proposer=pursuit")
    parser.add_argument("--truth-lock", action="store_true", help="force the lock onto the true target's track")
    parser.add_argument("--expert-follow-distance", type=float, default=None,
                        help="run the privileged expert at this distance (m) instead of a pipeline")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    torch.set_num_threads(1)
    expert = args.expert_follow_distance is not None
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
