"""Image features: global embedders (target selection) and patch-token encoders (the localiser).

``EMBEDDERS`` is the registry (a plain dict: name -> entry). ``load_embedder(name)`` builds one, falling back
to its classical substitute with a warning when learned weights are unavailable offline; ``encode_cached``
encodes images through the on-disk cache; ``embed_scene`` fills the cache for a scene's images;
``read_token_cache`` reads a backbone's token grids back (refusing a cache made by another backbone).
"""

from histscene.features.base import (
    CheckpointMismatch,
    Embedder,
    UnreadableImage,
    WeightsUnavailable,
    load_image,
    resize_short_center_crop,
)
from histscene.features.cache import CacheMismatch, FeatureCache, TokenGrids, encode_cached, read_token_cache
from histscene.features.registry import (
    DEFAULT_BACKBONE,
    EMBEDDERS,
    EmbedderEntry,
    LoadedEmbedder,
    backbones,
    load_embedder,
)
from histscene.features.scene import embed_scene, scene_images

__all__ = [
    "DEFAULT_BACKBONE",
    "EMBEDDERS",
    "CacheMismatch",
    "CheckpointMismatch",
    "Embedder",
    "EmbedderEntry",
    "FeatureCache",
    "LoadedEmbedder",
    "TokenGrids",
    "UnreadableImage",
    "WeightsUnavailable",
    "backbones",
    "embed_scene",
    "encode_cached",
    "load_embedder",
    "load_image",
    "read_token_cache",
    "resize_short_center_crop",
    "scene_images",
]
