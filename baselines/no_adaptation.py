"""Baseline *no_adaptation* (the paper's "IFFNeRF" row): historic tokens straight into the ray-query localiser.

The localiser (histscene.localise, preset ``preset``) is trained on the scene's posed contemporary frames
with patch backbone ``backbone`` (histscene.features registry; the default here is the offline
``classical-patch``, since DINOv2's weights do not load offline) and queried with the historic photo's own
token grid: no adaptation between the historic and contemporary looks. It reads the scene only through
histscene.data and the neural scene's ray cache; a scene without one is an error naming ``histscene neural``.
The rotation assumes no roll (histscene.localise.pose).
"""

from __future__ import annotations

import time

from baselines.registry import BaselineOutput
from histscene.data import Scene
from histscene.layout import SceneLayout
from histscene.localise import scorer, token_grids, train_scene_localiser


def predict(
    *, layout: SceneLayout, split: str = "test", preset: str = "cpu", backbone: str = "classical-patch"
) -> BaselineOutput:
    scene = Scene.open(layout.name, layout.dir.parent, split=split)
    trained, summary = train_scene_localiser(scene, preset, backbone=backbone)
    sc = scorer(scene, trained)
    poses, reasons, extras = {}, {}, {}
    for q in scene.test:
        t0 = time.perf_counter()
        tokens, _ = token_grids(scene, [q], backbone)  # from the feature cache when already encoded
        res = sc.localise(tokens[0])
        runtime = time.perf_counter() - t0
        poses[q.query_id] = res.pose
        extras[q.query_id] = {"runtime_s": runtime}
        if res.pose is None:
            reasons[q.query_id] = res.reason
    metadata = {
        "method": "IFFNeRF-style ray-query localiser, no adaptation",
        "backbone": summary["backbone"],  # which patch backbone ran (embedder_used, fallback)
        "localiser_preset": trained.cfg.name,
        "localiser_checkpoint": summary["checkpoint"],
        "localiser_status": summary["status"],
        "lambda_m": trained.lambda_m,
        "train_frames": summary["frames"],
        "ray_cache_rays": len(sc.origins),
        "runtime_s": "per query: token grid (feature cache when present) + ray scoring + pose, seconds",
        "caveat": "rotation assumes no roll and the scene centred in view (histscene.localise.pose)",
    }
    return BaselineOutput(poses=poses, reasons=reasons, extras=extras, metadata=metadata)
