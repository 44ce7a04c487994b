"""The localiser on a built scene: token grids through the features registry, training on the posed
contemporary frames, the checkpoint under ``layout.localiser_checkpoint(backbone, preset)``, localisation.

Reads the scene only through :mod:`histscene.data` and the neural scene's public interface (the ray cache).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from histscene.data import Scene, SceneImage
from histscene.errors import HistsceneError
from histscene.localise.config import LocaliserConfig, get_preset
from histscene.localise.train import RayScorer, TrainedLocaliser, load_localiser, save_localiser, train_localiser

log = logging.getLogger(__name__)


def token_grids(scene: Scene, images: list[SceneImage], backbone: str = "classical-patch") -> tuple[np.ndarray, dict]:
    """Token grids (M, H, W, C) float32 of ``images`` from patch backbone ``backbone`` (histscene.features
    registry, through the scene's feature cache) and the backbone's description (which one ran)."""
    from histscene.features import encode_cached, load_embedder

    loaded = load_embedder(backbone, kind="patch")
    items = [(im.image_id, im.path, None) for im in images]
    feats, unreadable = encode_cached(loaded.embedder, items, cache_root=scene.layout.feature_cache_dir,
                                      progress=False)  # fmt: skip
    if unreadable:
        first = next(iter(unreadable.items()))
        raise HistsceneError(f"{len(unreadable)} image(s) could not be read, e.g. {first[0]}: {first[1]}")
    grids = np.stack([feats[im.image_id] for im in images]).astype(np.float32)
    if grids.ndim != 4:
        raise HistsceneError(
            f"backbone {backbone!r} gave arrays of shape {grids.shape[1:]}: a (H, W, C) grid is needed"
        )
    return grids, loaded.info()


def _cache_identity(scene: Scene) -> str:
    from histscene.features.base import file_identity

    return file_identity(scene.layout.ray_cache)


def train_scene_localiser(
    scene: Scene,
    preset: str | LocaliserConfig = "cpu",
    *,
    backbone: str = "classical-patch",
    frames: list[SceneImage] | None = None,
    overwrite: bool = False,
) -> tuple[TrainedLocaliser, dict]:
    """Train (or reuse) the scene's localiser on ``frames`` (default: every posed contemporary frame).

    The checkpoint ``scene.layout.localiser_checkpoint(backbone, preset name)`` is reused when it was trained
    with the same config digest, backbone description, ray cache and frames; ``overwrite`` retrains.
    Returns the localiser and a JSON-able summary.
    """
    cfg = get_preset(preset) if isinstance(preset, str) else preset
    frames = [f for f in (frames if frames is not None else scene.contemporary) if f.cam_from_world is not None]
    if len(frames) < 2:
        raise HistsceneError(f"{scene.layout.dir}: {len(frames)} posed contemporary frame(s); the localiser needs 2+")
    cache = scene.ray_cache()  # an error naming `histscene neural` when there is none
    path = scene.layout.localiser_checkpoint(backbone, cfg.name)
    ids = [f.image_id for f in frames]
    t0 = time.perf_counter()
    tokens, info = token_grids(scene, frames, backbone)
    token_s = time.perf_counter() - t0
    key = {"config_digest": cfg.digest(), "backbone": info, "ray_cache": _cache_identity(scene), "frames": ids}
    if path.exists() and not overwrite:
        trained, meta = load_localiser(path, cfg.device)
        if all(meta.get(k) == v for k, v in key.items()):
            return trained, {"status": "skipped", "checkpoint": str(path), **_summary(trained, meta)}
        log.info("%s was trained with other settings, frames or ray cache: retraining", path)
    down = scene.down_vector()
    centres = np.array([f.cam_from_world.centre for f in frames])
    trained = train_localiser(tokens, centres, cache, cfg, down=down, backbone=info)
    save_localiser(path, trained, extra={**key, "token_seconds": token_s})
    _, meta = load_localiser(path, cfg.device)
    return trained, {"status": "trained", "checkpoint": str(path), **_summary(trained, meta)}


def _summary(trained: TrainedLocaliser, meta: dict) -> dict:
    return {
        "preset": trained.cfg.name,
        "backbone": trained.backbone,
        "lambda_m": trained.lambda_m,
        "frames": len(meta.get("frames", [])),
        "train_seconds": trained.train_seconds,
        "token_seconds": meta.get("token_seconds"),
        "loss_first": trained.history[0]["loss"] if trained.history else None,
        "loss_last": trained.history[-1]["loss"] if trained.history else None,
        # mean loss / the uniform scorer's loss over the last tenth of the logged steps (1: nothing learnt)
        "loss_over_uniform_last": _loss_over_uniform(trained.history),
        "down_enu": trained.down.tolist(),
    }


def _loss_over_uniform(history: list[dict]) -> float | None:
    tail = [h for h in history[-max(1, len(history) // 10) :] if h.get("uniform_loss")]
    return float(np.mean([h["loss"] for h in tail]) / np.mean([h["uniform_loss"] for h in tail])) if tail else None


def scorer(scene: Scene, trained: TrainedLocaliser) -> RayScorer:
    """A :class:`RayScorer` over the scene's ray cache (ray keys computed once)."""
    return RayScorer(trained, scene.ray_cache())
