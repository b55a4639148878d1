"""``comatrack train sft``: supervised fine-tuning of the flow waypoint proposer on collected data.

Reads the shards of one or more ``comatrack collect`` folders (:func:`~comatrack.learning.collect.load_dataset`)
and fits a :class:`~comatrack.planning.flow_model.FlowWaypointModel` with the same pieces as
:func:`~comatrack.planning.flow_train.train_flow` (its :class:`FlowTrainConfig` hyperparameters, the
:class:`ConditionalFlowMatcher` loss with t: 0 = noise -> 1 = data, AdamW, gradient clipping and a cosine
schedule to 10 % of the rate), organised in epochs: each epoch is one shuffled pass over the data.

Every epoch it writes, atomically (temporary file, then ``os.replace``):

* ``CKPT``: the proposer checkpoint (:func:`~comatrack.planning.flow_model.save_checkpoint`, loads with
  ``weights_only=True``; ``FlowProposerConfig(checkpoint=CKPT)`` uses it);
* ``CKPT.state.pt``: the resume state (weights, optimiser, schedule, the torch generator that draws
  batches and noise, epoch, arguments, data fingerprint);
* ``CKPT.csv``: one row per epoch (epoch, steps, mean loss, learning rate, seconds).

``--resume`` continues from ``CKPT.state.pt``; with the same arguments and data it ends with exactly the
weights of an uninterrupted run (all randomness comes from the saved generator). Runs on the CPU.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from comatrack.learning import runs
from comatrack.learning.collect import label_experts, load_dataset
from comatrack.learning.runs import log_path, state_path
from comatrack.planning.condition import ConditionConfig
from comatrack.planning.flow_matching import ConditionalFlowMatcher
from comatrack.planning.flow_model import FlowModelConfig, FlowWaypointModel
from comatrack.planning.flow_train import FlowTrainConfig

STATE_FORMAT = "comatrack.flow_sft_state/1"
RESUME_KEYS = ("epochs", "batch", "lr", "weight_decay", "sigma", "grad_clip", "seed", "hidden", "depth")
"""Arguments a resumed run must share with the run it continues."""
LOG_FIELDS = ("epoch", "steps", "loss", "lr", "seconds")


@dataclass
class SFTArgs:
    """Arguments of one SFT run."""

    data: list[str] = field(default_factory=list)
    """collection folder(s) written by comatrack collect"""
    out: str = "runs/flow_sft.pt"
    """proposer checkpoint to write (resume state and CSV log go next to it)"""
    epochs: int = 30
    """passes over the data"""
    batch: int = 256
    """samples per optimiser step"""
    lr: float = 1e-3
    """AdamW learning rate (cosine-decayed to 10 %)"""
    weight_decay: float = 0.0
    """AdamW weight decay"""
    sigma: float = 0.0
    """path noise of the flow matcher"""
    grad_clip: float = 1.0
    """gradient-norm clip"""
    hidden: int = 256
    """width of the velocity network"""
    depth: int = 3
    """hidden layers of the velocity network"""
    seed: int = 0
    """seed of the initial weights, batch order and noise"""
    resume: bool = False
    """continue from OUT.state.pt"""
    stop_after: int = 0
    """end this run after this many epochs (continue later with --resume); 0: train to the end"""
    threads: int = 2
    """torch CPU threads"""
    quiet: bool = False
    """no progress bar"""


def load_state(path: str | Path) -> dict[str, Any]:
    """The resume state at ``path`` (``weights_only=True``); ``ValueError`` if it is corrupt or foreign."""
    return runs.load_state(path, STATE_FORMAT, "SFT")


def _fingerprint(conditions: np.ndarray, waypoints: np.ndarray) -> str:
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(conditions).tobytes())
    digest.update(np.ascontiguousarray(waypoints).tobytes())
    return digest.hexdigest()[:16]


def train(args: SFTArgs) -> dict[str, Any]:
    """Run (or resume) SFT; returns ``{"epoch", "steps", "losses" (per epoch), "out"}``."""
    if not args.data:
        raise ValueError("data must name at least one collection folder")
    if args.stop_after < 0:
        raise ValueError(f"stop_after={args.stop_after} must be >= 0")
    for name in ("epochs", "batch", "hidden", "depth", "threads"):  # the rest FlowTrainConfig checks by name
        if getattr(args, name) < 1:
            raise ValueError(f"{name}={getattr(args, name)} must be at least 1")
    if Path(args.out).is_dir():
        raise ValueError(f"out={args.out!r} is a folder; give the checkpoint's file name (e.g. {args.out}/flow.pt)")
    hyper = FlowTrainConfig(steps=args.epochs, batch_size=args.batch, lr=args.lr,
                            weight_decay=args.weight_decay, sigma=args.sigma, grad_clip=args.grad_clip, seed=args.seed)
    torch.set_num_threads(args.threads)
    parts = [load_dataset(folder) for folder in args.data]
    conditions = np.concatenate([c for c, _, _ in parts])
    waypoints = np.concatenate([w for _, w, _ in parts])
    conditions_layout = {tuple(sorted(m["condition"].items())) for _, _, m in parts}
    if len(conditions_layout) != 1:
        raise ValueError("the collection folders use different condition layouts")
    condition = ConditionConfig(**parts[0][2]["condition"])
    experts = label_experts([m for _, _, m in parts])
    if not (np.all(np.isfinite(conditions)) and np.all(np.isfinite(waypoints))):
        raise ValueError("training data contains non-finite values")
    fingerprint = _fingerprint(conditions, waypoints)
    cond, way = torch.as_tensor(conditions), torch.as_tensor(waypoints)
    n = len(cond)
    steps_per_epoch = max(1, math.ceil(n / hyper.batch_size))
    total_steps = steps_per_epoch * args.epochs

    with torch.random.fork_rng():
        torch.manual_seed(hyper.seed)
        model = FlowWaypointModel(FlowModelConfig(cond_dim=cond.shape[1], horizon=way.shape[1], hidden=args.hidden,
                                                  depth=args.depth))
    model.fit_normalizer(cond, way)
    generator = torch.Generator().manual_seed(hyper.seed)
    optimiser = torch.optim.AdamW(model.net.parameters(), lr=hyper.lr, weight_decay=hyper.weight_decay)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, total_steps, eta_min=0.1 * hyper.lr)
    matcher = ConditionalFlowMatcher(hyper.sigma)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    start_epoch, rows = 0, []
    run_args = {key: getattr(args, key) for key in RESUME_KEYS}
    if args.resume and state_path(out).exists():
        state = load_state(state_path(out))
        runs.require_same_arguments(state_path(out), state["args"], run_args)
        if state["data"] != fingerprint:
            raise ValueError(f"{state_path(out)} was trained on other data (fingerprint {state['data']}, "
                             f"now {fingerprint}); rerun without --resume to start over")
        try:
            model.load_state_dict(state["model"])
            optimiser.load_state_dict(state["optimizer"])
            schedule.load_state_dict(state["schedule"])
            generator.set_state(state["generator"])
        except (RuntimeError, KeyError, ValueError) as error:
            raise ValueError(f"{state_path(out)} does not match this model: {error}") from error
        start_epoch, rows = int(state["epoch"]), list(state["log"])
    x1_all, c_all = model.normalize_waypoints(way), model.normalize_condition(cond)
    end_epoch = args.epochs if args.stop_after == 0 else min(args.epochs, start_epoch + args.stop_after)
    progress = None
    if not args.quiet:
        from tqdm import tqdm

        progress = tqdm(total=total_steps, initial=start_epoch * steps_per_epoch, desc="sft", unit="step")
    model.train()
    for epoch in range(start_epoch, end_epoch):
        began = time.perf_counter()
        order = torch.randperm(n, generator=generator)
        losses = []
        for k in range(steps_per_epoch):
            index = order[k * hyper.batch_size:(k + 1) * hyper.batch_size]
            if len(index) < hyper.batch_size:  # top the last batch up from the start of the permutation
                index = torch.cat([index, order[: hyper.batch_size - len(index)]])
            loss = matcher.loss(model, x1_all[index], c_all[index], generator)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.net.parameters(), hyper.grad_clip)
            optimiser.step()
            schedule.step()
            losses.append(float(loss.detach()))
            if progress is not None:
                progress.update(1)
        mean = float(np.mean(losses))
        rows.append({"epoch": epoch + 1, "steps": (epoch + 1) * steps_per_epoch, "loss": f"{mean:.6f}",
                     "lr": f"{schedule.get_last_lr()[0]:.6g}", "seconds": f"{time.perf_counter() - began:.2f}"})
        if progress is not None:
            progress.set_postfix(epoch=epoch + 1, loss=f"{mean:.4f}")
        model.eval()
        runs.save_proposer(model, out, condition, {"epoch": epoch + 1, "samples": n, "data": fingerprint,
                                                   "args": run_args, "experts": experts})
        runs.save_state({"format": STATE_FORMAT, "epoch": epoch + 1, "args": run_args, "data": fingerprint,
                         "model": model.state_dict(), "optimizer": optimiser.state_dict(),
                         "schedule": schedule.state_dict(), "generator": generator.get_state(), "log": rows},
                        state_path(out))
        runs.write_log(log_path(out), rows, LOG_FIELDS)
        model.train()
    if progress is not None:
        progress.close()
    model.eval()
    return {"epoch": end_epoch, "steps": end_epoch * steps_per_epoch, "samples": n,
            "losses": [float(r["loss"]) for r in rows], "out": str(out), "model": model}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="comatrack train", description="Fine-tune the flow waypoint proposer: "
                                     "sft on data from comatrack collect, grpo in closed loop.")
    sub = parser.add_subparsers(dest="what", required=True)
    sft = sub.add_parser("sft", help="supervised fine-tuning of the flow proposer on collected data")
    defaults = SFTArgs()
    sft.add_argument("--data", nargs="+", required=True, help="collection folder(s) written by comatrack collect")
    sft.add_argument("--out", required=True, help="proposer checkpoint to write (state and CSV log next to it)")
    for f in fields(SFTArgs):
        if f.name in ("data", "out"):
            continue
        flag = "--" + f.name.replace("_", "-")
        if f.name in ("resume", "quiet"):
            sft.add_argument(flag, action="store_true", help=_HELP[f.name])
        else:
            value = getattr(defaults, f.name)
            sft.add_argument(flag, type=type(value), default=value, help=f"{_HELP[f.name]} (default {value})")
    from comatrack.learning import grpo

    grpo.add_arguments(sub.add_parser("grpo", help="GRPO of the flow proposer in closed loop (after SFT)"))
    return parser


_HELP = {"epochs": "passes over the data", "batch": "samples per optimiser step",
         "lr": "AdamW learning rate (cosine-decayed to 10 %%)", "weight_decay": "AdamW weight decay",
         "sigma": "path noise of the flow matcher", "grad_clip": "gradient-norm clip",
         "hidden": "width of the velocity network", "depth": "hidden layers of the velocity network",
         "seed": "seed of the weights, batch order and noise", "resume": "continue from OUT.state.pt",
         "stop_after": "end this run after N epochs (continue with --resume); 0: to the end",
         "threads": "torch CPU threads", "quiet": "no progress bar"}


def main(argv: Sequence[str] | None = None) -> int:
    namespace = _parser().parse_args(argv)
    if namespace.what == "grpo":
        from comatrack.learning import grpo

        return grpo.run(namespace)
    values = {f.name: getattr(namespace, f.name) for f in fields(SFTArgs)}
    try:
        result = train(SFTArgs(**values))
    except (ValueError, OSError) as error:
        print(f"comatrack train sft: error: {error}", file=sys.stderr)
        return 2
    last = result["losses"][-1] if result["losses"] else float("nan")
    print(f"trained {result['epoch']} epoch(s), {result['steps']} steps on {result['samples']} samples; "
          f"last epoch loss {last:.4f}; wrote {result['out']}")
    return 0


__all__ = ["SFTArgs", "train", "load_state", "state_path", "log_path", "main"]

if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
