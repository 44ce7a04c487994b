"""Build stage ``validate``: pose diagnostics, overlays, pre-screen proposals and the review page.

The work is histscene.review.validation.validate_poses; per-image results are reused unless ``overwrite``.
"""

from __future__ import annotations

from histscene.config import SceneConfig
from histscene.layout import SceneLayout


def run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict:
    """Validate every registered historic pose of ``scene``; returns a JSON-able summary."""
    from histscene.review.validation import validate_poses

    return validate_poses(layout, config=scene.build.validate, overwrite=overwrite)
