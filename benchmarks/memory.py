"""Per-step cost of the memory update with ten people in view (goal: <= 1 ms on one core).

Plays the same synthetic stream (ten look-alike walkers around a robot that turns in place, one opponent
robot, no misses) through each memory and prints the median and 90th-percentile wall time of ``update``.
Run: ``python benchmarks/memory.py [--steps 600] [--repeats 5]``. Pin one core with ``taskset -c 0``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from comatrack.memory.synthetic import Walker, appearance, crowd, line, render
from comatrack.registry import build


def stream(steps: int, people: int = 10, seed: int = 0):
    """Ten walkers (and one robot) kept within 1.5-6 m of a robot yawing at 0.5 rad/s."""
    rng = np.random.default_rng(seed)
    walkers = crowd(rng, people, steps, radius=4.0, speed=0.8, clones=True)
    for w in walkers:  # fold each path into an annulus around the robot so all ten stay in view
        r = np.hypot(w.path[:, 0], w.path[:, 1])
        scale = np.clip(r, 1.5, 6.0) / np.maximum(r, 1e-6)
        w.path = w.path * scale[:, None]
    walkers.append(Walker(99, line((1.2, 0.6), (0.0, 0.0), steps), appearance(rng), label="robot"))
    t = np.arange(steps) * 0.1
    poses = np.column_stack([np.zeros(steps), np.zeros(steps), 0.5 * t])
    return render(walkers, poses, rng, target_id=0)


def time_memory(name: str, episode, repeats: int) -> list[float]:
    memory = build("memory", name)
    per_step: list[float] = []
    for _ in range(repeats):
        memory.reset()
        for dets, g, odo in zip(episode.detections, episode.grounding, episode.odometry):
            t0 = time.perf_counter()
            memory.update(dets, g, odo)
            per_step.append(time.perf_counter() - t0)
    return per_step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=600, help="steps per pass")
    parser.add_argument("--repeats", type=int, default=5, help="passes per memory")
    args = parser.parse_args()
    episode = stream(args.steps)
    in_view = np.mean([sum(d.label == "person" for d in dets) for dets in episode.detections])
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"memory update, {in_view:.1f} people + 1 robot in view on average, {args.steps} steps x "
          f"{args.repeats} passes, {cores} core(s) allowed")
    try:
        print(f"  load average {os.getloadavg()[0]:.1f} (this machine is shared: compare the ratio)")
    except OSError:
        pass
    results = {}
    for name in ("kalman", "none"):
        times = np.array(time_memory(name, episode, args.repeats)).reshape(args.repeats, args.steps)
        times = times[:, args.steps // 10:] * 1e3  # skip the warm-up
        med, p90 = float(np.median(times)), float(np.percentile(times, 90))
        best = min(statistics.median(row) for row in times)
        results[name] = med
        verdict = "OK" if med <= 1.0 else "over the 1 ms goal"
        print(f"  {name:<7} median {med:6.3f} ms   best-pass median {best:6.3f} ms   p90 {p90:6.3f} ms   ({verdict})")
    print(f"  ratio kalman/none: {results['kalman'] / results['none']:.1f}x (same run)")


if __name__ == "__main__":
    main()
