"""Train the learned perception stages on simulator frames (CPU, deterministic, minutes).

1. Render labelled frames from the train split (:mod:`comatrack.learning.perception_data`); boxes come
   from the segmentation masks (the oracle), identities and appearance from the privileged info.
2. Train the centre-heatmap detector on all views (focal loss on the heatmap, L1 on size and offset, and
   ``1 - GIoU`` of the centre boxes), then calibrate its heatmap threshold on held-out train-split
   episodes (never rendered for training, never the val split): the lowest threshold whose precision
   reaches ``calib_precision``.
3. Train the crop encoder and the text encoder jointly: a supervised-contrastive re-ID loss (same person in
   other frames is positive) plus a text-to-crop InfoNCE (crops whose shirt and trousers match the
   instruction are positive). Instructions come from the train split's ("seen") templates and a
   compositional augmentation grammar built from those templates only (:mod:`comatrack.perception.phrases`),
   plus token noise (unknown words inserted, filler words dropped); the test split's templates are never used.
4. Save one checkpoint (``torch.load(..., weights_only=True)``): state dicts, vocabulary and config.

Entry point: :func:`main` (``argv`` as for argparse) or :func:`train` with :class:`TrainArgs`. The defaults
train everything from scratch (about 7,600 training frames from 360 DT and 60 duel-random train episodes,
the duel ones from both robots' cameras; 190 calibration frames, about 11,400 detector steps, 2,000
encoder steps) into ``runs/perception_cnn.pt``; run with ``--threads 1 --out SHIPPED_CHECKPOINT`` they
make the shipped checkpoint (``comatrack/perception/data/perception_cnn.pt``; README, "Learned stages").
Results are bit-identical for the same frames and ``threads`` (``workers`` does not change them). On a
shared, oversubscribed machine ``--threads 1`` is several times faster than 2 (thread barriers stall).
"""

from __future__ import annotations

import argparse
import ast
import inspect
import sys
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from comatrack.contract import SEG_PERSON_BASE, SEG_ROBOT_BASE, VIEWS
from comatrack.learning.perception_data import read_frame_cache, write_frame_cache
from comatrack.learning.runs import atomic_write
from comatrack.perception.language import COLOURS, tokenize
from comatrack.perception.common import box_iou
from comatrack.perception.networks import (CLASSES, PAD, STRIDE, UNK, CropEncoder, DetectorNet, TextEncoder,
                                           Vocabulary, crop_batch, decode)
from comatrack.perception.oracle import mask_boxes, seg_label
from comatrack.perception.phrases import LOWER, UPPER, compose

EPISODE_OFFSETS = {"duel-random": 10_000, "at": 20_000}
"""Added to the episode index of a suite's frames so that (episode, seg id) identities stay distinct."""
SHIPPED_CHECKPOINT = Path(__file__).resolve().parents[1] / "perception" / "data" / "perception_cnn.pt"
"""The checkpoint the ``learned`` preset loads; written only when ``--out`` names it."""


@dataclass
class TrainArgs:
    """Arguments of the perception training run."""

    out: str = "runs/perception_cnn.pt"
    """where to write the checkpoint (the shipped one is comatrack/perception/data/perception_cnn.pt; name it
    to replace it)"""
    episodes: int = 360
    """train-split DT episodes to render"""
    duel_episodes: int = 60
    """train-split duel-random episodes to render (robots in view)"""
    at_episodes: int = 0
    """train-split AT episodes to render for the detector only (crowds of look-alikes that cross and hide
    one another; their crops stay out of the encoders' data, where clones would be negatives that look
    the same)"""
    opponent_views: int = 1
    """1: duel episodes also give frames from the opponent's cameras, so the tracker's own (grey) body is
    labelled "robot" too (0: tracker frames only; then the opponent's perception never learns to see the
    tracker, and in duel-competitive it drives into it)"""
    every: int = 4
    """keep every n-th control step"""
    steps: int = 60
    """control steps rendered per episode"""
    calib_episodes: int = 12
    """held-out train-split DT episodes (after the training ones) for the threshold calibration"""
    calib_precision: float = 0.90
    """calibrated threshold: the lowest whose precision on the held-out frames reaches this"""
    cache: str = ""
    """pickle file caching the rendered frames with the arguments they were rendered with (empty: no cache;
    calibration frames go to <cache>.calib); a cache rendered with other arguments is refused"""
    detector_epochs: int = 12
    """passes over the views for the detector (0 with ``init``: keep its detector, only calibrate)"""
    embed_steps: int = 2000
    """optimiser steps of the crop/text encoders"""
    batch: int = 32
    """detector batch size (views)"""
    paste: float = 0.0
    """share of the detector's training views given a look-alike pasted beside one of its people
    (:func:`paste_clone`; the rendered frames and the cache are unchanged)"""
    giou_weight: float = 1.0
    """weight of the ``1 - GIoU`` box loss at the centre cells, beside the L1 size and offset terms"""
    lr: float = 3e-3
    """Adam learning rate"""
    dim: int = 32
    """embedding size"""
    stride: int = STRIDE
    """detector output stride: 4 (the shipped architecture) or 2 (an extra stride-2 path for far people)"""
    coarsest: int = 16
    """coarsest detector level: 16 (the shipped architecture: whole-body context for near people) or 8"""
    width: int = 24
    """detector channels at stride 4 (twice that at strides 8 and 16)"""
    min_height: float = 6.0
    """smallest box (px) used for crops"""
    seed: int = 0
    """seed of every generator"""
    threads: int = 2
    """torch CPU threads per stage (fixed for determinism)"""
    init: str = ""
    """checkpoint to start from (empty: from scratch): detector weights copied where the shapes match
    (warm start), and its crop encoder kept fixed (only the text encoder is trained, into its space)"""
    freeze_backbone: int = 0
    """1: with ``init``, keep the warm-started detector layers fixed and train only the new stride-2 path
    and the heads (a fraction of the compute of a full detector run)"""
    workers: int = 2
    """1: everything in this process; 2: frames rendered by two processes, and the encoder stage in a second
    process beside the detector's (same result)"""

    def __post_init__(self) -> None:
        """Check the arguments before any frame is rendered; ``ValueError`` names the flag."""
        counts = {"episodes": 0, "duel_episodes": 0, "at_episodes": 0, "every": 1, "steps": 1, "calib_episodes": 0,
                  "detector_epochs": 0, "embed_steps": 1, "batch": 1, "dim": 1, "width": 1, "threads": 1,
                  "workers": 1}
        for name, least in counts.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= {least}, got {value!r}")
        choices = {"stride": (2, 4), "coarsest": (8, 16), "opponent_views": (0, 1), "freeze_backbone": (0, 1)}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"--{name.replace('_', '-')} must be one of {allowed}, got {getattr(self, name)!r}")
        if not 0.0 <= self.paste <= 1.0:
            raise ValueError(f"--paste must be a share in [0, 1], got {self.paste!r}")
        if not 0.0 < self.calib_precision <= 1.0:
            raise ValueError(f"--calib-precision must be in (0, 1], got {self.calib_precision!r}")
        for name in ("giou_weight", "min_height"):
            if getattr(self, name) < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(self, name)!r}")
        if self.lr <= 0:
            raise ValueError(f"--lr must be > 0, got {self.lr!r}")
        if self.episodes + self.duel_episodes + self.at_episodes == 0:
            raise ValueError("--episodes, --duel-episodes and --at-episodes are all 0: no frames to train on")
        if self.detector_epochs == 0 and not self.init:
            raise ValueError("--detector-epochs 0 keeps a detector, so it needs --init (a checkpoint to start from)")
        if self.freeze_backbone and not self.init:
            raise ValueError("--freeze-backbone 1 needs --init (a checkpoint to start from)")
        if not self.out:
            raise ValueError("--out must name the checkpoint file to write")
        if self.init:
            self._check_init()

    def _check_init(self) -> None:
        """The ``init`` checkpoint exists, and where its detector is kept whole (``--detector-epochs 0``) or in
        part (``--freeze-backbone 1``) it has this run's detector shape: a warm start copies only the tensors
        whose shapes match, and the rest would be saved untrained."""
        if not Path(self.init).is_file():
            raise ValueError(f"--init {self.init!r} does not exist")
        if self.detector_epochs and not self.freeze_backbone:
            return
        try:
            state = torch.load(self.init, map_location="cpu", weights_only=True)
        except Exception as error:  # torch's own message for a foreign file suggests unsafe loading
            raise ValueError(f"--init {self.init!r} cannot be read as a perception checkpoint "
                             f"({type(error).__name__})") from None
        if not isinstance(state, dict) or not isinstance(state.get("config", {}), dict):
            raise ValueError(f"--init {self.init!r} is not a perception checkpoint")
        config = state.get("config", {})
        given = {"width": self.width, "stride": self.stride, "coarsest": self.coarsest}
        stored = {"width": int(config.get("width", 24)), "stride": int(config.get("stride", 4)),
                  "coarsest": int(config.get("coarsest", 8))}  # before those options: the first checkpoints'
        # a frozen backbone (stem, stride-8 path, lateral, neck) needs the init's width; the rest trains
        kept = given if self.detector_epochs == 0 else ("width",)
        differ = [f"--{name} {given[name]} (the init's {stored[name]})" for name in kept if given[name] != stored[name]]
        if differ:
            raise ValueError(f"--init {self.init!r} has another detector: {', '.join(differ)}; a kept or frozen "
                             "detector must have the init's shape")


# --- data ---------------------------------------------------------------------------------------------

def load_calibration_frames(args: TrainArgs) -> list:
    """Held-out train-split DT frames (episodes ``episodes .. episodes + calib_episodes - 1``), cached."""
    if not args.calib_episodes:
        return []
    path = Path(args.cache + ".calib") if args.cache else None
    key = cache_key(args, CALIBRATION_FIELDS)
    if path is not None and path.exists():
        return read_frame_cache(path, key)
    from comatrack.learning.perception_data import collect

    frames = collect("dt", "train", range(args.episodes, args.episodes + args.calib_episodes), every=args.every,
                     steps=args.steps, seed=args.seed)
    if path is not None:
        write_frame_cache(path, key, frames)
    return frames


TRAINING_FIELDS = ("episodes", "duel_episodes", "at_episodes", "opponent_views", "every", "steps", "seed")
"""The :class:`TrainArgs` that decide which training frames are rendered (a frame cache records them)."""
CALIBRATION_FIELDS = ("episodes", "calib_episodes", "every", "steps", "seed")
"""The same for the calibration frames (``episodes`` is where their episodes start)."""


def cache_key(args: TrainArgs, names: tuple[str, ...]) -> dict[str, int]:
    """The values of ``names`` in ``args``: what a frame cache was rendered with."""
    return {name: getattr(args, name) for name in names}


def _render(job: tuple[str, range, int, int, int, bool]) -> list:
    """Frames of one ``(suite, episodes, every, steps, seed, opponent_views)`` job of the train split (a
    pool task)."""
    from comatrack.learning.perception_data import collect

    suite, episodes, every, steps, seed, opponent_views = job
    return collect(suite, "train", episodes, every=every, steps=steps, seed=seed, opponent_views=opponent_views)


def load_frames(args: TrainArgs) -> list:
    """Rendered train frames (from the cache when it exists); ``workers`` processes render chunks of the
    episodes (the same frames as one process: an episode's frames depend only on its index and seed)."""
    key = cache_key(args, TRAINING_FIELDS)
    if args.cache and Path(args.cache).exists():
        return read_frame_cache(args.cache, key)
    chunks = np.array_split(np.arange(args.episodes), max(1, args.workers))
    dt_jobs = [("dt", range(int(c[0]), int(c[-1]) + 1), args.every, args.steps, args.seed, False)
               for c in chunks if len(c)]
    other_jobs = [("duel-random", range(args.duel_episodes), args.every, args.steps, args.seed,
                   bool(args.opponent_views))] if args.duel_episodes else []
    if args.at_episodes:
        other_jobs.append(("at", range(args.at_episodes), args.every, args.steps, args.seed, False))
    jobs = dt_jobs + other_jobs
    if args.workers > 1 and len(jobs) > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
            parts = pool.map(_render, jobs, chunksize=1)
    else:
        parts = [_render(job) for job in jobs]
    frames = [frame for part in parts[: len(dt_jobs)] for frame in part]
    for job, part in zip(other_jobs, parts[len(dt_jobs):]):
        for frame in part:  # keep identities (episode, seg id) distinct from the DT episodes'
            frame.episode += EPISODE_OFFSETS[job[0]]
        frames += part
    if args.cache:
        write_frame_cache(args.cache, key, frames)
    return frames


def detector_targets(boxes: list[tuple[np.ndarray, int]], height: int, width: int,
                     stride: int = STRIDE) -> dict[str, np.ndarray]:
    """CenterNet targets for one view: heat (C, h, w), size/offset (2, h, w), mask (h, w)."""
    h, w = height // stride, width // stride
    heat = np.zeros((len(CLASSES), h, w), np.float32)
    size = np.zeros((2, h, w), np.float32)
    offset = np.zeros((2, h, w), np.float32)
    mask = np.zeros((h, w), np.float32)
    ys, xs = np.mgrid[0:h, 0:w]
    for box, cls in sorted(boxes, key=lambda b: -(b[0][2] - b[0][0]) * (b[0][3] - b[0][1])):
        bw, bh = (box[2] - box[0]) / stride, (box[3] - box[1]) / stride
        cx, cy = (box[0] + box[2]) / 2 / stride, (box[1] + box[3]) / 2 / stride
        ix, iy = int(np.clip(np.floor(cx), 0, w - 1)), int(np.clip(np.floor(cy), 0, h - 1))
        sx, sy = max(0.5, bw / 6), max(0.5, bh / 6)
        g = np.exp(-0.5 * (((xs - ix) / sx) ** 2 + ((ys - iy) / sy) ** 2))
        heat[cls] = np.maximum(heat[cls], g)
        heat[cls, iy, ix] = 1.0
        size[:, iy, ix] = np.log(np.maximum([bw, bh], 0.25))
        offset[:, iy, ix] = (cx - ix - 0.5, cy - iy - 0.5)
        mask[iy, ix] = 1.0
    return {"heat": heat, "size": size, "offset": offset, "mask": mask}


def paste_clone(rgb: np.ndarray, seg: np.ndarray, rng: np.random.Generator,
                min_height: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Copies of one view's ``rgb`` (H, W, 3) and ``seg`` (H, W) with one person at least ``min_height`` px
    tall pasted a second time, shifted sideways by 0.5-1.1 of its box width: in front of everything half the
    time (the original is then partly hidden), else only over the scene (behind the people): look-alikes
    side by side or half behind one another, as AT's clones stand, where the shipped detector tends to put
    one box between the two. The copy gets its own segmentation id, so the boxes come from the masks.
    Unchanged copies when no person qualifies."""
    rgb, seg = rgb.copy(), seg.copy()
    people = [(sid, box) for sid, box, _ in mask_boxes(seg, 4)
              if seg_label(sid) == "person" and box[3] - box[1] >= min_height]
    if not people:
        return rgb, seg
    sid, box = people[int(rng.integers(len(people)))]
    shift = int(round(rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.1) * (box[2] - box[0]))) or 1
    in_front = rng.random() < 0.5
    ys, xs = np.nonzero(seg == sid)
    to = xs + shift
    keep = (to >= 0) & (to < seg.shape[1])
    ys, xs, to = ys[keep], xs[keep], to[keep]
    if not in_front:
        behind = seg[ys, to] < SEG_PERSON_BASE
        ys, xs, to = ys[behind], xs[behind], to[behind]
    person_ids = seg[(seg >= SEG_PERSON_BASE) & (seg < SEG_ROBOT_BASE)]
    rgb[ys, to] = rgb[ys, xs]  # the right side is gathered (a copy) before it is written
    seg[ys, to] = int(person_ids.max()) + 1
    return rgb, seg


def build_detection_set(frames: list, stride: int = STRIDE, paste: float = 0.0,
                        rng: np.random.Generator | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """All views as uint8 images (N, H, W, 3) and stacked targets; ``paste``: the share of views given a
    :func:`paste_clone` (drawn with ``rng``)."""
    if not 0.0 <= paste <= 1.0:
        raise ValueError(f"paste must be in [0, 1], got {paste}")
    if paste and rng is None:
        raise ValueError("paste > 0 needs an rng")
    images, targets = [], []
    for frame in frames:
        rgb, seg = frame.obs["rgb"], frame.obs["segmentation"]
        for v in range(len(VIEWS)):
            image, mask = rgb[v], seg[v]
            if paste and rng.random() < paste:
                image, mask = paste_clone(image, mask, rng)
            boxes = [(box, CLASSES.index(seg_label(sid))) for sid, box, _ in mask_boxes(mask, 4)
                     if seg_label(sid) is not None and box[3] - box[1] >= 3]
            images.append(image)
            targets.append(detector_targets(boxes, rgb.shape[1], rgb.shape[2], stride))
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
    """Person crops of ``frames`` for the encoders; AT frames are left out (their clones share one look,
    so as re-ID negatives they would ask the crop encoder to tell identical crops apart)."""
    images, boxes, identity, look, episode = [], [], [], [], []
    ids: dict[tuple, int] = {}
    looks: dict[tuple, int] = {}
    for frame in frames:
        if frame.suite == "at":
            continue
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


def token_noise(tokens: torch.Tensor, rng: np.random.Generator, keep: set[int], p_drop: float = 0.1,
                p_insert: float = 0.3) -> torch.Tensor:
    """Token ids (N, T) with word noise: each id not in ``keep`` (colour and garment words) dropped with
    ``p_drop``; with ``p_insert`` per text, 1-3 unknown-word ids inserted at random places (unseen
    phrasings are mostly words the vocabulary does not hold)."""
    rows = []
    for row in tokens.tolist():
        ids = [t for t in row if t != PAD]
        ids = [t for t in ids if t in keep or rng.random() >= p_drop] or ids
        if rng.random() < p_insert:
            for _ in range(int(rng.integers(1, 4))):
                ids.insert(int(rng.integers(len(ids) + 1)), UNK)
        rows.append(ids)
    out = torch.zeros(len(rows), max(len(r) for r in rows), dtype=torch.long)
    for i, ids in enumerate(rows):
        out[i, : len(ids)] = torch.tensor(ids)
    return out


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


def centre_giou_loss(size: torch.Tensor, offset: torch.Tensor, target_size: torch.Tensor,
                     target_offset: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean ``1 - GIoU`` of the boxes decoded at the centre cells (``mask`` (B, 1, h, w)); sizes are
    log-sizes and offsets sub-cell shifts, both in cells, as the detector predicts them. The L1 terms
    weigh a 1 px error the same on a far person as on a near one; this one weighs it by the box's size,
    as the IoU >= 0.5 detection criterion does."""
    cells = mask[:, 0] > 0
    if not cells.any():
        return size.sum() * 0.0

    def corners(log_size: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        wh = torch.exp(log_size.clamp(-3, 4)).permute(0, 2, 3, 1)[cells]
        xy = shift.permute(0, 2, 3, 1)[cells]
        return torch.cat([xy - wh / 2, xy + wh / 2], dim=1)

    a, b = corners(size, offset), corners(target_size, target_offset)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    inter = ((torch.minimum(a[:, 2], b[:, 2]) - torch.maximum(a[:, 0], b[:, 0])).clamp(min=0)
             * (torch.minimum(a[:, 3], b[:, 3]) - torch.maximum(a[:, 1], b[:, 1])).clamp(min=0))
    union = area_a + area_b - inter
    hull = ((torch.maximum(a[:, 2], b[:, 2]) - torch.minimum(a[:, 0], b[:, 0]))
            * (torch.maximum(a[:, 3], b[:, 3]) - torch.minimum(a[:, 1], b[:, 1])))
    giou = inter / union - (hull - union) / hull
    return (1.0 - giou).mean()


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
    frozen = [net.stem, net.deep, net.lateral, net.neck] if args.freeze_backbone else []
    for module in frozen:
        module.requires_grad_(False)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=args.lr)
    n = len(images)
    steps = args.detector_epochs * max(1, n // args.batch)
    if steps == 0:
        net.eval()
        return
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=steps)
    net.train()
    for module in frozen:
        module.eval()  # fixed BatchNorm statistics too
    t0 = time.time()
    for step in range(steps):
        idx = rng.choice(n, args.batch, replace=n < args.batch)  # fewer views than a batch: draw with replacement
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
        if args.giou_weight:
            loss = loss + args.giou_weight * centre_giou_loss(size, offset, t["size"], t["offset"], mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0 or step == steps - 1:
            log(f"detector step {step}/{steps} loss {loss.item():.3f} ({time.time() - t0:.0f}s)")
    net.eval()


def train_embedders(crop_net: CropEncoder, text_net: TextEncoder, vocab: Vocabulary, crops: CropSet,
                    args: TrainArgs, rng: np.random.Generator, log=print, train_crop: bool = True) -> None:
    """Joint re-ID + grounding training; ``train_crop=False`` keeps ``crop_net`` fixed (eval mode) and
    trains only the text encoder into its embedding space (grounding loss only)."""
    params = (list(crop_net.parameters()) if train_crop else []) + list(text_net.parameters())
    opt = torch.optim.Adam(params, lr=args.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=args.embed_steps)
    by_episode: dict[int, np.ndarray] = {}
    for e in np.unique(crops.episode):
        by_episode[int(e)] = np.nonzero(crops.episode == e)[0]
    episodes = np.array(sorted(by_episode))
    keep = {vocab.index[t] for word in (*COLOURS, *UPPER, *LOWER, "hat", "cap", "backpack")
            for t in tokenize(word) if t in vocab.index}
    crop_net.train(train_crop)
    text_net.train()
    fixed = None
    if not train_crop:  # the crop encoder is fixed: embed every crop once
        with torch.no_grad():
            fixed = torch.cat([crop_net(crop_batch(crops.images[i:i + 256], list(crops.boxes[i:i + 256])))
                               for i in range(0, len(crops.boxes), 256)])
    t0 = time.time()
    for step in range(args.embed_steps):
        chosen = []
        for e in rng.choice(episodes, min(6, len(episodes)), replace=False):
            members = by_episode[int(e)]
            for ident in np.unique(crops.identity[members]):
                pool = members[crops.identity[members] == ident]
                chosen.extend(rng.choice(pool, min(2, len(pool)), replace=False))
        idx = np.array(chosen)
        if fixed is None:
            boxes = jitter_boxes(crops.boxes[idx], rng)
            x = crop_batch([crops.images[i] for i in idx], list(boxes))
            gain = torch.from_numpy(rng.uniform(0.85, 1.15, (len(idx), 1, 1, 1)).astype(np.float32))
            x = (x * gain).clamp(0, 1)
            if rng.random() < 0.5:
                x = x.flip(-1)
            emb = crop_net(x)
            ident = torch.from_numpy(crops.identity[idx])
            same = ident[:, None] == ident[None, :]
            reid = supcon(emb, emb, same, 0.1, torch.eye(len(idx), dtype=torch.bool))
        else:
            emb = fixed[torch.from_numpy(idx)]
            reid = torch.zeros(())
        looks_in_batch = np.unique(crops.look[idx])
        texts = [describe(crops.looks[int(k)], rng) for k in looks_in_batch]
        temb = text_net(token_noise(vocab.encode(texts), rng, keep))
        key = (lambda k: crops.looks[int(k)][:2])
        match = torch.tensor([[key(a) == key(b) for b in crops.look[idx]] for a in looks_in_batch])
        ground = supcon(temb, emb, match, 0.1) + supcon(emb, temb, match.T, 0.1)
        loss = reid + ground if train_crop else ground
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0 or step == args.embed_steps - 1:
            log(f"embed step {step}/{args.embed_steps} reid {reid.item():.3f} ground {ground.item():.3f} "
                f"({time.time() - t0:.0f}s)")
    crop_net.eval()
    text_net.eval()


def calibrate_threshold(net: DetectorNet, frames: list, target_precision: float, min_height: float = 8.0,
                        iou_threshold: float = 0.5,
                        grid: tuple[float, ...] = tuple(np.round(np.arange(0.1, 0.71, 0.02), 2)),
                        fallback: float = 0.4) -> tuple[float, dict]:
    """Lowest heatmap threshold on ``grid`` whose person precision over ``frames`` reaches ``target_precision``
    (per view, IoU >= ``iou_threshold``, people at least ``min_height`` px tall, the evaluation's rules);
    the best-F1 threshold when none does, ``fallback`` without frames. Returns (threshold, {t: (P, R)})."""
    if not frames:
        return fallback, {}
    scored = []  # per prediction: (score, matched a big person, counts as false positive); plus truth count
    n_truth = 0
    net.eval()
    for frame in frames:
        x = torch.from_numpy(np.asarray(frame.obs["rgb"])).permute(0, 3, 1, 2).float() / 255.0
        with torch.inference_mode():
            found = decode(*net(x), threshold=min(grid), stride=getattr(net, "stride", STRIDE))
        for v, dets in enumerate(found):
            truth = [box for sid, box, _ in mask_boxes(frame.obs["segmentation"][v], 1) if seg_label(sid) == "person"]
            tb = np.array(truth).reshape(-1, 4)
            big = (tb[:, 3] - tb[:, 1]) >= min_height
            n_truth += int(big.sum())
            preds = [(box, score) for box, score, cls in dets if CLASSES[cls] == "person"]
            if not preds:
                continue
            iou = box_iou(np.array([b for b, _ in preds]), tb) if len(tb) else np.zeros((len(preds), 0))
            used = np.zeros(len(tb), bool)
            for p in np.argsort([-sc for _, sc in preds]):
                box, score = preds[p]
                cand = np.where(~used, iou[p], -1.0)
                t = int(np.argmax(cand)) if len(tb) else -1
                if t >= 0 and cand[t] >= iou_threshold:
                    used[t] = True
                    scored.append((score, bool(big[t]), False))
                elif box[3] - box[1] >= min_height and not (len(tb) and np.any((iou[p] >= iou_threshold) & ~big)):
                    scored.append((score, False, True))
    s = np.array(scored, dtype=float).reshape(-1, 3)
    table = {}
    for t in grid:
        keep = s[:, 0] >= t
        tp, fp = int(s[keep, 1].sum()), int(s[keep, 2].sum())
        table[float(t)] = (tp / max(tp + fp, 1), tp / max(n_truth, 1))
    reaching = [t for t, (p, _) in table.items() if p >= target_precision]
    if reaching:
        return min(reaching), table
    f1 = {t: 2 * p * r / max(p + r, 1e-9) for t, (p, r) in table.items()}
    return max(f1, key=f1.get), table


def load_init(args: TrainArgs) -> dict | None:
    """The ``init`` checkpoint's state (``weights_only``), or None."""
    return torch.load(args.init, map_location="cpu", weights_only=True) if args.init else None


def warm_start(net: torch.nn.Module, state: dict) -> int:
    """Copy the tensors of ``state`` whose name and shape match ``net``'s; returns how many were copied."""
    own = net.state_dict()
    matched = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    own.update(matched)
    net.load_state_dict(own)
    return len(matched)


def encoder_stage(args: TrainArgs, crops: CropSet, log=print) -> dict:
    """Build the vocabulary and train the crop/text encoders; their own generators (seed, 1), so the
    result does not depend on the detector stage or on running beside it. With ``init`` the crop
    encoder is the init checkpoint's, kept fixed, and only the text encoder is trained."""
    torch.manual_seed(args.seed + 1)
    rng = np.random.default_rng([args.seed, 1])
    vocab = build_vocabulary(rng, crops)
    crop_net, text_net = CropEncoder(args.dim), TextEncoder(len(vocab), args.dim)
    init = load_init(args)
    if init is not None:
        crop_net.load_state_dict(init["crop"])
    train_embedders(crop_net, text_net, vocab, crops, args, rng, log, train_crop=init is None)
    return {"crop": crop_net.state_dict(), "text": text_net.state_dict(), "vocab": list(vocab.words)}


def _encoder_worker(args: TrainArgs, out: str) -> None:
    """Subprocess body of ``workers=2``: the encoder stage on the cached frames, saved to ``out``."""
    torch.set_num_threads(args.threads)
    crops = build_crop_set(load_frames(args), args.min_height)
    torch.save(encoder_stage(args, crops, log=lambda m: print(f"[encoders] {m}", flush=True)), out)


def train(args: TrainArgs, log=print) -> dict:
    """Run the whole training; returns the checkpoint dict (also saved to ``args.out``).

    The detector stage (seeded with ``seed``) and the encoder stage (seeded with ``(seed, 1)``) are
    independent; ``workers=2`` runs the encoder stage in a second process at the same time (needs the
    frame cache, written first to a temporary file when ``cache`` is empty) with the same result as
    ``workers=1``. On one machine the same arguments write the same bytes to the same ``out``."""
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    frames = load_frames(args)
    log(f"{len(frames)} frames ({time.time() - t0:.0f}s)")
    worker = tmp = None
    if args.workers > 1:
        import multiprocessing
        import tempfile

        tmp = tempfile.TemporaryDirectory(prefix="train-perception-")
        worker_args = args  # the checkpoint records ``args``, never the temporary cache's random path
        if not args.cache:
            worker_args = replace(args, cache=str(Path(tmp.name) / "frames.pkl"))
            write_frame_cache(worker_args.cache, cache_key(args, TRAINING_FIELDS), frames)
        worker = multiprocessing.get_context("spawn").Process(
            target=_encoder_worker, args=(worker_args, str(Path(tmp.name) / "encoders.pt")))
        worker.start()
    images, targets = build_detection_set(frames, args.stride, args.paste, np.random.default_rng([args.seed, 2]))
    crops = None if worker is not None else build_crop_set(frames, args.min_height)
    del frames
    log(f"{len(images)} views")
    detector = DetectorNet(width=args.width, stride=args.stride, coarsest=args.coarsest)
    init = load_init(args)
    if init is not None:
        log(f"warm start: {warm_start(detector, init['detector'])} detector tensors from {args.init}")
    train_detector(detector, images, targets, args, rng, log)
    del images, targets
    calib = load_calibration_frames(args)
    threshold, table = calibrate_threshold(detector, calib, args.calib_precision)
    log(f"threshold {threshold:.2f} on {len(calib)} held-out frames: precision/recall "
        + " ".join(f"{t:.2f}:{p:.3f}/{r:.3f}" for t, (p, r) in table.items()))
    if worker is not None:
        worker.join()
        if worker.exitcode != 0:
            raise RuntimeError(f"encoder training process failed (exit code {worker.exitcode})")
        encoders = torch.load(Path(tmp.name) / "encoders.pt", map_location="cpu", weights_only=True)
        tmp.cleanup()
    else:
        log(f"{len(crops.boxes)} person crops, {len(np.unique(crops.identity))} identities")
        encoders = encoder_stage(args, crops, log)
    checkpoint = {
        "detector": detector.state_dict(), **encoders,
        "config": {"dim": args.dim, "vocab_size": len(encoders["vocab"]), "threshold": threshold,
                   "stride": detector.stride, "coarsest": detector.coarsest, "width": args.width},
        "args": asdict(args),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(lambda tmp: torch.save(checkpoint, tmp), out)  # a run stopped here leaves the old file whole
    log(f"saved {out} ({out.stat().st_size / 1e6:.2f} MB, {time.time() - t0:.0f}s total)")
    return checkpoint


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each annotated field of the dataclass ``cls``, by field name, whitespace folded
    (empty where the source is not installed, as in a bytecode-only build)."""
    try:
        body = ast.parse(inspect.getsource(cls)).body[0].body
    except (OSError, TypeError):
        return {}
    return {field.target.id: " ".join(doc.value.value.split())
            for field, doc in zip(body, body[1:])
            if isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name)
            and isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant) and isinstance(doc.value.value, str)}


def main(argv: list[str] | None = None) -> int:
    """``comatrack train-perception`` entry point: flags mirror :class:`TrainArgs` (help from its field docs)."""
    parser = argparse.ArgumentParser(prog="comatrack train-perception", description=__doc__.splitlines()[0])
    docs = field_docs(TrainArgs)
    for f in fields(TrainArgs):
        default = f.default
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=type(default), default=default,
                            help=f"{docs.get(f.name, '')} (default {default!r})".replace("%", "%%").lstrip())
    try:
        args = TrainArgs(**vars(parser.parse_args(argv)))
    except ValueError as error:
        parser.error(str(error))
    try:
        train(args)
    except (ValueError, OSError) as error:
        print(f"comatrack train-perception: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
