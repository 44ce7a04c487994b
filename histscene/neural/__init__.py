"""The contemporary neural scene: TensoRF (VM) training, rendering at any pose, the candidate-ray cache.

Public entry points: :func:`load_renderer` (render RGB / depth / opacity at a cam_from_world pose),
:func:`load_ray_cache` (the candidate rays of paper Sec. 3.1), :func:`build_neural_scene` (train + cache).
Torch is imported only when these are used.
"""

from __future__ import annotations


def load_renderer(layout, device: str | None = None):
    """A renderer of ``layout.neural_checkpoint``: ``.render(pose, K, width, height) -> dict(rgb, depth, opacity)``."""
    from histscene.neural.render import load_renderer as _load

    return _load(layout, device)


def load_ray_cache(layout):
    """The scene's candidate-ray cache (:class:`histscene.neural.rays.RayCache`) from ``layout.ray_cache``."""
    from histscene.neural.rays import load_ray_cache as _load

    return _load(layout)


def build_neural_scene(layout, preset: str = "cpu", *, overwrite: bool = False, progress: bool = True):
    """Train (or resume) the TensoRF and write the ray cache; returns a JSON-able summary."""
    from histscene.neural.render import build_neural_scene as _build

    return _build(layout, preset, overwrite=overwrite, progress=progress)
