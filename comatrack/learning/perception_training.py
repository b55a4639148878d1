"""Train the learned perception stages on simulator frames (CPU, deterministic, minutes).

1. Render labelled frames from the train split (:mod:`comatrack.learning.perception_data`); boxes come
   from the segmentation masks (the oracle), identities and appearance from the privileged info.
2. Train the centre-heatmap detector on all views (focal loss on the heatmap, L1 on size and offset).
3. Train the crop encoder and the text encoder jointly: a supervised-contrastive re-ID loss (same person in
   other frames is positive) plus a text-to-crop InfoNCE (crops whose shirt and trousers match the
   instruction are positive). Instructions come from the train split's ("seen") templates and a
   compositional augmentation grammar (:mod:`comatrack.perception.phrases`).
4. Save one checkpoint (``torch.load(..., weights_only=True)``): state dicts, vocabulary and config.

Entry point: :func:`main` (``argv`` as for argparse) or :func:`train` with :class:`TrainArgs`. The defaults
are the settings of the shipped checkpoint (``comatrack/perception/data/perception_cnn.pt``): about 1650
frames, 2060 detector steps and 2000 encoder steps; on 2 idle cores roughly 5 min of rendering and 12 min
of training. Results are bit-identical for the same frames and ``threads``.
"""

from __future__ import annotations

import argparse
import pickle
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from comatrack.contract import VIEWS
from comatrack.perception.language import COLOURS, tokenize
from comatrack.perception.networks import (CLASSES, STRIDE, CropEncoder, DetectorNet, TextEncoder, Vocabulary,
                                           crop_batch)
from comatrack.perception.oracle import mask_boxes, seg_label
from comatrack.perception.phrases import compose

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "perception" / "data" / "perception_cnn.pt"


@dataclass
class TrainArgs:
    """Arguments of the perception training run."""

    out: str = str(DEFAULT_CHECKPOINT)
    """where to write the checkpoint"""
    episodes: int = 90
    """train-split DT episodes to render"""
    duel_episodes: int = 15
    """train-split duel-random episodes to render (robots in view)"""
    every: int = 4
    """keep every n-th control step"""
    steps: int = 60
    """control steps rendered per episode"""
    cache: str = ""
    """pickle file caching the rendered frames (empty: no cache)"""
    detector_epochs: int = 10
    """passes over the views for the detector"""
    embed_steps: int = 2000
    """optimiser steps of the crop/text encoders"""
    batch: int = 32
    """detector batch size (views)"""
    lr: float = 3e-3
    """Adam learning rate"""
    dim: int = 32
    """embedding size"""
    min_height: float = 6.0
    """smallest box (px) used for crops"""
    seed: int = 0
    """seed of every generator"""
    threads: int = 2
    """torch CPU threads (fixed for determinism)"""


# --- data ---------------------------------------------------------------------------------------------

def load_frames(args: TrainArgs) -> list:
    """Rendered train frames (from the cache when it exists)."""
    if args.cache and Path(args.cache).exists():
        with open(args.cache, "rb") as handle:
            return pickle.load(handle)
    from comatrack.learning.perception_data import collect

    frames = collect("dt", "train", range(args.episodes), every=args.every, steps=args.steps, seed=args.seed)
    if args.duel_episodes:
        duel = collect("duel-random", "train", range(args.duel_episodes), every=args.every, steps=args.steps,
                       seed=args.seed)
        for frame in duel:  # keep identities (episode, seg id) distinct from the DT episodes'
            frame.episode += 10_000
        frames += duel
    if args.cache:
        with open(args.cache, "wb") as handle:
            pickle.dump(frames, handle)
    return frames


def detector_targets(boxes: list[tuple[np.ndarray, int]], height: int, width: int) -> dict[str, np.ndarray]:
    """CenterNet targets for one view: heat (C, h, w), size/offset (2, h, w), mask (h, w)."""
    h, w = height // STRIDE, width // STRIDE
    heat = np.zeros((len(CLASSES), h, w), np.float32)
    size = np.zeros((2, h, w), np.float32)
    offset = np.zeros((2, h, w), np.float32)
    mask = np.zeros((h, w), np.float32)
    ys, xs = np.mgrid[0:h, 0:w]
    for box, cls in sorted(boxes, key=lambda b: -(b[0][2] - b[0][0]) * (b[0][3] - b[0][1])):
        bw, bh = (box[2] - box[0]) / STRIDE, (box[3] - box[1]) / STRIDE
        cx, cy = (box[0] + box[2]) / 2 / STRIDE, (box[1] + box[3]) / 2 / STRIDE
        ix, iy = int(np.clip(np.floor(cx), 0, w - 1)), int(np.clip(np.floor(cy), 0, h - 1))
        sx, sy = max(0.5, bw / 6), max(0.5, bh / 6)
        g = np.exp(-0.5 * (((xs - ix) / sx) ** 2 + ((ys - iy) / sy) ** 2))
        heat[cls] = np.maximum(heat[cls], g)
        heat[cls, iy, ix] = 1.0
        size[:, iy, ix] = np.log(np.maximum([bw, bh], 0.25))
        offset[:, iy, ix] = (cx - ix - 0.5, cy - iy - 0.5)
        mask[iy, ix] = 1.0
    return {"heat": heat, "size": size, "offset": offset, "mask": mask}


def build_detection_set(frames: list) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """All views as uint8 images (N, H, W, 3) and stacked targets."""
    images, targets = [], []
    for frame in frames:
        rgb, seg = frame.obs["rgb"], frame.obs["segmentation"]
        for v in range(len(VIEWS)):
            boxes = [(box, CLASSES.index(seg_label(sid))) for sid, box, _ in mask_boxes(seg[v], 4)
                     if seg_label(sid) is not None and box[3] - box[1] >= 3]
            images.append(rgb[v])
            targets.append(detector_targets(boxes, rgb.shape[1], rgb.shape[2]))
    stacked = {k: np.stack([t[k] for t in targets]) for k in targets[0]}
    return np.stack(images), stacked


@dataclass
class CropSet:
    """Person crops' sources: view image index, box, identity id, appearance key and episode."""

    images: list[np.ndarray]
    boxes: np.ndarray
    identity: np.ndarray
    look: np.ndarray
    episode: np.ndarray
    looks: list[tuple[str, str, str | None, str | None]]


def build_crop_set(frames: list, min_height: float) -> CropSet:
    images, boxes, identity, look, episode = [], [], [], [], []
    ids: dict[tuple, int] = {}
    looks: dict[tuple, int] = {}
    for frame in frames:
        rgb, seg = frame.obs["rgb"], frame.obs["segmentation"]
        for v in range(len(VIEWS)):
            for sid, box, pixels in mask_boxes(seg[v], 20):
                if seg_label(sid) != "person" or box[3] - box[1] < min_height or sid not in frame.people:
                    continue
                app = frame.people[sid]["appearance"]
                key = (app["shirt"], app["trousers"], app.get("hat"), app.get("backpack"))
                images.append(rgb[v])
                boxes.append(box)
                identity.append(ids.setdefault((frame.episode, sid), len(ids)))
                look.append(looks.setdefault(key, len(looks)))
                episode.append(frame.episode)
    return CropSet(images, np.array(boxes), np.array(identity), np.array(look), np.array(episode), list(looks))


def describe(look: tuple[str, str, str | None, str | None], rng: np.random.Generator) -> str:
    """A training instruction for an appearance: a train-split ("seen") template or the grammar."""
    shirt, trousers, hat, backpack = look
    if rng.random() < 0.5:
        from comatrack.sim.instructions import describe as sim_describe
        from comatrack.sim.people import Appearance

        return sim_describe(Appearance(shirt=shirt, trousers=trousers, hat=hat, backpack=backpack), "seen", rng)
    return compose(shirt, trousers, rng, hat, backpack)


def build_vocabulary(rng: np.random.Generator, crops: CropSet) -> Vocabulary:
    words = set(COLOURS) | {"hat", "cap", "backpack"}
    for _ in range(3000):
        words |= set(tokenize(describe(crops.looks[int(rng.integers(len(crops.looks)))], rng)))
    return Vocabulary(sorted(words))


def jitter_boxes(boxes: np.ndarray, rng: np.random.Generator, amount: float = 0.1) -> np.ndarray:
    """Boxes (N, 4) shifted and scaled by up to ``amount`` of their size (detector imprecision)."""
    w = (boxes[:, 2] - boxes[:, 0])[:, None]
    h = (boxes[:, 3] - boxes[:, 1])[:, None]
    noise = rng.uniform(-amount, amount, (len(boxes), 4))
    return boxes + noise * np.hstack([w, h, w, h])


# --- losses -------------------------------------------------------------------------------------------

def focal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss, averaged over the number of centres."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    pos_loss = -torch.log(p) * (1 - p) ** 2 * pos
    neg_loss = -torch.log(1 - p) * p ** 2 * (1 - target) ** 4 * (1 - pos)
    return (pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp(min=1.0)


def supcon(query: torch.Tensor, keys: torch.Tensor, positive: torch.Tensor, temperature: float = 0.1,
           self_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Supervised contrastive loss: mean -log p(positive) over each query's positives (N, M bool)."""
    logits = query @ keys.T / temperature
    if self_mask is not None:
        logits = logits.masked_fill(self_mask, -1e9)
        positive = positive & ~self_mask
    log_prob = logits - torch.logsumexp(logits, dim=1, keepdim=True)
    counts = positive.sum(1)
    valid = counts > 0
    loss = -(log_prob * positive).sum(1)[valid] / counts[valid]
    return loss.mean() if valid.any() else logits.sum() * 0.0


# --- training -----------------------------------------------------------------------------------------

def train_detector(net: DetectorNet, images: np.ndarray, targets: dict[str, np.ndarray], args: TrainArgs,
                   rng: np.random.Generator, log=print) -> None:
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    n = len(images)
    steps = args.detector_epochs * max(1, n // args.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=steps)
    net.train()
    t0 = time.time()
    for step in range(steps):
        idx = rng.choice(n, args.batch, replace=False)
        x = torch.from_numpy(images[idx]).permute(0, 3, 1, 2).float() / 255.0
        t = {k: torch.from_numpy(v[idx]) for k, v in targets.items()}
        gain = torch.from_numpy(rng.uniform(0.75, 1.25, (len(idx), 1, 1, 1)).astype(np.float32))
        x = (x * gain).clamp(0, 1)
        if rng.random() < 0.5:  # horizontal flip: mirror maps, negate the x offset
            x = x.flip(-1)
            t = {k: v.flip(-1) for k, v in t.items()}
            t["offset"] = t["offset"].clone()
            t["offset"][:, 0] = -t["offset"][:, 0]  # cell w-1-i, centre w-c: the x offset changes sign
        heat, size, offset = net(x)
        mask = t["mask"][:, None]
        norm = mask.sum().clamp(min=1.0)
        loss = (focal_loss(heat, t["heat"]) + (F.l1_loss(size, t["size"], reduction="none") * mask).sum() / norm
                + (F.l1_loss(offset, t["offset"], reduction="none") * mask).sum() / norm)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0 or step == steps - 1:
            log(f"detector step {step}/{steps} loss {loss.item():.3f} ({time.time() - t0:.0f}s)")
    net.eval()


def train_embedders(crop_net: CropEncoder, text_net: TextEncoder, vocab: Vocabulary, crops: CropSet,
                    args: TrainArgs, rng: np.random.Generator, log=print) -> None:
    params = list(crop_net.parameters()) + list(text_net.parameters())
    opt = torch.optim.Adam(params, lr=args.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=args.embed_steps)
    by_episode: dict[int, np.ndarray] = {}
    for e in np.unique(crops.episode):
        by_episode[int(e)] = np.nonzero(crops.episode == e)[0]
    episodes = np.array(sorted(by_episode))
    crop_net.train()
    text_net.train()
    t0 = time.time()
    for step in range(args.embed_steps):
        chosen = []
        for e in rng.choice(episodes, min(6, len(episodes)), replace=False):
            members = by_episode[int(e)]
            for ident in np.unique(crops.identity[members]):
                pool = members[crops.identity[members] == ident]
                chosen.extend(rng.choice(pool, min(2, len(pool)), replace=False))
        idx = np.array(chosen)
        boxes = jitter_boxes(crops.boxes[idx], rng)
        x = crop_batch([crops.images[i] for i in idx], list(boxes))
        gain = torch.from_numpy(rng.uniform(0.85, 1.15, (len(idx), 1, 1, 1)).astype(np.float32))
        x = (x * gain).clamp(0, 1)
        if rng.random() < 0.5:
            x = x.flip(-1)
        emb = crop_net(x)
        ident = torch.from_numpy(crops.identity[idx])
        same = ident[:, None] == ident[None, :]
        eye = torch.eye(len(idx), dtype=torch.bool)
        reid = supcon(emb, emb, same, 0.1, eye)
        looks_in_batch = np.unique(crops.look[idx])
        texts = [describe(crops.looks[int(k)], rng) for k in looks_in_batch]
        temb = text_net(vocab.encode(texts))
        key = (lambda k: crops.looks[int(k)][:2])
        match = torch.tensor([[key(a) == key(b) for b in crops.look[idx]] for a in looks_in_batch])
        ground = supcon(temb, emb, match, 0.1) + supcon(emb, temb, match.T, 0.1)
        loss = reid + ground
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0 or step == args.embed_steps - 1:
            log(f"embed step {step}/{args.embed_steps} reid {reid.item():.3f} ground {ground.item():.3f} "
                f"({time.time() - t0:.0f}s)")
    crop_net.eval()
    text_net.eval()


def train(args: TrainArgs, log=print) -> dict:
    """Run the whole training; returns the checkpoint dict (also saved to ``args.out``)."""
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    frames = load_frames(args)
    log(f"{len(frames)} frames ({time.time() - t0:.0f}s)")
    images, targets = build_detection_set(frames)
    crops = build_crop_set(frames, args.min_height)
    log(f"{len(images)} views, {len(crops.boxes)} person crops, {len(np.unique(crops.identity))} identities")
    detector = DetectorNet()
    train_detector(detector, images, targets, args, rng, log)
    vocab = build_vocabulary(rng, crops)
    crop_net, text_net = CropEncoder(args.dim), TextEncoder(len(vocab), args.dim)
    train_embedders(crop_net, text_net, vocab, crops, args, rng, log)
    checkpoint = {
        "detector": detector.state_dict(), "crop": crop_net.state_dict(), "text": text_net.state_dict(),
        "vocab": list(vocab.words), "config": {"dim": args.dim, "vocab_size": len(vocab)},
        "args": {k: v for k, v in asdict(args).items()},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(checkpoint, out)
    log(f"saved {out} ({out.stat().st_size / 1e6:.2f} MB, {time.time() - t0:.0f}s total)")
    return checkpoint


def main(argv: list[str] | None = None) -> int:
    """``comatrack train-perception`` entry point: flags mirror :class:`TrainArgs`."""
    parser = argparse.ArgumentParser(prog="train-perception", description=__doc__.splitlines()[0])
    for f in fields(TrainArgs):
        default = f.default
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=type(default), default=default)
    args = TrainArgs(**vars(parser.parse_args(argv)))
    train(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
