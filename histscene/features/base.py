"""What every embedder shares: the protocol, its errors, image loading and the crop geometry.

Two kinds of embedder exist:

- ``global``: one L2-normalised vector per image, ``encode(images) -> (B, D) float32``; used to select the
  contemporary adaptation targets (paper Sec. 3.2).
- ``patch``: a grid of L2-comparable tokens per image, ``encode(images) -> (B, 16, 16, D) float32``, on the
  DINOv2 crop geometry (short side -> 256 px, centre crop 224 px, 14 px patches); used by the localiser.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Protocol

import numpy as np

from histscene.errors import HistsceneError

EMBEDDER_KINDS = ("global", "patch")
OFFLINE_ENV = "HISTSCENE_OFFLINE"  # "1": never try the network for weights, use only local caches


def env_flag(name: str) -> bool:
    """True when the environment variable ``name`` is set to 1 / true / yes / on."""
    import os

    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


_REACHABLE: dict[str, bool] = {}


def host_reachable(host: str, *, port: int = 443, timeout: float = 3.0) -> bool:
    """Whether a TCP connection to ``host`` opens within ``timeout`` s (remembered per process).

    Checked before a weights download so that an offline machine falls back at once instead of waiting
    through the hub client's retries (about 30 s per file).
    """
    import socket

    if host not in _REACHABLE:
        try:
            socket.create_connection((host, port), timeout=timeout).close()
            _REACHABLE[host] = True
        except OSError:
            _REACHABLE[host] = False
    return _REACHABLE[host]


class WeightsUnavailable(HistsceneError, RuntimeError):
    """The weights of a learned embedder cannot be found (offline, not cached, no checkpoint given).

    This is the only error that lets an embedder fall back to its classical substitute.
    """


class CheckpointMismatch(HistsceneError):
    """A checkpoint file whose tensors do not fit the requested architecture; the message names both."""


class UnreadableImage(HistsceneError):
    """An image file that cannot be decoded."""


class Embedder(Protocol):
    """An image encoder. ``describe()`` is everything that changes its output (the cache key)."""

    name: str  # key in histscene.features.EMBEDDERS
    kind: str  # "global" or "patch"
    dim: int  # D, the width of a vector / token

    def describe(self) -> dict:
        """JSON-able: model id, weights identity and preprocessing; equal dicts mean equal outputs."""
        ...

    def encode(self, images: list[np.ndarray]) -> np.ndarray:
        """Encode RGB uint8 images (each (H, W, 3)); global: (B, D), patch: (B, 16, 16, D), float32."""
        ...


def load_image(path: str | Path) -> np.ndarray:
    """An image file as RGB uint8, shape (H, W, 3); grey files are replicated into three channels.

    Raises UnreadableImage (naming the file) when it is missing or cannot be decoded.
    """
    from histscene.io import ImageError, read_rgb

    try:
        return read_rgb(Path(path))
    except FileNotFoundError:
        raise UnreadableImage(f"{path}: no such file") from None
    except ImageError as err:
        raise UnreadableImage(f"{path}: cannot be decoded as an image ({err})") from err


def to_grey(image: np.ndarray) -> np.ndarray:
    """RGB uint8 (H, W, 3) -> grey float32 (H, W) in [0, 1] (ITU-R BT.601 luma)."""
    rgb = image.astype(np.float32) / 255.0
    return rgb @ np.array([0.299, 0.587, 0.114], dtype=np.float32)


def resize_short_center_crop(image: np.ndarray, *, short: int = 256, crop: int = 224) -> np.ndarray:
    """The DINOv2 evaluation geometry: bicubic resize so the short side is ``short`` px, centre ``crop``.

    image: (H, W, 3) uint8 -> (crop, crop, 3) uint8. Patch (i, j) of a 14 px grid covers rows
    14 i .. 14 i + 13 and columns 14 j .. 14 j + 13 of the crop.
    """
    from PIL import Image

    h, w = image.shape[:2]
    scale = short / min(h, w)
    new_w, new_h = max(crop, round(w * scale)), max(crop, round(h * scale))
    resized = np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.Resampling.BICUBIC))
    top, left = (new_h - crop) // 2, (new_w - crop) // 2
    return np.ascontiguousarray(resized[top : top + crop, left : left + crop])


def l2_normalise(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """x / ||x|| along ``axis`` (zero vectors stay zero), float32."""
    x = np.asarray(x, dtype=np.float32)
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return x / np.maximum(n, 1e-12)


def file_identity(path: str | Path) -> str:
    """A cheap identity of a (possibly large) checkpoint file: name, size and a hash of its ends."""
    path = Path(path)
    size = path.stat().st_size
    h = hashlib.sha256()
    with path.open("rb") as f:
        h.update(f.read(1 << 20))
        if size > 2 << 20:
            f.seek(-(1 << 20), 2)
            h.update(f.read(1 << 20))
    return f"{path.name}:{size}:{h.hexdigest()[:16]}"


def describe_digest(description: dict) -> str:
    """Short stable hash of an embedder description (part of the cache key)."""
    return hashlib.sha256(json.dumps(description, sort_keys=True, default=str).encode()).hexdigest()[:12]


def load_state_dict_file(path: Path) -> dict:
    """Tensors of a checkpoint file (.safetensors or a torch pickle; ``state_dict``/``model`` unwrapped)."""
    import torch

    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise CheckpointMismatch(f"{path}: not a readable PyTorch checkpoint ({err})") from err
    for key in ("state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict):
        raise CheckpointMismatch(f"{path}: expected a state dict of tensors, found {type(obj).__name__}")
    return obj
