"""Quickstart: run one episode of a suite with the privileged expert and save its video.

    python examples/01_quickstart.py            # DT test episode 3, writes quickstart.mp4

``run(**kwargs)`` returns the episode's outcome (success, collision, lost, steps, following_steps,
end_reason); the tests call it with a tiny budget.
"""

from __future__ import annotations

import gymnasium
import imageio.v2 as imageio

import comatrack.sim  # noqa: F401  (registers comatrack/Track-v0)


def run(suite: str = "dt", split: str = "test", episode: int = 3, video: str | None = "quickstart.mp4",
        max_steps: int | None = None) -> dict:
    env = gymnasium.make("comatrack/Track-v0", suite=suite, split=split, render_mode="rgb_array",
                         max_steps=max_steps)
    obs, info = env.reset(seed=0, options={"episode_index": episode})
    print(f"instruction: {info['instruction']}")
    expert = env.unwrapped.expert()
    frames = [env.render()] if video else []
    while True:
        obs, reward, terminated, truncated, info = env.step(expert.act().action)
        if video:
            frames.append(env.render())
        if terminated or truncated:
            break
    env.close()
    if video:
        imageio.mimsave(video, frames, fps=10, macro_block_size=1)
        print(f"wrote {video} ({len(frames)} frames)")
    print(info["outcome"])
    return info["outcome"]


if __name__ == "__main__":
    run()
