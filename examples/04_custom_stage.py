"""Writing your own stage: a proposer that satisfies the ``WaypointProposer`` Protocol, registered by name
and used in a policy exactly like the built-in ones.

    python examples/04_custom_stage.py
"""

from __future__ import annotations

import numpy as np

from comatrack.contract import N_WAYPOINTS, WAYPOINT_DT, ProposerInput, WaypointProposer
from comatrack.policy import TrackingPolicy, preset
from comatrack.registry import register
from comatrack.sim.env import TrackEnv


@register("proposer", "straight-line")
class StraightLineProposer:
    """Walk straight toward a point ``gap`` metres short of the target, facing it."""

    def __init__(self, gap: float = 2.0, speed: float = 1.2) -> None:
        if gap <= 0 or speed <= 0:
            raise ValueError("gap and speed must be positive")
        self.gap, self.speed = gap, speed

    def propose(self, inputs: ProposerInput) -> np.ndarray:
        if not inputs.window:
            return np.zeros((N_WAYPOINTS, 3))  # nothing to follow yet: hold still
        target = np.asarray(inputs.window[-1].position, dtype=float)
        distance = float(np.linalg.norm(target))
        heading = float(np.arctan2(target[1], target[0]))
        advance = np.clip(distance - self.gap, -0.5, None)
        steps = np.arange(1, N_WAYPOINTS + 1) * WAYPOINT_DT
        reach = np.clip(self.speed * steps, None, abs(advance)) * np.sign(advance)
        return np.column_stack([reach * np.cos(heading), reach * np.sin(heading), np.full(N_WAYPOINTS, heading)])


def run(suite: str = "stt", split: str = "val", episode: int = 0, max_steps: int | None = None) -> dict:
    assert isinstance(StraightLineProposer(), WaypointProposer)  # it satisfies the Protocol
    policy = TrackingPolicy(preset("oracle").with_overrides(["proposer=straight-line", "proposer.gap=2.25"]))
    env = TrackEnv(suite=suite, split=split, observe_segmentation=True, max_steps=max_steps)
    obs, info = env.reset(options={"episode_index": episode})
    policy.reset()
    while True:
        obs, _, terminated, truncated, info = env.step(policy(obs, info))
        if terminated or truncated:
            break
    env.close()
    print(info["outcome"])
    return info["outcome"]


if __name__ == "__main__":
    run()
