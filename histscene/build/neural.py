"""Build stage ``neural`` (optional): the contemporary TensoRF and its candidate-ray cache.

Reads the ENU SfM model and the contemporary images; writes ``layout.neural_checkpoint``,
``layout.neural_report`` and ``layout.ray_cache``. Rerunning skips a finished checkpoint of the same scene and
preset, resumes an interrupted run from ``layout.neural_partial_checkpoint``, and refuses (a clear error) a
checkpoint of another scene or preset unless ``overwrite``.
"""

from __future__ import annotations

from histscene.config import SceneConfig
from histscene.layout import SceneLayout


def run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict:
    """Train (or resume) and cache rays with the preset ``scene.build.neural.preset``; a JSON-able summary."""
    from histscene.neural import build_neural_scene

    return build_neural_scene(layout, scene.build.neural.preset, overwrite=overwrite)
