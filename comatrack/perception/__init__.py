"""Perception: multi-view detection, re-identification and instruction grounding (never imports sim).

Importing this package registers every stage: detectors ``"oracle"``, ``"classical"`` (alias ``"hsv"``)
and ``"cnn"``; embedders ``"hsv"`` and ``"cnn"``; grounders ``"keyword"`` and ``"text"``. The learned
stages load their checkpoint (``perception/data/perception_cnn.pt``) when constructed, not on import.
"""

from .appearance import ColourNamer, HSVEmbedder, HSVEmbedderConfig
from .bodies import BodySplitter
from .classical import ClassicalDetector, ClassicalDetectorConfig
from .common import PerceptionInputError
from .grounding import KeywordGrounder, KeywordGrounderConfig
from .language import Attributes, parse_instruction
from .learned import CNNDetector, CNNDetectorConfig, CNNEmbedder, CNNEmbedderConfig, TextGrounder, TextGrounderConfig
from .oracle import OracleDetector, OracleDetectorConfig
from .projection import LidarRefiner, box_floor_point, floor_point, fuse_views

__all__ = [
    "Attributes", "BodySplitter", "CNNDetector", "CNNDetectorConfig", "CNNEmbedder", "CNNEmbedderConfig",
    "TextGrounder", "TextGrounderConfig", "ClassicalDetector", "ClassicalDetectorConfig", "ColourNamer",
    "HSVEmbedder", "HSVEmbedderConfig", "KeywordGrounder", "KeywordGrounderConfig", "LidarRefiner",
    "OracleDetector", "OracleDetectorConfig", "PerceptionInputError", "box_floor_point", "floor_point",
    "fuse_views", "parse_instruction",
]
