"""Files shared by every stage: image decode checks, greyscale and RGB reading, SHA-256 of a file, SfM models."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image, UnidentifiedImageError

from histscene.errors import HistsceneError

if TYPE_CHECKING:
    import pycolmap

    from histscene.layout import SceneLayout

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")


class ImageError(HistsceneError):
    """An image file that cannot be used; the message names the file and why."""


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """SHA-256 (hex) of a file's bytes, read in ``chunk``-byte blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def check_image(path: Path) -> tuple[int, int]:
    """Decode the whole file (catches truncated JPEGs); return (width, height) in pixels."""
    path = Path(path)
    try:
        if path.stat().st_size == 0:
            raise ImageError(f"{path}: empty file")
        with Image.open(path) as im:
            im.load()  # full decode: a truncated file raises here
            w, h = im.size
    except (UnidentifiedImageError, OSError, SyntaxError) as err:
        raise ImageError(f"{path}: unreadable or truncated image ({err})") from err
    if w < 16 or h < 16:
        raise ImageError(f"{path}: image too small ({w}×{h} px)")
    return w, h


def _decode(path: Path, mode: str) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image file is missing")
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert(mode))  # decodes the whole file: a truncated one raises here
    except (UnidentifiedImageError, OSError, SyntaxError) as err:
        raise ImageError(f"{path}: unreadable or truncated image ({err})") from err


def read_grey(path: Path) -> np.ndarray:
    """Greyscale uint8 array (H, W); FileNotFoundError or ImageError naming the file."""
    return _decode(path, "L")


def read_rgb(path: Path) -> np.ndarray:
    """RGB uint8 array (H, W, 3); FileNotFoundError or ImageError naming the file."""
    return _decode(path, "RGB")


def read_model(path: Path) -> pycolmap.Reconstruction:
    """The COLMAP model (binary or text) in folder ``path``; FileNotFoundError naming the folder if it has none."""
    import pycolmap

    path = Path(path)
    if not ((path / "images.bin").exists() or (path / "images.txt").exists()):
        raise FileNotFoundError(f"{path} has no COLMAP model")
    return pycolmap.Reconstruction(str(path))


def load_model(layout: SceneLayout, frame: str = "enu") -> pycolmap.Reconstruction:
    """The scene's SfM model, in the ENU frame (after align) or the model's own frame (``frame="model"``)."""
    path = layout.enu_model_dir if frame == "enu" else layout.model_dir
    try:
        return read_model(path)
    except FileNotFoundError:
        stage = "align" if frame == "enu" else "reconstruct"
        raise FileNotFoundError(f"{path} has no COLMAP model: run the {stage} stage first") from None
