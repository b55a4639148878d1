"""Latency of the perception families per four-view frame, on one CPU thread.

Prints, for each family, the mean and median milliseconds of detect, embed, ground and their total per
frame, and each family's total as a ratio to the classical one (measured in the same run: the machine
is shared and noisy). Frames come from the simulator's DT val split, or from synthetic scenes with
``--synthetic`` (no simulator needed).

    python benchmarks/perception.py [--frames 40] [--synthetic]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from comatrack import registry
from comatrack.perception.synthetic import random_scene, render

FAMILIES = {"oracle": ("oracle", "hsv", "keyword"), "classical": ("classical", "hsv", "keyword"),
            "cnn": ("cnn", "cnn", "text")}


def sim_observations(count: int, seed: int = 0) -> list:
    from comatrack.learning.perception_data import iter_frames

    out = []
    for frame in iter_frames("dt", "val", range(10_000), every=5, steps=50, seed=seed):
        out.append(frame.observation)
        if len(out) >= count:
            break
    return out


def synthetic_observations(count: int, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        scene = random_scene(rng, n_people=int(rng.integers(2, 7)), n_robots=int(rng.integers(0, 2)))
        scene = type(scene)(**{**scene.__dict__, "instruction": "Follow the person in the red shirt and blue jeans"})
        out.append(render(scene, noise=2.0, rng=rng))
    return out


def time_family(observations: list, names: tuple[str, str, str], repeats: int = 3) -> dict[str, np.ndarray]:
    detector, embedder, grounder = (registry.build(k, n) for k, n in zip(("detector", "embedder", "grounder"), names))
    for obs in observations[:3]:  # warm-up (allocations, caches)
        grounder.score(obs.instruction, obs, embedder.embed(obs, detector.detect(obs)))
    times = {"detect": [], "embed": [], "ground": [], "total": []}
    for _ in range(repeats):
        for obs in observations:
            t0 = time.perf_counter()
            dets = detector.detect(obs)
            t1 = time.perf_counter()
            dets = embedder.embed(obs, dets)
            t2 = time.perf_counter()
            grounder.score(obs.instruction, obs, dets)
            t3 = time.perf_counter()
            for key, value in zip(times, (t1 - t0, t2 - t1, t3 - t2, t3 - t0)):
                times[key].append(1e3 * value)
    return {k: np.array(v) for k, v in times.items()}


def run(frames: int = 30, synthetic: bool = False, families: tuple[str, ...] = ("oracle", "classical", "cnn"),
        repeats: int = 3, seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """Time each family; returns family -> stage -> per-frame milliseconds (and prints a table)."""
    torch.set_num_threads(1)
    observations = synthetic_observations(frames, seed) if synthetic else sim_observations(frames, seed)
    results = {family: time_family(observations, FAMILIES[family], repeats) for family in families}
    source = "synthetic" if synthetic else "sim dt/val"
    print(f"perception latency per four-view frame ({len(observations)} frames from {source}, 1 thread, ms)")
    print(f"{'family':<10} {'detect':>14} {'embed':>14} {'ground':>14} {'total':>14} {'vs classical':>13}")
    base = np.median(results["classical"]["total"]) if "classical" in results else None
    for family, times in results.items():
        cells = [f"{np.mean(times[k]):6.2f} ({np.median(times[k]):5.2f})" for k in ("detect", "embed", "ground", "total")]
        ratio = f"{np.median(times['total']) / base:12.2f}x" if base else ""
        print(f"{family:<10} " + " ".join(f"{c:>14}" for c in cells) + f" {ratio}")
    print("cells: mean (median)")
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--synthetic", action="store_true")
    parser.add_argument("--families", default="oracle,classical,cnn")
    args = parser.parse_args(argv)
    run(args.frames, args.synthetic, tuple(args.families.split(",")), args.repeats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
