"""Embedding a scene's images (read through its manifests) into the feature cache."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from histscene.config import SceneConfig
from histscene.errors import HistsceneError
from histscene.features.cache import encode_cached
from histscene.features.registry import EMBEDDERS, LoadedEmbedder, load_embedder
from histscene.layout import ROLES, SceneLayout

log = logging.getLogger(__name__)


def scene_images(layout: SceneLayout, role: str) -> list[tuple[str, Path, str | None]]:
    """``(image_id, absolute path, sha256 or None)`` for every row of ``layout.manifest(role)``."""
    import pandas as pd

    path = layout.manifest(role)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no {role} manifest; run the ingest stage first")
    frame = pd.read_parquet(path)
    for column in ("image_id", "path"):
        if column not in frame.columns:
            raise HistsceneError(f"{path}: manifest has no column {column!r} (docs/CONTRACTS.md#manifests)")
    out = []
    for k, row in enumerate(frame.itertuples(index=False)):
        if not isinstance(row.path, str) or not row.path:
            raise HistsceneError(f"{path}: row {k} (image_id {row.image_id!r}) has no path")
        sha = getattr(row, "sha256", None)
        out.append((str(row.image_id), layout.abs(row.path), sha if isinstance(sha, str) and sha else None))
    return out


def embedder_options(scene: SceneConfig, name: str) -> dict:
    """The configured keyword arguments for embedder ``name`` (``scene.build.filter.options[name]``)."""
    return dict(scene.build.filter.options.get(name, {}))


def embed_scene(
    *,
    scene: SceneConfig,
    layout: SceneLayout,
    embedder: str,
    roles: tuple[str, ...] = ROLES,
    overwrite: bool = False,
    loaded: LoadedEmbedder | None = None,
) -> dict:
    """Encode every image of ``roles`` with ``embedder`` into ``layout.feature_cache_dir``.

    Returns a JSON-able summary: per role the numbers encoded and skipped (unreadable, with reasons), the
    embedder used (``fallback: true`` when a classical substitute replaced it) and the cache folder.
    """
    if embedder not in EMBEDDERS:
        raise HistsceneError(f"unknown embedder {embedder!r}; known: {', '.join(EMBEDDERS)}")
    loaded = loaded or load_embedder(embedder, options=embedder_options(scene, embedder))
    summary: dict = {"scene": scene.name, **loaded.info(), "roles": {}}
    for role in roles:
        feats, unreadable = encode_cached(
            loaded.embedder, scene_images(layout, role), cache_root=layout.feature_cache_dir, overwrite=overwrite
        )
        shape = next(iter(feats.values())).shape if feats else None
        summary["roles"][role] = {
            "encoded": len(feats),
            "unreadable": len(unreadable),
            "unreadable_reasons": unreadable,
            "shape": list(shape) if shape is not None else None,
        }
    from histscene.features.cache import FeatureCache

    summary["cache_dir"] = str(FeatureCache(layout.feature_cache_dir, loaded.embedder).dir)
    return summary


def stack(features: dict[str, np.ndarray], ids: list[str]) -> np.ndarray:
    """Features of ``ids`` stacked in that order: (N, ...) float32."""
    return np.stack([features[i] for i in ids]).astype(np.float32)
