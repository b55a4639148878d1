"""Swapping stages: run the same episodes with one stage changed at a time and compare SR/TR/CR.

    python examples/02_swap_stages.py     # oracle preset vs. memory=none vs. safety=none on 5 DT val episodes

A swap is one override string (``"memory=none"``, ``"proposer.follow_distance=2.0"``), the same thing
``comatrack bench --set`` takes.
"""

from __future__ import annotations

from comatrack.policy import TrackingPolicy, preset
from comatrack.sim.bench import evaluate
from comatrack.sim.env import TrackEnv

VARIANTS = {"oracle": [], "oracle, memory=none": ["memory=none"], "oracle, safety=none": ["safety=none"]}


def run(suite: str = "dt", split: str = "val", episodes: int = 5, max_steps: int | None = None,
        variants: dict[str, list[str]] | None = None) -> dict[str, dict]:
    results = {}
    env = TrackEnv(suite=suite, split=split, observe_segmentation=True, max_steps=max_steps, episode_count=episodes)
    for label, overrides in (variants or VARIANTS).items():
        policy = TrackingPolicy(preset("oracle").with_overrides(overrides))
        summary = evaluate(env, policy, episodes)  # runs each episode's reset/step loop, as in example 01
        results[label] = summary
        print(f"{label:24s} SR {summary['SR']:5.1f}  TR {summary['TR']:5.1f}  CR {summary['CR']:5.1f}")
    env.close()
    return results


if __name__ == "__main__":
    run()
