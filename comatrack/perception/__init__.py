"""Perception: multi-view detection, re-identification and instruction grounding (never imports sim).

Importing this package registers the classical and oracle stages: detectors ``"oracle"``,
``"classical"`` (alias ``"hsv"``), embedder ``"hsv"``, grounder ``"keyword"``. The learned stages
(``"cnn"`` detector/embedder, ``"text"`` grounder) register when :mod:`comatrack.perception.learned`
is imported (it needs torch), which this package does lazily on first use of those names.
"""

from .appearance import ColourNamer, HSVEmbedder, HSVEmbedderConfig
from .classical import ClassicalDetector, ClassicalDetectorConfig
from .common import PerceptionInputError
from .grounding import KeywordGrounder, KeywordGrounderConfig
from .language import Attributes, parse_instruction
from .oracle import OracleDetector, OracleDetectorConfig
from .projection import LidarRefiner, box_floor_point, floor_point, fuse_views

__all__ = [
    "Attributes", "ClassicalDetector", "ClassicalDetectorConfig", "ColourNamer", "HSVEmbedder",
    "HSVEmbedderConfig", "KeywordGrounder", "KeywordGrounderConfig", "LidarRefiner", "OracleDetector",
    "OracleDetectorConfig", "PerceptionInputError", "box_floor_point", "floor_point", "fuse_views",
    "parse_instruction",
]
