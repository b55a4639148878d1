"""Training a small flow proposer: collect expert labels, fine-tune, and drive with the result.

    python examples/03_train_proposer.py     # 4 STT train episodes, 40 epochs, then 2 STT val episodes

Three steps, the same ones ``comatrack collect`` and ``comatrack train sft`` run for the shipped checkpoint
(see the README for those commands at full size):

1. :func:`~comatrack.learning.collect.collect` drives train-split episodes with the privileged expert and,
   every step, records what the proposer *would* see (the belief window built by the real perception and
   memory stages, the opponent belief, the lidar) with the expert's five waypoints as the label;
2. :func:`~comatrack.learning.sft.train` fits the flow-matching velocity network on those pairs and writes a
   checkpoint (plus a CSV log of the loss per epoch and a resume state next to it);
3. the ``learned`` preset with ``proposer.checkpoint`` pointing at the new file drives val episodes.
"""

from __future__ import annotations

from pathlib import Path

from comatrack.learning.collect import CollectArgs, collect
from comatrack.learning.sft import SFTArgs, train
from comatrack.policy import TrackingPolicy, preset
from comatrack.sim.bench import evaluate
from comatrack.sim.env import TrackEnv


def run(out: str = "runs/example-03", suite: str = "stt", train_episodes: int = 4, epochs: int = 40,
        hidden: int = 128, eval_episodes: int = 2, max_steps: int | None = None) -> dict:
    """Collect, train and evaluate; returns the SFT losses (first, last) and the val summary."""
    out_dir = Path(out)
    data = out_dir / "data"
    manifest = collect(CollectArgs(out=str(data), suite=suite, split="train", episodes=train_episodes,
                                   max_steps=max_steps or 0, quiet=True))
    print(f"collected {manifest['samples']} samples from {train_episodes} {suite}/train episodes")

    checkpoint = out_dir / "flow_small.pt"
    losses = train(SFTArgs(data=[str(data)], out=str(checkpoint), epochs=epochs, hidden=hidden, depth=2,
                           quiet=True))["losses"]
    print(f"SFT loss {losses[0]:.3f} -> {losses[-1]:.3f} over {epochs} epochs; checkpoint {checkpoint}")

    policy = TrackingPolicy(preset("learned").with_overrides([f"proposer.checkpoint={checkpoint}"]))
    env = TrackEnv(suite=suite, split="val", max_steps=max_steps, episode_count=eval_episodes)
    summary = evaluate(env, policy, eval_episodes)
    env.close()
    print(f"small proposer on {eval_episodes} {suite}/val episodes: SR {summary['SR']:.1f}  TR {summary['TR']:.1f}  "
          f"CR {summary['CR']:.1f}")
    return {"losses": (losses[0], losses[-1]), "summary": summary, "checkpoint": str(checkpoint)}


if __name__ == "__main__":
    run()
