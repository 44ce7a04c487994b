"""Domain adaptation of historic inputs before localisation.

``token_cyclegan``: HistReNeRF's embedding-space CycleGAN on backbone token grids (historic -> contemporary).
"""

from histscene.adapt.token_cyclegan import (
    PRESETS,
    AdaptCheckpointMismatch,
    TokenCycleGan,
    TokenCycleGanConfig,
    adapt_tokens,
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
    "get_preset",
    "load_checkpoint",
    "save_checkpoint",
    "train_token_cyclegan",
]
