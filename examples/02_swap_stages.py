"""Swapping stages: run the same episodes with one stage changed at a time and compare SR/TR/CR.

    python examples/02_swap_stages.py     # oracle preset vs. memory=none vs. safety=none on 5 DT val episodes

A swap is one override string (``"memory=none"``, ``"proposer.follow_distance=2.0"``), the same thing
``comatrack bench --set`` takes.
"""

from __future__ import annotations

from comatrack.policy import TrackingPolicy, preset
from comatrack.sim.env import TrackEnv
from comatrack.sim.metrics import outcome_from_dict, summarize

VARIANTS = {"oracle": [], "oracle, memory=none": ["memory=none"], "oracle, safety=none": ["safety=none"]}


def run(suite: str = "dt", split: str = "val", episodes: int = 5, max_steps: int | None = None,
        variants: dict[str, list[str]] | None = None) -> dict[str, dict]:
    results = {}
    env = TrackEnv(suite=suite, split=split, observe_segmentation=True, max_steps=max_steps, episode_count=episodes)
    for label, overrides in (variants or VARIANTS).items():
        policy = TrackingPolicy(preset("oracle").with_overrides(overrides))
        outcomes, references = [], []
        for index in range(episodes):
            obs, info = env.reset(options={"episode_index": index})
            policy.reset()
            while True:
                obs, _, terminated, truncated, info = env.step(policy(obs, info))
                if terminated or truncated:
                    break
            outcomes.append(outcome_from_dict(info["outcome"]))
            references.append(info["reference_length"])
        summary = summarize(outcomes, references)
        results[label] = summary
        print(f"{label:24s} SR {summary['SR']:5.1f}  TR {summary['TR']:5.1f}  CR {summary['CR']:5.1f}")
    env.close()
    return results


if __name__ == "__main__":
    run()
