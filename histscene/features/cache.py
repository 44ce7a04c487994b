"""On-disk embedding cache: each image is encoded once per (embedder, weights, preprocessing).

Layout under ``layout.feature_cache_dir``::

    <embedder name>-<digest of embedder.describe()>/
        meta.json        the description the digest was made from
        index.json       {image_id: {"digest": content digest of the image file, "file": "<image_id>.npy"}}
        <image_id>.npy   float32: (D,) for a global embedder, (16, 16, D) for a patch encoder

Every file is written atomically; an array missing from the index (an interrupted run) is simply recomputed.
An entry is valid only while the image's content digest (the manifest's sha256) is unchanged. ``meta.json`` is
the header: its ``embedder`` names the backbone that made every array, and a folder whose header names another
backbone (or another description) is refused with CacheMismatch, never read. ``read_token_cache`` is how a
consumer (the localiser, the CycleGAN) reads a patch cache back.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from histscene.errors import HistsceneError
from histscene.features.base import Embedder, UnreadableImage, describe_digest, load_image
from histscene.io import sha256_file
from histscene.layout import atomic_path, read_json, write_json

log = logging.getLogger(__name__)


class CacheMismatch(HistsceneError):
    """A cache folder made by another embedder / backbone (or another description) than the one asked for."""


def read_cache_header(folder: str | Path) -> dict:
    """The ``meta.json`` header of a cache folder (the embedder's description); FileNotFoundError when absent."""
    path = Path(folder) / "meta.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no cache header; {folder} is not a feature cache folder")
    meta = read_json(path)
    if not isinstance(meta, dict) or not isinstance(meta.get("embedder"), str):
        raise HistsceneError(f"{path}: field 'embedder' (the backbone that made the cache) is missing")
    return meta


def check_cache_header(folder: str | Path, *, embedder: str, description: dict | None = None) -> dict:
    """The header of ``folder``, checked to name ``embedder`` (and to equal ``description`` when given)."""
    meta = read_cache_header(folder)
    if meta["embedder"] != embedder:
        raise CacheMismatch(
            f"{Path(folder) / 'meta.json'}: this token cache was made by backbone {meta['embedder']!r}, not "
            f"{embedder!r}; encode with {embedder!r} (histscene embed SCENE --embedder {embedder}) or use that "
            "backbone's cache"
        )
    if description is not None and meta != description:
        diff = sorted(k for k in set(meta) | set(description) if meta.get(k) != description.get(k))
        where = Path(folder) / "meta.json"
        raise CacheMismatch(f"{where}: made by another {embedder} configuration (differs in {diff})")
    return meta


class FeatureCache:
    """The cache folder of one embedder under ``root`` (``layout.feature_cache_dir``)."""

    def __init__(self, root: str | Path, embedder: Embedder) -> None:
        self.description = embedder.describe()
        self.dir = Path(root) / f"{embedder.name}-{describe_digest(self.description)}"
        if (self.dir / "meta.json").exists():  # a folder is only ever reused by the embedder that made it
            check_cache_header(self.dir, embedder=embedder.name, description=json_roundtrip(self.description))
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


def json_roundtrip(data: dict) -> dict:
    """``data`` as read back from JSON (tuples become lists), to compare with a stored header."""
    import json

    return json.loads(json.dumps(data, default=str))


@dataclass(frozen=True, kw_only=True)
class TokenGrids:
    """Token grids of some images read from one backbone's cache."""

    backbone: str  # registry key of the backbone that made them (the cache header's ``embedder``)
    image_ids: list[str]  # row order of ``tokens``
    tokens: np.ndarray  # (N, H, W, C) float32
    description: dict  # the cache header (model, weights with SHA-256, preprocessing)

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        """(H, W, C) of one image's grid."""
        return tuple(int(v) for v in self.tokens.shape[1:])


def read_token_cache(folder: str | Path, *, backbone: str, image_ids: list[str] | None = None) -> TokenGrids:
    """Read the token grids of ``image_ids`` (default: all, sorted) from a patch cache folder made by ``backbone``.

    CacheMismatch when the folder's header names another backbone; ValueError naming the file for a missing
    image, a damaged array or one whose shape differs from the others'.
    """
    folder = Path(folder)
    meta = check_cache_header(folder, embedder=backbone)
    index = read_json(folder / "index.json") if (folder / "index.json").exists() else {}
    ids = sorted(index) if image_ids is None else list(image_ids)
    arrays, shape = [], None
    for image_id in ids:
        if image_id not in index:
            raise HistsceneError(
                f"{folder / 'index.json'}: no tokens for image {image_id!r}; run histscene embed first"
            )
        path = folder / index[image_id]["file"]
        try:
            arr = np.load(path)
        except (OSError, ValueError) as err:
            raise HistsceneError(f"{path}: unreadable token array ({err})") from err
        if arr.ndim != 3 or (shape is not None and arr.shape != shape):
            raise HistsceneError(f"{path}: token grid of shape {arr.shape}, expected {shape or '(H, W, C)'}")
        shape = arr.shape
        arrays.append(arr.astype(np.float32))
    tokens = np.stack(arrays) if arrays else np.zeros((0, 0, 0, 0), np.float32)
    return TokenGrids(backbone=backbone, image_ids=ids, tokens=tokens, description=meta)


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
