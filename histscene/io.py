"""Image files shared by every stage: full decode checks, greyscale and RGB reading, SHA-256 of a file."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")


class ImageError(ValueError):
    """An image file that cannot be used; the message names the file and why."""


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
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


def read_grey(path: Path) -> np.ndarray:
    """Greyscale uint8 array (H, W)."""
    with Image.open(path) as im:
        return np.asarray(im.convert("L"))


def read_rgb(path: Path) -> np.ndarray:
    """RGB uint8 array (H, W, 3)."""
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))
