"""Small torch networks for learned perception: a centre-heatmap detector, a crop encoder and a text encoder.

Shapes: images (B, 3, H, W) float in [0, 1]; the detector predicts at its ``stride`` s (4 by default,
``STRIDE``, the shipped checkpoint's; or 2): ``heat`` (B, C, H/s, W/s) logits for C = 2 classes (person,
robot), ``size`` (B, 2, H/s, W/s) box log-size ``log(w / s), log(h / s)``, ``offset`` (B, 2, H/s, W/s)
sub-cell centre offset in cells. Stride 2 adds a stride-2 path for far people (3-7 px wide at 128x96,
where half the stride-4 misses are boxes with IoU 0.1-0.5); trained from scratch beside stride 4 (30
epochs, same data) it reached val recall 0.836 at precision 0.937 against stride 4's 0.851 at 0.924, at
more cost per frame, so it is an option, not the default.
Crops (N, 3, CROP_H, CROP_W) float in [0, 1] -> embeddings (N, D); token ids (N, T) int64 -> (N, D);
both L2-normalised so a dot product is the cosine similarity.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .language import tokenize

STRIDE = 4
CLASSES = ("person", "robot")
CROP_H, CROP_W = 32, 16
PAD, UNK = 0, 1


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class DetectorNet(nn.Module):
    """Centre-heatmap detector (CenterNet-style), run on all views as one batch.

    A small feature pyramid, top-down: stride-16 context (``coarsest=16``) added to the stride-8 features,
    those added to the stride-4 features, then (``stride=2``) to the stride-2 stem features; the heads read
    the stride-``stride`` map. ``coarsest=8``, ``stride=4`` is the first checkpoints' architecture (same
    layer names, without ``deep16``/``lateral16``); the shipped one is ``coarsest=16``, ``stride=4``."""

    def __init__(self, width: int = 24, fine: int = 16, stride: int = STRIDE, coarsest: int = 16) -> None:
        super().__init__()
        if stride not in (2, 4):
            raise ValueError(f"stride must be 2 or 4, got {stride}")
        if coarsest not in (8, 16):
            raise ValueError(f"coarsest must be 8 or 16, got {coarsest}")
        self.stride, self.coarsest = stride, coarsest
        w = width
        self.stem = nn.Sequential(_conv(3, fine, 2), _conv(fine, w, 2), _conv(w, w))  # strides 2, 4, 4
        self.deep = nn.Sequential(_conv(w, 2 * w, 2), _conv(2 * w, 2 * w, dilation=2))  # stride 8
        if coarsest == 16:  # whole-body context for near people (receptive field ~60 -> ~150 px)
            self.deep16 = nn.Sequential(_conv(2 * w, 2 * w, 2), _conv(2 * w, 2 * w, dilation=2))
            self.lateral16 = nn.Conv2d(2 * w, 2 * w, 1)
        self.lateral = nn.Conv2d(2 * w, w, 1)
        self.neck = _conv(w, w)
        if stride == 2:
            self.lateral2 = nn.Conv2d(w, fine, 1)
            self.neck2 = nn.Sequential(  # depthwise-separable: the stride-2 map is 4x the cells of stride 4
                nn.Conv2d(fine, fine, 3, 1, 1, groups=fine, bias=False), nn.BatchNorm2d(fine), nn.ReLU(inplace=True),
                nn.Conv2d(fine, fine, 1, bias=False), nn.BatchNorm2d(fine), nn.ReLU(inplace=True))
        self.head = nn.Conv2d(fine if stride == 2 else w, len(CLASSES) + 4, 1)
        with torch.no_grad():
            self.head.bias[: len(CLASSES)].fill_(-4.0)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = (images - 0.5) / 0.25
        f2 = self.stem[0](x)
        f4 = self.stem[2](self.stem[1](f2))
        f8 = self.deep(f4)
        if self.coarsest == 16:
            f8 = f8 + F.interpolate(self.lateral16(self.deep16(f8)), size=f8.shape[-2:], mode="nearest")
        f4 = self.neck(f4 + F.interpolate(self.lateral(f8), size=f4.shape[-2:], mode="nearest"))
        if self.stride == 4:
            out = self.head(f4)
        else:
            out = self.head(self.neck2(f2 + F.interpolate(self.lateral2(f4), size=f2.shape[-2:], mode="nearest")))
        c = len(CLASSES)
        return out[:, :c], out[:, c:c + 2], out[:, c + 2:]


class CropEncoder(nn.Module):
    """Person crop -> L2-normalised appearance embedding, pooled in horizontal stripes (head/torso/legs)."""

    def __init__(self, dim: int = 32, stripes: int = 4) -> None:
        super().__init__()
        self.features = nn.Sequential(_conv(3, 16), _conv(16, 32, 2), _conv(32, 48))
        self.stripes = stripes
        self.project = nn.Sequential(nn.Linear(48 * stripes, 64), nn.ReLU(inplace=True), nn.Linear(64, dim))

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        x = self.features((crops - 0.5) / 0.25)
        x = F.adaptive_avg_pool2d(x, (self.stripes, 1)).flatten(1)
        return F.normalize(self.project(x), dim=1)


class TextEncoder(nn.Module):
    """Token ids -> L2-normalised embedding: word vectors, a local convolution, a BiGRU (packed, so
    padding never reaches it) and two-head attention pooling (padding masked)."""

    def __init__(self, vocab_size: int, dim: int = 32, hidden: int = 32, heads: int = 2) -> None:
        super().__init__()
        self.embed = nn.Embedding(vocab_size, hidden, padding_idx=PAD)
        self.local = nn.Conv1d(hidden, hidden, 3, padding=1)
        self.rnn = nn.GRU(hidden, hidden, batch_first=True, bidirectional=True)
        self.attend = nn.Linear(2 * hidden, heads)
        self.project = nn.Linear(2 * hidden * heads, dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        mask = tokens != PAD
        lengths = mask.sum(1).clamp(min=1)
        x = self.embed(tokens)
        x = x + F.relu(self.local(x.transpose(1, 2))).transpose(1, 2)
        packed = nn.utils.rnn.pack_padded_sequence(x, lengths.cpu(), batch_first=True, enforce_sorted=False)
        h, _ = self.rnn(packed)
        h, _ = nn.utils.rnn.pad_packed_sequence(h, batch_first=True, total_length=tokens.shape[1])
        scores = self.attend(h).masked_fill(~mask[..., None], -1e9)
        weights = torch.softmax(scores, dim=1)  # (N, T, heads)
        pooled = torch.einsum("nth,ntd->nhd", weights, h).flatten(1)
        return F.normalize(self.project(pooled), dim=1)


class Vocabulary:
    """Word <-> id table (0 = padding, 1 = unknown)."""

    def __init__(self, words: list[str]) -> None:
        self.words = ["<pad>", "<unk>"] + [w for w in words if w not in ("<pad>", "<unk>")]
        self.index = {w: i for i, w in enumerate(self.words)}

    def __len__(self) -> int:
        return len(self.words)

    def encode(self, texts: list[str], max_len: int = 40) -> torch.Tensor:
        """Token ids (N, T) int64, padded to the longest text (at most ``max_len``)."""
        ids = [[self.index.get(t, UNK) for t in tokenize(text)][:max_len] or [UNK] for text in texts]
        out = torch.zeros(len(ids), max(len(i) for i in ids), dtype=torch.long)
        for row, seq in enumerate(ids):
            out[row, : len(seq)] = torch.tensor(seq)
        return out


def fuse_batchnorm(module: nn.Module) -> nn.Module:
    """Fold every BatchNorm2d that directly follows a Conv2d in an ``nn.Sequential`` into the convolution
    (eval-mode inference only: same outputs up to float rounding, fewer kernels per frame). In place."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    for child in module.modules():
        if not isinstance(child, nn.Sequential):
            continue
        for i in range(len(child) - 1):
            conv, bn = child[i], child[i + 1]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                child[i] = fuse_conv_bn_eval(conv.eval(), bn.eval())
                child[i + 1] = nn.Identity()
    return module


def crop_batch(images: list[np.ndarray], boxes: list[np.ndarray]) -> torch.Tensor:
    """Crops (N, 3, CROP_H, CROP_W) float in [0, 1] of ``boxes`` (x0, y0, x1, y1) from RGB uint8 images."""
    out = np.zeros((len(boxes), CROP_H, CROP_W, 3), dtype=np.float32)
    for i, (image, box) in enumerate(zip(images, boxes)):
        h, w = image.shape[:2]
        x0, y0 = int(np.clip(np.floor(box[0]), 0, w - 1)), int(np.clip(np.floor(box[1]), 0, h - 1))
        x1, y1 = int(np.clip(np.ceil(box[2]), x0 + 1, w)), int(np.clip(np.ceil(box[3]), y0 + 1, h))
        out[i] = cv2.resize(image[y0:y1, x0:x1], (CROP_W, CROP_H), interpolation=cv2.INTER_LINEAR) / 255.0
    return torch.from_numpy(out).permute(0, 3, 1, 2).contiguous()


def decode(heat: torch.Tensor, size: torch.Tensor, offset: torch.Tensor, threshold: float = 0.3,
           max_per_image: int = 16, nms_iou: float = 0.5,
           stride: int = STRIDE) -> list[list[tuple[np.ndarray, float, int]]]:
    """Per image, ``(box (4,) px, score, class index)`` for heatmap peaks above ``threshold``.

    ``heat`` are logits (B, C, h, w); peaks are local maxima over 3x3 across classes; a box overlapping a
    better-scored one by more than ``nms_iou`` is dropped (two peaks on one body); ``stride``: pixels per
    cell of the maps (the detector's ``stride``).
    """
    prob = torch.sigmoid(heat)
    best, cls = prob.max(dim=1)  # (B, h, w)
    best = best.numpy()
    bs, ys, xs = _peaks(best, threshold)  # row-major: by image, then y, then x
    # one gather and one conversion for every peak of the batch (the per-peak tensor reads dominated)
    scores = best[bs, ys, xs]
    classes = cls.numpy()[bs, ys, xs]
    log_size = torch.from_numpy(size.numpy()[bs, :, ys, xs])  # (K, 2) log(w / stride), log(h / stride)
    half = torch.exp(log_size.clamp(-3, 4)).numpy().astype(float) * (stride / 2)  # (K, 2) w/2, h/2
    centre = (np.column_stack([xs, ys]) + 0.5 + offset.numpy()[bs, :, ys, xs].astype(float)) * stride
    boxes = np.concatenate([centre - half, centre + half], axis=1)  # (K, 4) x0, y0, x1, y1
    results = []
    for b in range(heat.shape[0]):
        rows = np.flatnonzero(bs == b)
        order = rows[torch.argsort(torch.from_numpy(scores[rows]), descending=True)[:max_per_image].numpy()] \
            if rows.size else rows
        dets = []
        for k in order.tolist():
            box = boxes[k]
            if all(_iou(box, kept) <= nms_iou for kept, _, _ in dets):  # peaks arrive best first
                dets.append((box, float(scores[k]), int(classes[k])))
        results.append(dets)
    return results


def _peaks(best: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices ``(b, y, x)`` (K,) each, row-major, of the cells of ``best`` (B, h, w) that reach ``threshold``
    and are the maximum of their 3x3 neighbourhood (outside the map counts as -inf): the peaks of a
    3x3 max-pool, tested only at the few cells above the threshold."""
    bs, ys, xs = np.nonzero(best >= threshold)
    if bs.size == 0:
        return bs, ys, xs
    padded = np.full((best.shape[0], best.shape[1] + 2, best.shape[2] + 2), -np.inf, dtype=best.dtype)
    padded[:, 1:-1, 1:-1] = best
    centre = best[bs, ys, xs]
    keep = np.ones(bs.size, dtype=bool)
    for dy in range(3):
        for dx in range(3):
            keep &= padded[bs, ys + dy, xs + dx] <= centre
    return bs[keep], ys[keep], xs[keep]


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    if w <= 0 or h <= 0:
        return 0.0
    inter = w * h
    return float(inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter))
