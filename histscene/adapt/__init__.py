"""Domain adaptation of historic inputs before localisation.

``token_cyclegan``: HistReNeRF's embedding-space CycleGAN on backbone token grids (historic -> contemporary);
``scene``: trained (or reused) on a built scene's historic-train vs target images (:func:`scene_token_cyclegan`).
"""

from histscene.adapt.scene import require_adaptation_images, scene_token_cyclegan
from histscene.adapt.token_cyclegan import (
    PRESETS,
    AdaptCheckpointMismatch,
    TokenCycleGan,
    TokenCycleGanConfig,
    adapt_tokens,
    config_digest,
    get_preset,
    load_checkpoint,
    save_checkpoint,
    train_token_cyclegan,
)

__all__ = [
    "PRESETS",
    "AdaptCheckpointMismatch",
    "TokenCycleGan",
    "TokenCycleGanConfig",
    "adapt_tokens",
    "config_digest",
    "get_preset",
    "load_checkpoint",
    "require_adaptation_images",
    "save_checkpoint",
    "scene_token_cyclegan",
    "train_token_cyclegan",
]
