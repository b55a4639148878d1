"""Learned perception stages (torch): CNN detector, CNN crop embedder and text grounder.

All three share one checkpoint written by :mod:`comatrack.learning.perception_training` and read with
``torch.load(weights_only=True)``. The detector runs the four views as one batch; the embedder encodes
person crops (from any detector); the grounder embeds the instruction with the text encoder trained
jointly with the crop encoder and scores each person by cosine similarity.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from comatrack.contract import VIEWS, Detection, Observation
from comatrack.registry import register

from .bodies import BodySplitter, locate_bodies
from .common import check_cameras, check_images, clean_lidar, detection_image, make_config, require
from .language import parse_instruction
from .networks import (CLASSES, CropEncoder, DetectorNet, TextEncoder, Vocabulary, crop_batch, decode,
                       fuse_batchnorm)
from .projection import NOMINAL_HEIGHT, feet_hidden, fuse_views, refiners_by_label

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "data" / "perception_cnn.pt"


@dataclass(frozen=True)
class LearnedModels:
    """The three networks and the vocabulary of one checkpoint (eval mode, no grad)."""

    detector: DetectorNet
    crop: CropEncoder
    text: TextEncoder
    vocab: Vocabulary
    threshold: float = 0.4
    """heatmap threshold calibrated by the training run on held-out train frames"""


@lru_cache(maxsize=4)
def load_models(path: str | Path = DEFAULT_CHECKPOINT) -> LearnedModels:
    """Load (and cache) a checkpoint; raises ``FileNotFoundError`` with the training command if missing."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no perception checkpoint at {path}; train one with "
                                "comatrack.learning.perception_training.main()")
    state = torch.load(path, map_location="cpu", weights_only=True)
    vocab = Vocabulary(list(state["vocab"])[2:])
    dim = int(state["config"]["dim"])
    config = state["config"]
    shape = {"stride": int(config.get("stride", 4)),  # checkpoints before the stride-2 option: 4
             "coarsest": int(config.get("coarsest", 8)),  # before the stride-16 level: 8
             "width": int(config.get("width", 24))}  # before the width option: 24
    try:
        detector = DetectorNet(**shape)
    except ValueError as error:
        raise ValueError(f"checkpoint {path} has a detector this version cannot build: {error}") from None
    crop, text = CropEncoder(dim), TextEncoder(len(vocab), dim)
    detector.load_state_dict(state["detector"])
    crop.load_state_dict(state["crop"])
    text.load_state_dict(state["text"])
    for net in (detector, crop, text):
        net.eval()
        for p in net.parameters():
            p.requires_grad_(False)
    fuse_batchnorm(detector)  # inference only: BatchNorm folded into the convolutions (latency)
    fuse_batchnorm(crop)
    return LearnedModels(detector, crop, text, vocab, float(state["config"].get("threshold", 0.4)))


@dataclass(frozen=True)
class CNNDetectorConfig:
    """``checkpoint``: path of the trained weights; ``threshold``: heatmap score to keep a peak (None: the
    checkpoint's, calibrated by the training run on held-out train-split frames for precision >= 0.9);
    ``fuse_distance`` (m): floor distance merging one body seen in two views; ``use_lidar``: refine range;
    ``body_radius`` (m): a person's surface-to-centre distance for the lidar refiner; ``robot_body_radius``
    (m): a robot's (half the width of the robot dog's body, which the lidar mostly strikes from the side);
    ``robot_cluster_gap`` (m): a robot's lidar surface grows past its box while neighbouring returns are
    this close in range (0: only the rays inside the box; see :class:`~.projection.LidarRefiner`);
    ``pixel_sigma`` (px): box-edge noise; ``robot_height`` (m); ``robots``; ``split_bodies``: a person box
    whose lidar surface strikes two bodies gives one detection per body, and a second detection of one
    body in a view is dropped (:class:`~.bodies.BodySplitter`; needs ``use_lidar``); ``split_depth`` (m):
    the splitter's ``depth``; ``feet_behind_robots``: a person box whose bottom edge lies inside a robot's
    box that reaches lower in the view (a robot dog between the camera and the person hides the feet) is
    put on the floor from its top at the nominal height (:func:`~.projection.feet_hidden`); off by
    default: the shipped proposer learned from floor points without it, and with it the ``learned``
    preset gained duel-static and lost duel-competitive (docs/experiments.md, "Results": feet behind the
    other robot)."""

    checkpoint: str = str(DEFAULT_CHECKPOINT)
    threshold: float | None = None
    fuse_distance: float = 0.7
    use_lidar: bool = True
    body_radius: float = 0.2
    robot_body_radius: float = 0.15
    robot_cluster_gap: float = 0.2
    pixel_sigma: float = 1.0
    robot_height: float = 0.4
    robots: bool = True
    split_bodies: bool = True
    split_depth: float = 0.0
    feet_behind_robots: bool = False

    def __post_init__(self) -> None:
        require(self.threshold is None or 0.0 < self.threshold < 1.0, "threshold", "must be in (0, 1) or None")
        require(self.fuse_distance > 0, "fuse_distance", "must be > 0")
        require(self.body_radius >= 0, "body_radius", "must be >= 0")
        require(self.robot_body_radius >= 0, "robot_body_radius", "must be >= 0")
        require(self.robot_cluster_gap >= 0, "robot_cluster_gap", "must be >= 0")
        require(self.pixel_sigma > 0, "pixel_sigma", "must be > 0")
        require(self.robot_height > 0, "robot_height", "must be > 0")
        require(self.split_depth >= 0, "split_depth", "must be >= 0")


@register("detector", "cnn")
class CNNDetector:
    """Centre-heatmap CNN over the four views in one batch; boxes on the floor, fused across views."""

    def __init__(self, config: CNNDetectorConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(CNNDetectorConfig, config, overrides)
        self.models = load_models(self.config.checkpoint)
        self.threshold = self.models.threshold if self.config.threshold is None else self.config.threshold
        self._refiners = refiners_by_label(self.config.body_radius, self.config.robot_body_radius,
                                           self.config.robot_cluster_gap)
        self._splitter = BodySplitter(depth=self.config.split_depth) if self.config.split_bodies else None

    def detect(self, observation: Observation) -> list[Detection]:
        check_cameras(observation)
        check_images(observation)
        c = self.config
        batch = np.stack([np.asarray(observation.images[v]) for v in VIEWS])
        x = torch.from_numpy(batch).permute(0, 3, 1, 2).float().div_(255.0)
        with torch.inference_mode():
            heat, size, offset = self.models.detector(x)
        lidar = clean_lidar(observation) if c.use_lidar else None
        splitter = self._splitter if lidar is not None else None
        bodies = None  # the scan's bodies, found when the first person box needs them
        detections = []
        for view, found in zip(VIEWS, decode(heat, size, offset, self.threshold, stride=self.models.detector.stride)):
            camera = observation.cameras[view]
            limits = [camera.width, camera.height, camera.width, camera.height]
            boxes = [(np.clip(box, 0, limits), score, CLASSES[cls]) for box, score, cls in found]
            robot_boxes = [box for box, _, label in boxes if label == "robot"] if c.feet_behind_robots else []
            in_view = []
            for box, score, label in boxes:
                if label == "robot" and not c.robots:
                    continue
                if box[2] - box[0] < 1 or box[3] - box[1] < 1:
                    continue
                height = NOMINAL_HEIGHT if label == "person" else c.robot_height
                body_splitter = splitter if label == "person" else None
                if body_splitter is not None and bodies is None:
                    bodies = body_splitter.bodies(*lidar)
                feet_seen = label != "person" or not feet_hidden(box, robot_boxes)
                for body_box, xy, cov, refined, split in locate_bodies(camera, box, lidar, self._refiners[label],
                                                                        body_splitter, bodies, c.pixel_sigma, height,
                                                                        feet_seen):
                    extra = {"lidar": refined, "split": True} if split else {"lidar": refined}
                    in_view.append(Detection(view=view, box=body_box, score=score, label=label, floor_xy=xy,
                                             floor_cov=cov, extra=extra))
            detections += splitter.drop_duplicates(in_view) if splitter is not None else in_view
        return fuse_views(detections, c.fuse_distance)


@dataclass(frozen=True)
class CNNEmbedderConfig:
    """``checkpoint``: path of the trained weights."""

    checkpoint: str = str(DEFAULT_CHECKPOINT)


@register("embedder", "cnn")
class CNNEmbedder:
    """Embeds each detection's crop with the trained crop encoder (one batch per call)."""

    def __init__(self, config: CNNEmbedderConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(CNNEmbedderConfig, config, overrides)
        self.models = load_models(self.config.checkpoint)

    def embed(self, observation: Observation, detections: Sequence[Detection]) -> list[Detection]:
        if not detections:
            return []
        images = []
        for det in detections:
            images.append(detection_image(observation, det.view))
        with torch.inference_mode():
            emb = self.models.crop(crop_batch(images, [d.box for d in detections])).numpy()
        return [replace(det, embedding=e, extra={**det.extra, "embedder": "cnn"}) for det, e in zip(detections, emb)]


@dataclass(frozen=True)
class TextGrounderConfig:
    """``checkpoint``: path of the trained weights; ``neutral``: score of every person when the
    instruction names no attribute (e.g. AT's "the first person in your line of sight")."""

    checkpoint: str = str(DEFAULT_CHECKPOINT)
    neutral: float = 0.5

    def __post_init__(self) -> None:
        require(0.0 <= self.neutral <= 1.0, "neutral", "must be in [0, 1]")


@register("grounder", "text")
class TextGrounder:
    """Score = (1 + cos(text embedding, crop embedding)) / 2 per person, in [0, 1]; robots score 0.

    Detections not embedded by :class:`CNNEmbedder` are embedded with the matching crop encoder first.
    """

    def __init__(self, config: TextGrounderConfig | None = None, **overrides: Any) -> None:
        self.config = make_config(TextGrounderConfig, config, overrides)
        self.models = load_models(self.config.checkpoint)
        self._embedder = CNNEmbedder(checkpoint=self.config.checkpoint)
        self._cache: dict[str, np.ndarray] = {}

    def text_embedding(self, instruction: str) -> np.ndarray:
        """Embedding (D,) of an instruction (cached per string)."""
        if instruction not in self._cache:
            with torch.inference_mode():
                self._cache[instruction] = self.models.text(self.models.vocab.encode([instruction]))[0].numpy()
        return self._cache[instruction]

    def score(self, instruction: str, observation: Observation, detections: Sequence[Detection]) -> np.ndarray:
        scores = np.zeros(len(detections))
        people = [i for i, d in enumerate(detections) if d.label == "person"]
        if not people:
            return scores
        if parse_instruction(instruction).empty:
            scores[people] = self.config.neutral
            return scores
        chosen = [detections[i] for i in people]
        if any(d.embedding is None or d.extra.get("embedder") != "cnn" for d in chosen):
            chosen = self._embedder.embed(observation, chosen)
        text = self.text_embedding(instruction)
        scores[people] = (1.0 + np.array([float(d.embedding @ text) for d in chosen])) / 2.0
        return scores
