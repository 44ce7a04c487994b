"""Build stage ``validate``: pose diagnostics, overlays, pre-screen proposals and the review page.

The work is histscene.review.validation.validate_poses; per-image results are reused unless ``overwrite``.
"""

from __future__ import annotations

from histscene.config import SceneConfig
from histscene.layout import SceneLayout


def run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict:
    """Validate every registered historic pose of ``scene``; returns a JSON-able summary."""
    from histscene.review.validation import ValidateConfig, validate_poses

    # SceneConfig has no [build.validate] table yet; a scene may add one later with ValidateConfig's fields
    config = getattr(scene.build, "validate", None) or ValidateConfig()
    return validate_poses(layout, config=config, overwrite=overwrite)
