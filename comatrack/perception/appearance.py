"""Classical appearance: body-part crops, HSV colour-histogram embeddings and colour naming.

A person box is split by fixed fractions of its height into an upper-body (torso) and a lower-body
(legs) region, each taken from the central columns so that little background leaks in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property, lru_cache
from typing import Any, Sequence

import cv2
import numpy as np

from comatrack.contract import Detection, Observation
from comatrack.registry import register

from .common import detection_image, l2_normalise, make_config, require
from .language import COLOUR_RGB, SKIN_TONES

REGIONS: dict[str, tuple[float, float, float, float]] = {
    "head": (0.0, 0.12, 0.3, 0.7),
    "upper": (0.24, 0.46, 0.25, 0.75),
    "lower": (0.60, 0.92, 0.3, 0.7),
}
"""Region name -> (top, bottom, left, right) as fractions of the box's height/width."""


def region_pixels(image: np.ndarray, box: np.ndarray, region: str) -> np.ndarray:
    """RGB pixels (N, 3) uint8 of ``region`` of ``box`` in ``image`` (at least one pixel when the box
    overlaps the image, else empty)."""
    top, bottom, left, right = REGIONS[region]
    h, w = image.shape[:2]
    x0, y0, x1, y1 = (float(v) for v in box)
    bw, bh = x1 - x0, y1 - y0
    r0, r1 = y0 + top * bh, y0 + bottom * bh
    c0, c1 = x0 + left * bw, x0 + right * bw
    r0i, c0i = math.floor(min(max(r0, 0), h - 1)), math.floor(min(max(c0, 0), w - 1))
    r1i, c1i = math.ceil(min(max(r1, r0i + 1), h)), math.ceil(min(max(c1, c0i + 1), w))
    if x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h:
        return np.zeros((0, 3), dtype=np.uint8)
    return image[r0i:r1i, c0i:c1i].reshape(-1, 3)


def hsv_histogram(pixels: np.ndarray, hue_bins: int = 12, value_bins: int = 4,
                  saturation_threshold: int = 60, dark_threshold: int = 50) -> np.ndarray:
    """Normalised colour histogram (hue_bins * 2 + value_bins,) of RGB pixels (N, 3).

    Chromatic pixels (saturation >= threshold, value >= dark_threshold) vote into ``hue_bins`` hue bins
    split into dim/bright halves; the rest into ``value_bins`` brightness bins (black..white). Empty -> zeros.
    """
    n_bins = 2 * hue_bins + value_bins
    if len(pixels) == 0:
        return np.zeros(n_bins, dtype=np.float32)
    hsv = cv2.cvtColor(np.ascontiguousarray(pixels, dtype=np.uint8).reshape(-1, 1, 3), cv2.COLOR_RGB2HSV).reshape(-1, 3)
    h, s, v = hsv[:, 0].astype(int), hsv[:, 1].astype(int), hsv[:, 2].astype(int)
    chroma = (s >= saturation_threshold) & (v >= dark_threshold)
    hue_idx = (h * hue_bins) // 180
    bright = (v >= 150).astype(int)
    idx = np.where(chroma, hue_idx * 2 + bright, 2 * hue_bins + np.minimum(v * value_bins // 256, value_bins - 1))
    hist = np.bincount(idx, minlength=n_bins).astype(np.float32)
    return hist / hist.sum()


def _lab(rgb: np.ndarray) -> np.ndarray:
    rgb = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8).reshape(-1, 1, 3))
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB).reshape(-1, 3).astype(np.float32)


@dataclass(frozen=True)
class ColourNamer:
    """Soft colour naming: each pixel's probability of each palette colour from its CIELAB distance.

    ``palette``: ``(name, (r, g, b))`` pairs (default: :data:`COLOUR_RGB`); ``temperature``: Lab distance
    scale of the softmax; ``lightness_weight`` scales the L axis (< 1 tolerates shading).
    """

    palette: tuple[tuple[str, tuple[int, int, int]], ...] = tuple(COLOUR_RGB.items())
    temperature: float = 12.0
    lightness_weight: float = 0.6

    def __post_init__(self) -> None:
        require(len(self.palette) >= 2, "palette", "needs at least two colours")
        require(self.temperature > 0, "temperature", "must be > 0")
        require(self.lightness_weight > 0, "lightness_weight", "must be > 0")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.palette)

    @cached_property
    def _weighted_palette(self) -> tuple[np.ndarray, np.ndarray]:
        """The Lab axis weights (3,) and the weighted Lab colours (K, 3) of the palette."""
        weights = np.array([self.lightness_weight, 1.0, 1.0], dtype=np.float32)
        return weights, _lab(np.array([rgb for _, rgb in self.palette])) * weights

    def distribution(self, pixels: np.ndarray) -> np.ndarray:
        """Mean colour-name probabilities (K,) over RGB pixels (N, 3); uniform when empty."""
        k = len(self.palette)
        if len(pixels) == 0:
            return np.full(k, 1.0 / k, dtype=np.float32)
        weights, ref = self._weighted_palette
        lab = _lab(pixels) * weights
        d = np.linalg.norm(lab[:, None, :] - ref[None, :, :], axis=2)
        logits = -(d - d.min(axis=1, keepdims=True)) / self.temperature
        p = np.exp(logits)
        p /= p.sum(axis=1, keepdims=True)
        return p.mean(axis=0).astype(np.float32)


def chromaticity(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(r, g)`` chromaticity (..., 2) = (R, G) / (R + G + B) and brightness sum (...,) of RGB (..., 3).

    Chromaticity does not change when a surface is shaded (all channels scaled), which is what the
    renderer's lighting does to skin and clothing.
    """
    rgb = np.asarray(rgb, dtype=np.float32)
    total = rgb.sum(-1)
    return rgb[..., :2] / np.maximum(total, 1.0)[..., None], total


@lru_cache(maxsize=8)
def skin_lut(tolerance: float = 0.022, min_sum: float = 90.0,
             tones: tuple[tuple[int, int, int], ...] = SKIN_TONES) -> np.ndarray:
    """Boolean (32, 32, 32) table: is the RGB cell ``(r >> 3, g >> 3, b >> 3)`` skin-coloured, i.e. within
    ``tolerance`` of a skin tone's chromaticity and brighter than ``min_sum`` (R + G + B)."""
    levels = np.arange(32, dtype=np.float32) * 8 + 4
    grid = np.stack(np.meshgrid(levels, levels, levels, indexing="ij"), axis=-1)
    chroma, total = chromaticity(grid)
    ref, _ = chromaticity(np.array(tones))
    d = np.min(np.linalg.norm(chroma[..., None, :] - ref, axis=-1), axis=-1)
    return (d < tolerance) & (total >= min_sum)


def skin_image(image: np.ndarray, tolerance: float = 0.022) -> np.ndarray:
    """Boolean (H, W) skin mask of an RGB uint8 image via :func:`skin_lut`."""
    q = (np.asarray(image, dtype=np.uint8) >> 3).astype(np.intp)
    return skin_lut(float(tolerance)).ravel()[(q[..., 0] << 10) | (q[..., 1] << 5) | q[..., 2]]


def skin_fraction(pixels: np.ndarray, tolerance: float = 0.022) -> float:
    """Fraction of RGB pixels (N, 3) that are skin-coloured (see :func:`skin_lut`)."""
    if len(pixels) == 0:
        return 0.0
    return float(np.mean(skin_image(np.asarray(pixels, dtype=np.uint8).reshape(-1, 1, 3), tolerance)))


@dataclass(frozen=True)
class HSVEmbedderConfig:
    """``hue_bins``/``value_bins``: histogram resolution per body part; ``saturation_threshold`` (0-255):
    below it a pixel counts as achromatic; ``lower_weight``: weight of the legs histogram."""

    hue_bins: int = 12
    value_bins: int = 4
    saturation_threshold: int = 60
    lower_weight: float = 1.0

    def __post_init__(self) -> None:
        require(self.hue_bins >= 2, "hue_bins", "must be >= 2")
        require(self.value_bins >= 1, "value_bins", "must be >= 1")
        require(0 <= self.saturation_threshold <= 255, "saturation_threshold", "must be in [0, 255]")
        require(self.lower_weight >= 0, "lower_weight", "must be >= 0")


@register("embedder", "hsv")
class HSVEmbedder:
    """Embeds each detection as ``[sqrt(hist_upper), w * sqrt(hist_lower)]``, L2-normalised.

    Square-rooted histograms make the dot product the Bhattacharyya coefficient of the parts.
    """

    def __init__(self, config: HSVEmbedderConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(HSVEmbedderConfig, config, overrides)

    @property
    def dim(self) -> int:
        return 2 * (2 * self.config.hue_bins + self.config.value_bins)

    def embed_box(self, image: np.ndarray, box: np.ndarray) -> np.ndarray:
        """Embedding (D,) float32 of the person in ``box`` of an (H, W, 3) uint8 RGB ``image``."""
        c = self.config
        parts = [hsv_histogram(region_pixels(image, box, region), c.hue_bins, c.value_bins, c.saturation_threshold)
                 for region in ("upper", "lower")]
        vector = np.concatenate([np.sqrt(parts[0]), c.lower_weight * np.sqrt(parts[1])])
        return l2_normalise(vector)

    def embed(self, observation: Observation, detections: Sequence[Detection]) -> list[Detection]:
        """Detections with ``embedding`` set from their own view's image."""
        out = []
        for det in detections:
            image = detection_image(observation, det.view)
            out.append(replace(det, embedding=self.embed_box(image, det.box), extra={**det.extra, "embedder": "hsv"}))
        return out
