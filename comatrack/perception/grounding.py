"""Keyword grounder: colour and garment words of the instruction vs. the crop's colour statistics."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from comatrack.contract import Detection, Observation
from comatrack.registry import register

from .appearance import ColourNamer, region_pixels, skin_fraction
from .common import PerceptionInputError, make_config, require
from .language import COLOUR_RGB, parse_instruction


@dataclass(frozen=True)
class KeywordGrounderConfig:
    """``palette``: colour name -> RGB pairs used to name crop colours; ``temperature``: softness of the
    naming (Lab units); ``hat_weight``: weight of the hat term; ``neutral``: score of every person when the
    instruction names no attribute; ``floor``: probability floor per term (keeps one bad term finite)."""

    palette: tuple[tuple[str, tuple[int, int, int]], ...] = tuple(COLOUR_RGB.items())
    temperature: float = 12.0
    hat_weight: float = 0.5
    neutral: float = 0.5
    floor: float = 1e-3

    def __post_init__(self) -> None:
        require(self.temperature > 0, "temperature", "must be > 0")
        require(self.hat_weight >= 0, "hat_weight", "must be >= 0")
        require(0.0 <= self.neutral <= 1.0, "neutral", "must be in [0, 1]")
        require(0.0 < self.floor < 1.0, "floor", "must be in (0, 1)")


@register("grounder", "keyword")
class KeywordGrounder:
    """Scores persons by the probability that their torso/legs/hat show the named colours.

    The score is the weighted geometric mean of the per-attribute colour probabilities, in (0, 1];
    robots score 0; with no attribute in the instruction every person scores ``neutral``. Backpacks are
    not scored (a classical crop cannot tell a backpack from a shirt reliably).
    """

    def __init__(self, config: KeywordGrounderConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(KeywordGrounderConfig, config, overrides)
        self._namer = ColourNamer(self.config.palette, self.config.temperature)
        self._index = {name: i for i, name in enumerate(self._namer.names)}

    def score(self, instruction: str, observation: Observation, detections: Sequence[Detection]) -> np.ndarray:
        """Scores (N,) in [0, 1] for ``detections``."""
        attrs = parse_instruction(instruction)
        scores = np.zeros(len(detections))
        for i, det in enumerate(detections):
            if det.label != "person":
                continue
            if attrs.empty:
                scores[i] = self.config.neutral
                continue
            image = observation.images.get(det.view)
            if image is None:
                raise PerceptionInputError(f"no image for view {det.view!r} to ground a detection in")
            scores[i] = self._person_score(np.asarray(image), det.box, attrs)
        return scores

    def _person_score(self, image: np.ndarray, box: np.ndarray, attrs) -> float:
        terms: list[tuple[float, float]] = []  # (log prob, weight)
        for slot, colour in (("upper", attrs.upper), ("lower", attrs.lower)):
            if colour is not None and colour in self._index:
                p = self._namer.distribution(region_pixels(image, box, slot))[self._index[colour]]
                terms.append((np.log(max(float(p), self.config.floor)), 1.0))
        if attrs.hat and self.config.hat_weight > 0:
            head = region_pixels(image, box, "head")
            if attrs.hat_colour is not None and attrs.hat_colour in self._index:
                p = self._namer.distribution(head)[self._index[attrs.hat_colour]]
            else:
                p = 1.0 - skin_fraction(head)
            terms.append((np.log(max(float(p), self.config.floor)), self.config.hat_weight))
        if not terms:
            return self.config.neutral
        total = sum(w for _, w in terms)
        return float(np.exp(sum(lp * w for lp, w in terms) / total))
