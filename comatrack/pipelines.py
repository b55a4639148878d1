"""Registers the pipeline policies with ``comatrack bench``: the presets and policy config files.

This module joins sim (the bench) and the stages (through :mod:`comatrack.policy`), which is why it
lives outside both. ``comatrack bench`` imports it in every worker.
"""

from __future__ import annotations

from pathlib import Path

from comatrack.policy import PRESETS, PolicyConfig, TrackingPolicy, preset
from comatrack.sim.bench import RESOLVERS, PolicySpec, register_policy


def _spec(config: PolicyConfig) -> PolicySpec:
    def factory(env, robot, overrides):
        final = config.with_overrides(overrides)
        if final.needs_segmentation and not env.config.observe_segmentation:
            raise ValueError("detector=oracle needs segmentation in the observation: run a policy whose base "
                             "config uses the oracle detector (e.g. --policy oracle)")
        return TrackingPolicy(final)

    return PolicySpec(factory, sensors="all", observe_segmentation=config.needs_segmentation)


def _resolve(name: str) -> PolicySpec | None:
    path = Path(name)
    if path.suffix in (".json", ".yaml", ".yml") and path.exists():
        return _spec(PolicyConfig.from_file(path))
    return None


for _name in PRESETS:
    register_policy(_name, _spec(preset(_name)))
if _resolve not in RESOLVERS:
    RESOLVERS.append(_resolve)
