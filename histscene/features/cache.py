"""On-disk embedding cache: each image is encoded once per (embedder, weights, preprocessing).

Layout under ``layout.feature_cache_dir``::

    <embedder name>-<digest of embedder.describe()>/
        meta.json        the description the digest was made from
        index.json       {image_id: {"digest": content digest of the image file, "file": "<image_id>.npy"}}
        <image_id>.npy   float32: (D,) for a global embedder, (16, 16, D) for a patch encoder

Every file is written atomically; an array missing from the index (an interrupted run) is simply recomputed.
An entry is valid only while the image's content digest (the manifest's sha256) is unchanged.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from histscene.features.base import Embedder, UnreadableImage, describe_digest, load_image
from histscene.io import sha256_file
from histscene.layout import atomic_path, read_json, write_json

log = logging.getLogger(__name__)


class FeatureCache:
    """The cache folder of one embedder under ``root`` (``layout.feature_cache_dir``)."""

    def __init__(self, root: str | Path, embedder: Embedder) -> None:
        self.description = embedder.describe()
        self.dir = Path(root) / f"{embedder.name}-{describe_digest(self.description)}"
        self._index_path = self.dir / "index.json"
        self.index: dict[str, dict] = read_json(self._index_path) if self._index_path.exists() else {}

    def get(self, image_id: str, digest: str) -> np.ndarray | None:
        """The cached array of ``image_id`` if present and made from the same image content, else None."""
        entry = self.index.get(image_id)
        if entry is None or entry.get("digest") != digest:
            return None
        path = self.dir / entry["file"]
        try:
            return np.load(path)
        except (OSError, ValueError):
            return None

    def put(self, items: dict[str, tuple[np.ndarray, str]]) -> None:
        """Store ``{image_id: (array, content digest)}``: arrays first, then the index (both atomic)."""
        if not items:
            return
        if not (self.dir / "meta.json").exists():
            write_json(self.dir / "meta.json", self.description)
        for image_id, (array, digest) in items.items():
            with atomic_path(self.dir / f"{image_id}.npy", suffix=".npy") as tmp, tmp.open("wb") as f:
                np.save(f, np.asarray(array, dtype=np.float32))
            self.index[image_id] = {"digest": digest, "file": f"{image_id}.npy"}
        write_json(self._index_path, dict(sorted(self.index.items())))


def encode_cached(
    embedder: Embedder,
    images: list[tuple[str, Path, str | None]],
    *,
    cache_root: str | Path,
    overwrite: bool = False,
    batch_size: int = 16,
    progress: bool = True,
) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Encode images through the cache.

    images: ``(image_id, path, content digest or None)``; a None digest is computed from the file.
    Returns ``(features, unreadable)``: ``features[image_id]`` is (D,) or (16, 16, D) float32;
    ``unreadable[image_id]`` is the reason an image was skipped (it is logged, never fatal).
    """
    from tqdm import tqdm

    cache = FeatureCache(cache_root, embedder)
    features: dict[str, np.ndarray] = {}
    unreadable: dict[str, str] = {}
    todo: list[tuple[str, Path, str]] = []
    for image_id, path, digest in images:
        if digest is None:
            if not Path(path).is_file():
                unreadable[image_id] = f"{path}: no such file"
                log.warning("skipping %s: %s", image_id, unreadable[image_id])
                continue
            digest = sha256_file(path)
        hit = None if overwrite else cache.get(image_id, digest)
        if hit is not None:
            features[image_id] = hit
        else:
            todo.append((image_id, Path(path), digest))
    bar = tqdm(total=len(todo), desc=f"embed {embedder.name}", unit="img", disable=not progress or not todo)
    for start in range(0, len(todo), batch_size):
        batch, pixels = [], []
        for image_id, path, digest in todo[start : start + batch_size]:
            try:
                pixels.append(load_image(path))
                batch.append((image_id, digest))
            except UnreadableImage as err:
                unreadable[image_id] = str(err)
                log.warning("skipping %s: %s", image_id, err)
        if pixels:
            arrays = embedder.encode(pixels)
            cache.put({image_id: (arr, digest) for (image_id, digest), arr in zip(batch, arrays, strict=True)})
            features.update({image_id: arr for (image_id, _), arr in zip(batch, arrays, strict=True)})
        bar.update(len(todo[start : start + batch_size]))
    bar.close()
    return features, unreadable
