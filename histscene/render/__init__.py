"""Renders of a scene at a pose, for pose validation.

``RENDERERS`` maps a renderer name to a factory ``(layout) -> renderer``. Every renderer exposes::

    name: str
    def render(pose: Pose, K: np.ndarray, width: int, height: int) -> dict

``pose`` is cam_from_world (OpenCV axes, scene ENU frame), ``K`` the (3, 3) pinhole intrinsics of the requested
image, and the result holds ``rgb`` (H, W, 3) float in [0, 1], ``depth`` (H, W) float metres along the optical
axis (``inf`` where empty) and ``opacity`` (H, W) float in [0, 1].

``select_renderer`` picks the neural renderer when the scene has a trained TensoRF, else the sparse one.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from histscene.errors import HistsceneError
from histscene.layout import SceneLayout

log = logging.getLogger(__name__)


def _sparse(layout: SceneLayout):
    from histscene.render.sparse import SparseRenderer

    return SparseRenderer.from_model(layout.enu_model_dir)


def _neural(layout: SceneLayout):
    from histscene.render.neural import NeuralRenderer

    return NeuralRenderer.from_layout(layout)


RENDERERS: dict[str, Callable[[SceneLayout], Any]] = {
    "sparse": _sparse,  # z-buffered splats of the SfM points (always available)
    "neural": _neural,  # the scene's trained TensoRF (histscene.neural.load_renderer)
}


def select_renderer(layout: SceneLayout, prefer: str = "auto"):
    """The renderer for a scene: ``prefer`` is ``auto`` (neural if trained, else sparse) or a RENDERERS key.

    With ``auto``, a neural renderer that cannot be loaded falls back to sparse with a logged message.
    """
    if prefer != "auto":
        if prefer not in RENDERERS:
            raise HistsceneError(f"unknown renderer {prefer!r}; known: auto, {', '.join(RENDERERS)}")
        return RENDERERS[prefer](layout)
    if layout.neural_checkpoint.exists():
        try:
            return RENDERERS["neural"](layout)
        except Exception as err:  # a missing or broken neural module must not stop validation
            log.warning("neural renderer unavailable (%s); falling back to the sparse renderer", err)
    return RENDERERS["sparse"](layout)
