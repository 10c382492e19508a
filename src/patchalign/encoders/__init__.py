"""Encoders: frozen CLIP vision and language towers, and the point-region PointNet."""

from patchalign.encoders.language import CLIPTextEncoder, LanguageEncoder, MiniLMEncoder, build_language_encoder
from patchalign.encoders.regions import MiniPointNet, PointRegions, RegionEncoder
from patchalign.encoders.vision import FrozenCLIPResNet, SingleLevelPyramid, VisionEncoder

__all__ = [
    "CLIPTextEncoder", "FrozenCLIPResNet", "LanguageEncoder", "MiniLMEncoder", "MiniPointNet",
    "PointRegions", "RegionEncoder", "SingleLevelPyramid", "VisionEncoder", "build_language_encoder",
]
