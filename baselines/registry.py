"""Reference submissions: a plain dict from a baseline name to the function that runs it.

Every baseline has the same interface::

    predict(*, layout: SceneLayout, split: str = "test", **options) -> BaselineOutput

reading only the scene folder (manifests, SfM model, splits, ground-truth query ids — never the reference
poses) and returning a cam_from_world pose (scene ENU, metres) or an explicit failure per query.
``run_baseline`` writes them as a predictions.json that ``histscene eval`` scores.
"""

from __future__ import annotations

import importlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from histscene.errors import HistsceneError
from histscene.geometry import Pose
from histscene.layout import SceneLayout

log = logging.getLogger("baselines")

BASELINES: dict[str, str] = {
    "mean_pose": "baselines.mean_pose:predict",  # the mean contemporary camera for every query: the chance level
    "retrieval": "baselines.retrieval:predict",  # pose of the most similar contemporary image (global descriptor)
    "sift_pnp": "baselines.sift_pnp:predict",  # SIFT matches to the sparse model + PnP-RANSAC
    "no_adaptation": "baselines.no_adaptation:predict",  # ray-query localiser on the historic tokens as they are
    # image translation of the query (histscene.adapt.pixel), then the no_adaptation localiser
    "cyclegan": "baselines.pixel:cyclegan",
    "cut": "baselines.pixel:cut",
    "unit": "baselines.pixel:unit",
    "munit": "baselines.pixel:munit",
    "resample": "baselines.pixel:predict_resample",  # their control: the query resampled to their scale only
    # HistReNeRF (paper Sec. 3.3): the query's tokens adapted by the embedding-space CycleGAN, then that localiser
    "histrenerf": "baselines.histrenerf:histrenerf",
    # the same rows refined by iNeRF against the TensoRF render (histscene.localise.inerf)
    "no_adaptation+inerf": "baselines.pixel:predict_no_adaptation_inerf",
    "cyclegan+inerf": "baselines.pixel:cyclegan_inerf",
    "cut+inerf": "baselines.pixel:cut_inerf",
    "unit+inerf": "baselines.pixel:unit_inerf",
    "munit+inerf": "baselines.pixel:munit_inerf",
    "histrenerf+inerf": "baselines.histrenerf:histrenerf_inerf",
}
# baselines that ARE the ground-truth pipeline (the build's registration): their predictions carry metadata
# "ground_truth_pipeline": true, and the evaluator marks their score on that pipeline's own truth circular
GROUND_TRUTH_PIPELINE: frozenset[str] = frozenset({"sift_pnp"})
# run `histscene neural <scene>` before these
PIXEL_BASELINES = ("cyclegan", "cut", "unit", "munit")  # image translation before the localiser
# the patch backbone of the neural baselines when none is given: DINOv2's weights do not load offline
DEFAULT_BACKBONE = "classical-patch"
NEEDS_NEURAL_SCENE = {"no_adaptation", "resample", "histrenerf", *PIXEL_BASELINES} | {
    n for n in BASELINES if n.endswith("+inerf")
}


def backbone_row(name: str, backbone: str | None) -> tuple[dict, str]:
    """The options and the row name of baseline ``name`` on patch ``backbone``: ``({"backbone": B}, "name@B")`` for
    a neural baseline on another backbone than ``DEFAULT_BACKBONE``, else ``({}, name)``."""
    if not backbone or backbone == DEFAULT_BACKBONE or name not in NEEDS_NEURAL_SCENE:
        return {}, name
    return {"backbone": backbone}, f"{name}@{backbone}"


@dataclass(kw_only=True)
class BaselineOutput:
    poses: dict[str, Pose | None]  # "<scene>/<image id>" -> cam_from_world, or None (explicit failure)
    metadata: dict = field(default_factory=dict)  # what ran (descriptor used, fallbacks, caveats)
    reasons: dict[str, str] = field(default_factory=dict)  # failure reason per query
    extras: dict[str, dict[str, float]] = field(default_factory=dict)  # focal_px, confidence, runtime_s


def query_ids(layout: SceneLayout, split: str = "test") -> list[str]:
    """The split's query ids, from the ground-truth file's keys (a baseline never reads the poses)."""
    path = layout.ground_truth(split)
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: build the scene first (histscene build {layout.name})")
    return sorted(json.loads(path.read_text())["queries"])


def get_baseline(name: str):
    if name not in BASELINES:
        raise HistsceneError(f"unknown baseline {name!r}; known: {', '.join(BASELINES)}")
    module, func = BASELINES[name].split(":")
    return getattr(importlib.import_module(module), func)


def run_baseline(
    name: str, layout: SceneLayout, *, split: str = "test", out: Path | None = None, label: str | None = None,
    **options,
) -> Path:  # fmt: skip
    """Run baseline ``name`` on a scene folder and write its predictions.json; returns the file's path.

    ``label``: the method name written into the predictions (what the evaluator and the leaderboard call the row;
    default ``name``), e.g. ``no_adaptation@efficientnet-lite0`` for a run with another backbone."""
    from histscene.build.pipeline import quiet_colmap
    from histscene.evaluation import write_predictions

    quiet_colmap(log.isEnabledFor(logging.DEBUG))
    predict = get_baseline(name)
    t0 = time.perf_counter()
    result: BaselineOutput = predict(layout=layout, split=split, **options)
    seconds = time.perf_counter() - t0
    label = label or name
    out = Path(out) if out else layout.dir / "predictions" / f"{label}.json"
    metadata = {"baseline": name, "scene": layout.name, "split": split, "wall_time_s": round(seconds, 2)}
    metadata.update(result.metadata)
    if name in GROUND_TRUTH_PIPELINE:
        metadata["ground_truth_pipeline"] = True
    write_predictions(out, label, result.poses, metadata=metadata, reasons=result.reasons, extras=result.extras)
    n_ok = sum(p is not None for p in result.poses.values())
    log.info(f"baseline {label}: {n_ok}/{len(result.poses)} queries localised in {seconds:.1f} s -> {out}")
    return out
