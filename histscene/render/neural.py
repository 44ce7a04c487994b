"""The neural renderer: a thin adapter over ``histscene.neural.load_renderer(layout)`` (imported lazily)."""

from __future__ import annotations

import numpy as np

from histscene.geometry import Pose
from histscene.layout import SceneLayout


class NeuralRenderer:
    """Renders the scene's trained TensoRF at a pose (same interface as the sparse renderer)."""

    name = "neural"

    def __init__(self, backend):
        self._backend = backend

    @classmethod
    def from_layout(cls, layout: SceneLayout) -> NeuralRenderer:
        if not layout.neural_checkpoint.exists():
            raise FileNotFoundError(f"{layout.neural_checkpoint}: no trained TensoRF for scene {layout.name!r}")
        from histscene.neural import load_renderer  # heavy (torch); only when a checkpoint exists

        return cls(load_renderer(layout))

    def render(self, pose: Pose, K: np.ndarray, width: int, height: int) -> dict:
        """rgb (H, W, 3) float [0, 1], depth (H, W), opacity (H, W) at cam_from_world ``pose``."""
        out = self._backend.render(pose, np.asarray(K, float), int(width), int(height))
        rgb = np.clip(np.asarray(out["rgb"], dtype=np.float32), 0.0, 1.0)
        if rgb.shape != (height, width, 3):
            raise ValueError(f"neural renderer returned rgb of shape {rgb.shape}, expected {(height, width, 3)}")
        opacity = out.get("opacity")
        opacity = np.ones((height, width), np.float32) if opacity is None else np.asarray(opacity, np.float32)
        depth = out.get("depth")
        depth = np.full((height, width), np.inf, np.float32) if depth is None else np.asarray(depth, np.float32)
        return {"rgb": rgb, "depth": depth, "opacity": opacity}
