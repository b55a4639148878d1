"""Env stepping speed and memory: prints (a) rendered steps/s against the raw PyBullet floor as a ratio,
(b) state-only steps/s, (c) resident memory after 20 and 500 resets.

    python benchmarks/env_step.py [--steps 300] [--resets 500]

(a) times ``TrackEnv.step`` with the four views at the default resolution and, in the same run on the
same world, the bare ``getCameraImage`` (+ front mask) and ``rayTestBatch`` calls those sensors make.
(b) times ``TrackEnv.step`` alone with ``sensors="none"`` while the expert drives (its planning is the
policy's cost, not the env's). Pin one core for the "one core" figures: ``taskset -c 0 python ...``.
"""

from __future__ import annotations

import argparse
import gc
import os
import time

import numpy as np
import psutil

from comatrack.sim.env import TrackEnv
from comatrack.sim.generate import sample_episode
from comatrack.sim.sensors import lidar_rays, view_matrix
from comatrack.contract import VIEWS


def rendered_ratio(episode, steps: int) -> tuple[float, float, float]:
    env = TrackEnv(suite=episode.suite, split=episode.split, episodes=[episode])
    env.reset(seed=0)
    expert = env.expert()
    sim = env.sim
    cam, lidar = sim.config.camera, sim.config.lidar
    env_time = floor_time = 0.0
    done = 0
    while done < steps:
        action = expert.act().action
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        t1 = time.perf_counter()
        # the floor: the same sensor calls on the same state, nothing else
        pose = sim.robots["tracker"].pose
        sim.world.set_pose("tracker", -100.0, -100.0, 0.0)
        for view in VIEWS:
            sim.world.render(view_matrix(pose, view, cam), sim._projection, cam.width, cam.height, view == "front")
        sim.world.set_pose("tracker", *pose)
        starts, ends = lidar_rays(pose, lidar)
        sim.world.ray_cast(starts, ends)
        t2 = time.perf_counter()
        env_time += t1 - t0
        floor_time += t2 - t1
        done += 1
        if terminated or truncated:
            env.reset(seed=done)
            expert.reset()
    env.close()
    return steps / env_time, steps / floor_time, floor_time / env_time


def state_only(episode, steps: int) -> float:
    """Steps/s of ``env.step`` alone in state-only mode, driven by the expert (its time not counted)."""
    env = TrackEnv(suite=episode.suite, split=episode.split, episodes=[episode], sensors="none",
                   metric_source="analytic")
    env.reset(seed=0)
    expert = env.expert()
    elapsed, done = 0.0, 0
    while done < steps:
        action = expert.act().action
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        elapsed += time.perf_counter() - t0
        done += 1
        if terminated or truncated:
            env.reset(seed=done)
            expert.reset()
    env.close()
    return steps / elapsed


def reset_memory(episodes, resets: int) -> tuple[float, float]:
    env = TrackEnv(suite="dt", split="val", episodes=episodes, sensors="all")
    rss = psutil.Process(os.getpid()).memory_info
    after = {}
    for i in range(1, resets + 1):
        env.reset(seed=i)
        env.step(np.zeros(3))
        if i in (20, resets):
            gc.collect()
            after[i] = rss().rss / 2 ** 20
    env.close()
    return after[20], after[resets]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--resets", type=int, default=500)
    args = parser.parse_args()
    stt = sample_episode("stt", "val", 0, seed=0)
    dt = sample_episode("dt", "val", 1, seed=0)
    env_sps, floor_sps, ratio = rendered_ratio(dt, args.steps)
    print(f"(a) rendered, 4 views 128x96 + lidar, DT: env {env_sps:.1f} steps/s, raw pybullet floor "
          f"{floor_sps:.1f} steps/s, ratio {ratio:.3f} (goal >= 0.85)")
    for name, episode in (("STT", stt), ("DT", dt)):
        print(f"(b) state-only {name}: {state_only(episode, args.steps * 10):.0f} steps/s (goal >= 2000)")
    episodes = [sample_episode("dt", "val", i, seed=0) for i in range(5)]
    low, high = reset_memory(episodes, args.resets)
    print(f"(c) RSS after 20 resets {low:.1f} MiB, after {args.resets} resets {high:.1f} MiB, "
          f"growth {100 * (high - low) / low:.2f}% (goal < 5%)")


if __name__ == "__main__":
    main()
