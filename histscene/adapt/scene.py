"""The token CycleGAN on a built scene: historic-train vs selected-target token grids of one patch backbone
(through the scene's feature cache), checkpoint ``layout.token_cyclegan_checkpoint(backbone, preset)`` =
``<scene>/adapt/token-cyclegan-<backbone>-<preset>.pt``.

Reads the scene only through :mod:`histscene.data`: domain h is ``scene.historic_train`` (historic photos outside
the test split), domain m is ``scene.targets`` (the selected contemporary targets). No test image and no pose is
read. The checkpoint is reused when it was trained for the same scene, backbone (the one that ran, with its
description), grid shape, config and images; a finished one is returned as is, an interrupted one resumed, one made
with another backbone, grid, config or images (ids, or the token grids' SHA-256) retrained (the summary says why).
One made for another scene (a copied scene folder) is an error, never overwritten.
"""

from __future__ import annotations

import hashlib
import logging
import time

import numpy as np

from histscene.adapt.token_cyclegan import (
    TokenCycleGan,
    TokenCycleGanConfig,
    get_preset,
    load_checkpoint,
    train_token_cyclegan,
    trained_fields,
)
from histscene.errors import HistsceneError

log = logging.getLogger(__name__)


def require_adaptation_images(scene, cfg: TokenCycleGanConfig) -> None:
    """HistsceneError naming how many historic-train images and targets ``cfg`` needs when ``scene`` has fewer."""
    for what, have, need, field in (
        ("historic training images (historic photos outside the test split)", scene.historic_train,
         cfg.min_historic, "min_historic"),
        ("selected contemporary targets", scene.targets, cfg.min_targets, "min_targets"),
    ):  # fmt: skip
        if len(have) < need:
            raise HistsceneError(
                f"the token CycleGAN (preset {cfg.name!r}) needs at least {need} {what}; scene {scene.name!r} has "
                f"{len(have)}: add images, or use a preset (or a {field} override) that needs no more than {len(have)}"
            )


def _stale(model: TokenCycleGan, cfg: TokenCycleGanConfig, backbone: str, description: dict, shape, ids) -> str:
    """Why a saved model does not fit this run ('' when it does)."""
    if model.backbone != backbone:
        return f"trained on {model.backbone!r} tokens, this run's backbone is {backbone!r}"
    if model.backbone_description != description:
        return f"trained on tokens of another {backbone!r} configuration (weights or preprocessing)"
    if tuple(model.grid_shape) != tuple(shape):
        return f"trained on {tuple(model.grid_shape)} token grids, these are {tuple(shape)} (H, W, C)"
    if trained_fields(model.config) != trained_fields(cfg):
        return f"trained with other settings than preset {cfg.name!r}"
    if any(model.image_ids.get(k) != ids[k] for k in ("historic", "targets")):
        return "trained on other historic-train or target images"
    # the same ids with other pixels (a re-rendered or replaced photo); checkpoints older than this digest have
    # none and are judged by their ids alone
    if model.image_ids.get("tokens_sha256", ids["tokens_sha256"]) != ids["tokens_sha256"]:
        return "trained on other versions of these images (their token grids differ)"
    return ""


def _tokens_digest(*grids) -> str:
    """SHA-256 (16 hex digits) of token grid arrays: what the model was trained on, pixel for pixel."""
    h = hashlib.sha256()
    for g in grids:
        h.update(np.ascontiguousarray(g, np.float32).tobytes())
    return h.hexdigest()[:16]


def scene_token_cyclegan(
    scene,
    preset: str | TokenCycleGanConfig = "cpu",
    *,
    backbone: str = "classical-patch",
    overwrite: bool = False,
) -> tuple[TokenCycleGan, dict]:
    """Train (or reuse) the token CycleGAN of a :class:`histscene.data.Scene` on backbone ``backbone``'s grids.

    ``backbone``: a patch key of the histscene.features registry (the localiser's backbone); the model records
    the backbone that ran (a fallback included). ``overwrite`` retrains. HistsceneError before anything is
    encoded when the scene has fewer images than the preset's ``min_historic`` / ``min_targets``;
    AdaptCheckpointMismatch when the checkpoint was made for another scene. Returns the model and a JSON-able
    summary (status: trained / skipped / resumed / retrained: why).
    """
    from histscene.features.cache import json_roundtrip
    from histscene.localise import token_grids

    cfg = get_preset(preset) if isinstance(preset, str) else preset
    require_adaptation_images(scene, cfg)
    test_ids = {q.image_id for q in scene.test}
    if leaked := sorted(test_ids & {im.image_id for im in scene.historic_train}):
        raise HistsceneError(f"{scene.layout.dir}: test queries among the historic training images: {leaked[:3]}")
    ids = {"historic": [im.image_id for im in scene.historic_train], "targets": [im.image_id for im in scene.targets]}
    t0 = time.perf_counter()
    historic, info = token_grids(scene, scene.historic_train, backbone)
    targets, _ = token_grids(scene, scene.targets, backbone)
    token_s = time.perf_counter() - t0
    ids["tokens_sha256"] = _tokens_digest(historic, targets)
    used, description = info["embedder_used"], json_roundtrip(info["description"])
    path = scene.layout.token_cyclegan_checkpoint(backbone, cfg.name)
    status = "trained"
    if path.exists() and not overwrite:
        model, _ = load_checkpoint(path, scene=scene.name)
        why = _stale(model, cfg, used, description, historic.shape[1:], ids)
        if not why and model.step >= cfg.steps:
            return model, _summary(model, "skipped", path, info, token_s)
        if why:
            log.info("%s: %s: retraining", path, why)
            path.unlink()
        status = f"retrained: {why}" if why else f"resumed at step {model.step}"
    elif path.exists():
        path.unlink()
    path.parent.mkdir(parents=True, exist_ok=True)
    model = train_token_cyclegan(historic, targets, scene=scene.name, backbone=used, config=cfg, checkpoint=path,
                                 backbone_description=description, image_ids=ids)  # fmt: skip
    return model, _summary(model, status, path, info, token_s)


def _summary(model: TokenCycleGan, status: str, path, info: dict, token_s: float) -> dict:
    return {
        "status": status,
        "checkpoint": str(path),
        "preset": model.config.name,
        "backbone": info,  # the backbone that made the tokens (registry key asked for, the one that ran, fallback)
        "grid_shape": list(model.grid_shape),  # (H, W, C) of one token grid
        "historic_train_images": len(model.image_ids.get("historic", [])),
        "target_images": len(model.image_ids.get("targets", [])),
        "steps": model.step,
        "train_seconds": round(model.train_seconds, 2),
        "token_seconds": round(token_s, 2),  # encoding (or reading from the feature cache) both domains
        # the first and last logged losses (standardised token units; histscene.adapt.token_cyclegan)
        "losses_first": model.history[0] if model.history else None,
        "losses_last": model.history[-1] if model.history else None,
    }
