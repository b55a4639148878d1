"""Policy benchmark: per-stage and total wall time of ``TrackingPolicy.act`` (rendering excluded).

    taskset -c 0 python benchmarks/policy_step.py [--policies classical learned] [--suites stt duel-random]
                                                  [--episodes 3] [--max-steps 150]

Each policy drives its own closed-loop episodes of the suites' val split (one torch thread); the
timings are those :class:`comatrack.policy.DebugRecord` keeps per stage, so the simulator's stepping and
camera rendering are not counted. Prints p50 and p99 in milliseconds per stage and of the total
(goal: total p50 <= 5 ms, p99 <= 15 ms on one core).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import comatrack.pipelines  # noqa: F401  (registers the pipeline policies with the bench)
from comatrack.policy import SLOTS, TrackingPolicy
from comatrack.sim.bench import BenchConfig, make_env


def stage_timings(policy_name: str, suite: str, episodes: int, max_steps: int) -> dict[str, list[float]]:
    """Per-stage milliseconds of every ``act`` over ``episodes`` closed-loop episodes."""
    env = make_env(BenchConfig(suite=suite, split="val", policy=policy_name))
    env.max_steps_override = max_steps
    policy = TrackingPolicy(policy_name)
    timings: dict[str, list[float]] = {}
    for index in range(episodes):
        obs, info = env.reset(options={"episode_index": index})
        policy.reset()
        while True:
            action = policy.act(obs)
            for stage, ms in policy.last_debug.timings.items():
                timings.setdefault(stage, []).append(ms)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
    env.close()
    return timings


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", nargs="+", default=["classical", "learned"])
    parser.add_argument("--suites", nargs="+", default=["stt", "duel-random"])
    parser.add_argument("--episodes", type=int, default=3, help="episodes per suite")
    parser.add_argument("--max-steps", type=int, default=150, help="steps per episode at most")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    stages = [slot for slot, _ in SLOTS] + ["total"]
    print(f"act() wall time in ms, p50 / p99 ({', '.join(args.suites)} val, {args.episodes} episodes each)")
    print(f"{'policy':10s} {'steps':>6s} " + " ".join(f"{s:>14s}" for s in stages))
    for name in args.policies:
        merged: dict[str, list[float]] = {}
        for suite in args.suites:
            for stage, values in stage_timings(name, suite, args.episodes, args.max_steps).items():
                merged.setdefault(stage, []).extend(values)
        cells = []
        for stage in stages:
            values = merged.get(stage)
            cells.append(f"{'-':>14s}" if not values else
                         f"{np.percentile(values, 50):6.2f} / {np.percentile(values, 99):5.2f}")
        print(f"{name:10s} {len(merged['total']):6d} " + " ".join(cells))


if __name__ == "__main__":
    main()
