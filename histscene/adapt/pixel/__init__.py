"""Pixel-space image translation (historic -> contemporary look) before the backbone: CycleGAN, CUT, UNIT and
MUNIT, one file each, one shared training loop (``train``) and presets (``config``). docs/ADAPTATION.md."""

from histscene.adapt.pixel.config import MODELS, PRESETS, PixelConfig, get_preset
from histscene.adapt.pixel.train import (
    PixelCheckpointMismatch,
    Translator,
    build_model,
    load_translator,
    scene_translator,
    train_translator,
)

__all__ = [
    "MODELS",
    "PRESETS",
    "PixelCheckpointMismatch",
    "PixelConfig",
    "Translator",
    "build_model",
    "get_preset",
    "load_translator",
    "scene_translator",
    "train_translator",
]
