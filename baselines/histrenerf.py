"""Baselines *histrenerf* (the paper's own method: "HistReNeRF" in Table 2, "Emb. CycleGAN" in Table 4) and
*histrenerf+inerf* ("HistReNeRF + iNeRF"), paper Sec. 3.3.

The historic query's token grid is adapted to the contemporary look by the scene's embedding-space CycleGAN
(histscene.adapt: G_h->m, preset ``cyclegan_preset``) and then goes into the same frozen ray-query localiser as
*no_adaptation* (histscene.localise, preset ``preset``, the same checkpoint). The CycleGAN is trained per scene
on the token grids of the historic-train photos (historic photos outside the test split) against those of the
selected contemporary targets, both from the localiser's backbone ``backbone``; it never sees a test image or
a pose. Its checkpoint ``<scene>/adapt/token-cyclegan-<backbone>-<preset>.pt`` is reused when scene, backbone,
grid, config and images match (histscene.adapt.scene). Backbone, neural scene and localiser stay frozen: the
adaptation changes the query tokens only. ``runtime_s`` per query: token grid + adaptation + ray scoring + pose
(+ iNeRF); the one-off training times are in the metadata.

*+inerf*: the pose refined by iNeRF against the TensoRF render, as the other *+inerf* rows (baselines.pixel).

Both need the neural scene (`histscene neural <scene>`) and at least the preset's ``min_historic`` historic
training images and ``min_targets`` targets; otherwise they stop before training anything, saying so.
"""

from __future__ import annotations

import dataclasses

from baselines.pixel import localise_queries, refine_all, require_neural_scene
from baselines.registry import DEFAULT_BACKBONE, BaselineOutput
from histscene.data import Scene
from histscene.errors import HistsceneError
from histscene.layout import SceneLayout


def predict_histrenerf(
    *,
    layout: SceneLayout,
    split: str = "test",
    preset: str = "cpu",
    cyclegan_preset: str = "cpu",
    cyclegan_overrides: dict | None = None,
    backbone: str = DEFAULT_BACKBONE,
    overwrite: bool = False,
    inerf: bool = False,
    inerf_preset: str = "cpu",
    inerf_steps: int | None = None,
) -> BaselineOutput:
    """Adapt each query's tokens with the scene's token CycleGAN, then the no-adaptation localiser (module
    docstring). ``cyclegan_overrides``: fields of TokenCycleGanConfig replaced (the checkpoint is then named
    ``<preset>-custom-<digest>``); ``overwrite``: retrain the CycleGAN."""
    from histscene.adapt import (
        adapt_tokens,
        config_digest,
        get_preset,
        require_adaptation_images,
        scene_token_cyclegan,
    )
    from histscene.features.cache import json_roundtrip

    require_neural_scene(layout)
    scene = Scene.open(layout.name, layout.dir.parent, split=split)
    cfg = get_preset(cyclegan_preset)
    if cyclegan_overrides:  # e.g. {"min_historic": 5} on a scene smaller than the preset expects
        cfg = dataclasses.replace(cfg, **cyclegan_overrides)
        cfg = dataclasses.replace(cfg, name=f"{cyclegan_preset}-custom-{config_digest(cfg)}")
    require_adaptation_images(scene, cfg)  # before the localiser trains
    model, csum = scene_token_cyclegan(scene, cfg, backbone=backbone, overwrite=overwrite)

    def adapt(tokens):
        return adapt_tokens(model, tokens, backbone=model.backbone)

    poses, reasons, extras, meta = localise_queries(scene, preset, backbone, adapt=adapt)
    ran = meta["backbone"]  # what made the localiser's training tokens
    if ran["embedder_used"] != model.backbone or json_roundtrip(ran["description"]) != model.backbone_description:
        raise HistsceneError(
            f"the localiser's tokens come from {ran['embedder_used']!r}, the token CycleGAN's from {model.backbone!r} "
            "(or another configuration of it): one backbone must make both"
        )
    metadata = {
        "method": "HistReNeRF: embedding-space CycleGAN (G_h->m on the query tokens) + IFFNeRF-style ray-query "
        "localiser" + (" + iNeRF" if inerf else ""),
        "token_cyclegan": {
            "preset": cfg.name,
            "checkpoint": csum["checkpoint"],
            "status": csum["status"],
            "backbone": model.backbone,
            "grid_shape_hwc": csum["grid_shape"],
            "historic_train_images": csum["historic_train_images"],
            "target_images": csum["target_images"],
            "steps": csum["steps"],
            "train_seconds": csum["train_seconds"],
            "losses_last": csum["losses_last"],
        },
        "frozen": "backbone, neural scene (TensoRF and ray cache) and localiser: the localiser checkpoint is the "
        "no_adaptation one, trained on contemporary frames only; the token CycleGAN trains on token grids alone "
        "and changes the query tokens only",
        **meta,
        "runtime_s": "per query: token grid (feature cache when present) + G_h->m + ray scoring + pose, seconds"
        + (" + iNeRF" if inerf else ""),
        "caveat": "rotation assumes no roll and the scene centred in view (histscene.localise.pose)",
    }
    out = BaselineOutput(poses=poses, reasons=reasons, extras=extras, metadata=metadata)
    return refine_all(scene, out, inerf_preset=inerf_preset, inerf_steps=inerf_steps) if inerf else out


def histrenerf(**options) -> BaselineOutput:
    """HistReNeRF row: the query tokens adapted by the token CycleGAN, then the no_adaptation localiser."""
    return predict_histrenerf(inerf=False, **options)


def histrenerf_inerf(**options) -> BaselineOutput:
    """HistReNeRF + iNeRF row: the histrenerf pose refined by iNeRF (grey photometric loss against the TensoRF
    render)."""
    return predict_histrenerf(inerf=True, **options)


histrenerf.summary = histrenerf.__doc__
histrenerf_inerf.summary = " ".join(histrenerf_inerf.__doc__.split())
