"""Baseline *no_adaptation* (the paper's "IFFNeRF" row): historic tokens straight into the ray-query localiser.

The localiser (histscene.localise, preset ``preset``) is trained on the scene's posed contemporary frames
with patch backbone ``backbone`` (histscene.features registry; the default here is the offline
``classical-patch``, since DINOv2's weights do not load offline) and queried with the historic photo's own
token grid: no adaptation between the historic and contemporary looks. It reads the scene only through
histscene.data and the neural scene's ray cache; a scene without one is an error naming ``histscene neural``.
The rotation assumes no roll (histscene.localise.pose).
"""

from __future__ import annotations

from baselines.pixel import localise_queries
from baselines.registry import DEFAULT_BACKBONE, BaselineOutput
from histscene.data import Scene
from histscene.layout import SceneLayout


def predict(
    *, layout: SceneLayout, split: str = "test", preset: str = "cpu", backbone: str = DEFAULT_BACKBONE
) -> BaselineOutput:
    scene = Scene.open(layout.name, layout.dir.parent, split=split)
    poses, reasons, extras, meta = localise_queries(scene, preset, backbone)
    metadata = {
        "method": "IFFNeRF-style ray-query localiser, no adaptation",
        **meta,  # backbone (which patch backbone ran: embedder_used, fallback), the localiser and its ray cache
        "runtime_s": "per query: token grid (feature cache when present) + ray scoring + pose, seconds",
        "caveat": "rotation assumes no roll and the scene centred in view (histscene.localise.pose)",
    }
    return BaselineOutput(poses=poses, reasons=reasons, extras=extras, metadata=metadata)
