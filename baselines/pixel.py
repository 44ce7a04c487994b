"""Baselines *cyclegan*, *cut*, *unit*, *munit* (the paper's "Img. ..." rows) and the *+inerf* variants of
every ray-query row (paper Sec. 4.2, Tables 2 and 4).

Pixel rows: the historic query is translated to the contemporary look by the scene's translation model
(histscene.adapt.pixel, trained on the scene's historic-train photos against its selected targets, preset
``translator_preset``), then goes through the same patch backbone and the same ray-query localiser as
*no_adaptation* (histscene.localise, preset ``preset``). The translated images are saved under
``<scene>/adapt/translated/<model>-<preset>/<image id>.png``. ``runtime_s`` per query: translation + token grid
+ ray scoring + pose (+ iNeRF); the one-off training times are in the metadata.

*+inerf*: the row's pose refined by histscene.localise.inerf against the TensoRF render, compared in grey. A
test query's intrinsics are hidden, so the refinement assumes a pinhole camera with the principal point at the
image centre and the contemporary frames' median horizontal field of view (recorded in the metadata). A
start pose outside the scene box is not refined (the row's pose is kept, the reason recorded). Per query the
metadata records whether the loss fell and how far the pose moved (m, deg).

*resample* (the control of the pixel rows, not in the paper): the query is only resampled to the scale the
translators work at (the shorter side of the ``translator_preset`` CycleGAN's images, 128 px at ``cpu``, by
area averaging, as a translator's input is) and goes through the same backbone and localiser; no model is trained.
A pixel row's difference from *no_adaptation* is the translation's and the resampling's together; its difference
from *resample* is the translation's alone.

All of them need the neural scene (`histscene neural <scene>`); without one they stop before training anything.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from baselines.registry import DEFAULT_BACKBONE, BaselineOutput
from histscene.data import Scene
from histscene.errors import HistsceneError
from histscene.layout import SceneLayout


def require_neural_scene(layout: SceneLayout) -> None:
    """FileNotFoundError naming `histscene neural` when the scene has no trained TensoRF or ray cache."""
    for path in (layout.neural_checkpoint, layout.ray_cache):
        if not path.is_file():
            raise FileNotFoundError(
                f"{path} is missing: this baseline needs the neural scene (run `histscene neural {layout.name}`)"
            )


def assumed_intrinsics(scene: Scene, width: int, height: int) -> tuple[np.ndarray, float]:
    """Pinhole K (3, 3 px) for an image of ``width`` x ``height`` px: principal point at the centre, the
    contemporary frames' median horizontal field of view; and that field of view in degrees."""
    fovs = []
    for f in scene.contemporary:
        if f.intrinsics is not None:
            k = f.intrinsics.K
            fovs.append(2 * np.arctan(f.intrinsics.width / (2 * k[0, 0])))
    if not fovs:
        raise HistsceneError(f"{scene.layout.dir}: no contemporary frame has intrinsics; iNeRF needs a focal length")
    fov = float(np.median(fovs))
    f_px = width / (2 * np.tan(fov / 2))
    return np.array([[f_px, 0, width / 2], [0, f_px, height / 2], [0, 0, 1.0]]), float(np.degrees(fov))


def _save_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    from histscene.layout import atomic_path

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise HistsceneError(f"{path}: cannot write the translated image")


def localise_queries(
    scene: Scene, preset: str, backbone: str, translate=None, image_dir: Path | None = None, adapt=None
):
    """Every test query of ``scene`` through the scene's localiser (preset ``preset``, patch ``backbone``).

    ``translate``: RGB uint8 image -> image, applied to the query before the backbone (saved under
    ``image_dir``); ``adapt``: token grids (1, H, W, C) -> (1, H, W, C), applied after it. Returns poses, failure
    reasons, per-query extras (``runtime_s``: everything from the query image to its pose) and metadata."""
    from histscene.features import load_embedder
    from histscene.localise import scorer, token_grids, train_scene_localiser

    trained, summary = train_scene_localiser(scene, preset, backbone=backbone)
    sc = scorer(scene, trained)
    embedder = load_embedder(backbone, kind="patch").embedder if translate is not None else None
    poses, reasons, extras = {}, {}, {}
    for q in scene.test:
        t0 = time.perf_counter()
        if translate is None:
            tokens, _ = token_grids(scene, [q], backbone)
        else:
            img = translate(q.load())
            tokens = embedder.encode([img])
        if adapt is not None:
            tokens = adapt(tokens)
        res = sc.localise(tokens[0])
        extras[q.query_id] = {"runtime_s": time.perf_counter() - t0}
        if translate is not None and image_dir is not None:
            _save_png(image_dir / f"{q.image_id}.png", img)
        poses[q.query_id] = res.pose
        if res.pose is None:
            reasons[q.query_id] = res.reason
    meta = {
        "backbone": summary["backbone"],
        "localiser_preset": trained.cfg.name,
        "localiser_checkpoint": summary["checkpoint"],
        "localiser_status": summary["status"],
        "lambda_m": trained.lambda_m,
        "train_frames": summary["frames"],
        "ray_cache_rays": len(sc.origins),
    }
    return poses, reasons, extras, meta


def refine_all(scene: Scene, out: BaselineOutput, *, inerf_preset: str = "cpu", inerf_steps: int | None = None):
    """Refine every pose of ``out`` in place with iNeRF; adds per-query records to its metadata."""
    import dataclasses

    from histscene.localise.inerf import COMPARE, get_preset, refine

    cfg = get_preset(inerf_preset)
    if inerf_steps is not None:
        cfg = dataclasses.replace(cfg, steps=inerf_steps)
    renderer = scene.renderer()
    records, fov = {}, None
    for q in scene.test:
        pose = out.poses.get(q.query_id)
        if pose is None:
            continue
        t0 = time.perf_counter()
        img = q.load()
        K, fov = assumed_intrinsics(scene, img.shape[1], img.shape[0])
        try:
            res = refine(renderer, img, K, pose, cfg)
        except HistsceneError as e:
            records[q.query_id] = {"refined": False, "reason": str(e)}
        else:
            out.poses[q.query_id] = res.pose
            records[q.query_id] = {"refined": True, **{k: v for k, v in res.record.items() if k != "history"}}
        out.extras[q.query_id]["runtime_s"] += time.perf_counter() - t0
    refined = [r for r in records.values() if r["refined"]]
    out.metadata["inerf"] = {
        "preset": cfg.name,
        "steps": cfg.steps,
        "compare": COMPARE,
        "intrinsics": f"assumed: principal point at the centre, horizontal field of view {fov} deg "
        "(median of the contemporary frames); test intrinsics are hidden",
        "refined": len(refined),
        "loss_fell": sum(r["loss_fell"] for r in refined),
        "median_moved_m": float(np.median([r["moved_m"] for r in refined])) if refined else None,
        "median_moved_deg": float(np.median([r["moved_deg"] for r in refined])) if refined else None,
        "per_query": records,
    }
    return out


def predict_pixel(
    *,
    layout: SceneLayout,
    split: str = "test",
    model: str,
    preset: str = "cpu",
    translator_preset: str = "cpu",
    translator_overrides: dict | None = None,
    backbone: str = DEFAULT_BACKBONE,
    inerf: bool = False,
    inerf_preset: str = "cpu",
    inerf_steps: int | None = None,
) -> BaselineOutput:
    """Translate each query with ``model``, then the no-adaptation localiser (module docstring)."""
    import dataclasses

    from histscene.adapt.pixel import get_preset as translator_config
    from histscene.adapt.pixel import scene_translator

    require_neural_scene(layout)
    scene = Scene.open(layout.name, layout.dir.parent, split=split)
    cfg = translator_config(model, translator_preset)
    if translator_overrides:  # e.g. {"min_images": 5} on a scene smaller than the preset expects
        from histscene.adapt.pixel.train import config_digest

        cfg = dataclasses.replace(cfg, **translator_overrides)
        cfg = dataclasses.replace(cfg, name=f"{translator_preset}-custom-{config_digest(cfg)}")
    tr, tsum = scene_translator(scene, model, cfg)
    image_dir = layout.dir / "adapt" / "translated" / f"{model}-{cfg.name}"
    poses, reasons, extras, meta = localise_queries(scene, preset, backbone, translate=tr.translate,
                                                    image_dir=image_dir)  # fmt: skip
    metadata = {
        "method": f"image translation ({model}) + IFFNeRF-style ray-query localiser" + (" + iNeRF" if inerf else ""),
        "translator": {
            "model": model,
            "preset": cfg.name,
            "size_px": cfg.size,
            "checkpoint": tsum["checkpoint"],
            "status": tsum["status"],
            "train_seconds": tsum["train_seconds"],
            "style": "mean style code of the selected targets (not sampled)" if model == "munit" else None,
        },
        "translated_images": layout.rel(image_dir),
        **meta,
        "runtime_s": "per query: translation + token grid + ray scoring + pose" + (" + iNeRF" if inerf else ""),
        "caveat": "rotation assumes no roll and the scene centred in view (histscene.localise.pose)",
    }
    out = BaselineOutput(poses=poses, reasons=reasons, extras=extras, metadata=metadata)
    return refine_all(scene, out, inerf_preset=inerf_preset, inerf_steps=inerf_steps) if inerf else out


def predict_no_adaptation_inerf(
    *,
    layout: SceneLayout,
    split: str = "test",
    preset: str = "cpu",
    backbone: str = DEFAULT_BACKBONE,
    inerf_preset: str = "cpu",
    inerf_steps: int | None = None,
) -> BaselineOutput:
    """The no_adaptation row, pose refined by iNeRF (grey photometric loss against the TensoRF render)."""
    from baselines.no_adaptation import predict

    require_neural_scene(layout)
    out = predict(layout=layout, split=split, preset=preset, backbone=backbone)
    out.metadata["method"] += " + iNeRF"
    scene = Scene.open(layout.name, layout.dir.parent, split=split)
    return refine_all(scene, out, inerf_preset=inerf_preset, inerf_steps=inerf_steps)


predict_no_adaptation_inerf.summary = predict_no_adaptation_inerf.__doc__


def _row(model: str, inerf: bool):
    def predict(**options) -> BaselineOutput:
        return predict_pixel(model=model, inerf=inerf, **options)

    what = {"cyclegan": "CycleGAN", "cut": "CUT", "unit": "UNIT", "munit": "MUNIT"}[model]
    predict.summary = f"Img. {what} row: the query translated by {what}, then the no_adaptation localiser" + (
        "; pose refined by iNeRF (grey photometric loss against the TensoRF render)" if inerf else ""
    )
    predict.__doc__ = predict.summary
    return predict


cyclegan, cut, unit, munit = (_row(m, False) for m in ("cyclegan", "cut", "unit", "munit"))
cyclegan_inerf, cut_inerf, unit_inerf, munit_inerf = (_row(m, True) for m in ("cyclegan", "cut", "unit", "munit"))


def predict_resample(
    *,
    layout: SceneLayout,
    split: str = "test",
    preset: str = "cpu",
    translator_preset: str = "cpu",
    backbone: str = DEFAULT_BACKBONE,
) -> BaselineOutput:
    """The query resampled to the translators' scale, then the no_adaptation localiser (module docstring)."""
    from histscene.adapt.pixel import get_preset as translator_config
    from histscene.adapt.pixel.train import prepare, to_uint8

    require_neural_scene(layout)
    scene = Scene.open(layout.name, layout.dir.parent, split=split)
    cfg = translator_config("cyclegan", translator_preset)
    multiple = 2**cfg.downsamplings

    def resample(image: np.ndarray) -> np.ndarray:
        return to_uint8(prepare(image, cfg.size, multiple))

    poses, reasons, extras, meta = localise_queries(scene, preset, backbone, translate=resample)
    metadata = {
        "method": "the query resampled to the translators' scale (no translation) + IFFNeRF-style ray-query localiser",
        "resampled": {"short_side_px": cfg.size, "multiple_px": multiple, "preset": cfg.name, "as": "the cyclegan's"},
        **meta,
        "runtime_s": "per query: resampling + token grid + ray scoring + pose",
        "caveat": "the control of the pixel rows: what their resolution alone changes",
    }
    return BaselineOutput(poses=poses, reasons=reasons, extras=extras, metadata=metadata)


predict_resample.summary = (
    "Control of the Img. rows: the query only resampled to the translators' scale, then the no_adaptation localiser"
)
