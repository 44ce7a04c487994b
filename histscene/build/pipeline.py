"""Run the build stages of a scene in order, skipping the ones already done.

Each stage is a module ``histscene.build.<stage>`` exposing
``run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict``. When a stage finishes, a
marker ``stages/<stage>.done.json`` records the config digest it ran with, its wall time, peak memory and its
summary. A stage whose marker matches the current config is skipped; an interrupted stage has no marker and is
rerun (each stage resumes its own per-item work where it can).
"""

from __future__ import annotations

import importlib
import logging
import resource
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime

from histscene.config import SceneConfig, dump_toml
from histscene.layout import SceneLayout, atomic_path, read_json, write_json

log = logging.getLogger("histscene.build")

# stage name -> module (a plain dict, in pipeline order)
STAGES: dict[str, str] = {
    "ingest": "histscene.build.ingest",
    "reconstruct": "histscene.build.reconstruct",
    "align": "histscene.build.align",
    "register": "histscene.build.register",
    "filter": "histscene.build.filter_targets",
    "neural": "histscene.build.neural",
    "validate": "histscene.build.validate",
    "split": "histscene.build.split",
    "audit": "histscene.build.audit",
}

# which parts of the config each stage depends on (a stage reruns when one of them changes)
STAGE_CONFIG: dict[str, tuple[str, ...]] = {
    "ingest": ("sources",),
    "reconstruct": ("build", "reconstruct"),
    "align": ("build", "align"),
    "register": ("build", "register"),
    "filter": ("build", "filter"),
    "neural": ("build", "neural"),
    "validate": (),
    "split": (),
    "audit": (),
}


@dataclass(kw_only=True)
class StageResult:
    stage: str
    skipped: bool  # True when a valid marker existed and the stage did not run
    seconds: float  # wall time of this run (0 when skipped)
    peak_rss_mb: float  # peak resident memory of the process after the stage, MiB
    summary: dict = field(default_factory=dict)


def _digest(scene: SceneConfig, stage: str) -> str:
    parts = STAGE_CONFIG.get(stage, ())
    return scene.digest(*parts) if parts else scene.digest("name")


def is_done(layout: SceneLayout, scene: SceneConfig, stage: str) -> bool:
    marker = layout.stage_marker(stage)
    if not marker.exists():
        return False
    try:
        return read_json(marker).get("config_digest") == _digest(scene, stage)
    except ValueError:
        return False


def _invalidate_after(layout: SceneLayout, stages: list[str], index: int) -> None:
    """A stage that reruns makes every later stage's marker stale."""
    for later in stages[index + 1 :]:
        layout.stage_marker(later).unlink(missing_ok=True)


def run_stage(scene: SceneConfig, layout: SceneLayout, stage: str, *, overwrite: bool = False) -> StageResult:
    """Run one stage (even if it is done, when ``overwrite``) and write its marker."""
    if stage not in STAGES:
        raise ValueError(f"unknown build stage {stage!r}; known: {', '.join(STAGES)}")
    module = importlib.import_module(STAGES[stage])
    t0 = time.perf_counter()
    summary = module.run(scene=scene, layout=layout, overwrite=overwrite) or {}
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    write_json(
        layout.stage_marker(stage),
        {
            "stage": stage,
            "config_digest": _digest(scene, stage),
            "finished_at": datetime.now(UTC).isoformat(timespec="seconds"),
            "seconds": round(seconds, 2),
            "peak_rss_mb": round(peak, 1),
            "summary": summary,
        },
    )
    return StageResult(stage=stage, skipped=False, seconds=seconds, peak_rss_mb=peak, summary=summary)


def quiet_colmap(verbose: bool = False) -> None:
    """COLMAP logs every step through glog; keep its warnings and errors only (all with ``-v``)."""
    import pycolmap

    pycolmap.logging.minloglevel = 0 if verbose else 2


def build(
    scene: SceneConfig,
    layout: SceneLayout,
    *,
    stages: list[str] | None = None,
    overwrite: bool = False,
    only: list[str] | None = None,
) -> list[StageResult]:
    """Run the scene's build stages in order; skip those already done with the same config.

    ``stages`` defaults to ``scene.build.stages``; ``only`` restricts the run to a subset (still in order);
    ``overwrite`` reruns the selected stages even when done.
    """
    stages = list(stages or scene.build.stages)
    unknown = [s for s in stages + list(only or []) if s not in STAGES]
    if unknown:
        raise ValueError(f"unknown build stage(s) {unknown}; known: {', '.join(STAGES)}")
    quiet_colmap(log.isEnabledFor(logging.DEBUG))
    layout.dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(layout.config) as tmp:
        tmp.write_text(dump_toml(scene))
    results: list[StageResult] = []
    reran = False
    for i, stage in enumerate(stages):
        if only and stage not in only:
            continue
        if not overwrite and not reran and is_done(layout, scene, stage):
            marker = read_json(layout.stage_marker(stage))
            log.info(f"[{i + 1}/{len(stages)}] {stage}: done earlier ({marker.get('seconds', 0):.1f} s), skipped")
            results.append(
                StageResult(stage=stage, skipped=True, seconds=0.0, peak_rss_mb=0.0, summary=marker["summary"])
            )
            continue
        log.info(f"[{i + 1}/{len(stages)}] {stage} ...")
        _invalidate_after(layout, stages, i)
        # after an earlier stage reran, a later stage's partial outputs are stale: redo them whole
        res = run_stage(scene, layout, stage, overwrite=overwrite or reran)
        log.info(f"[{i + 1}/{len(stages)}] {stage}: finished in {res.seconds:.1f} s")
        results.append(res)
        reran = True  # later stages depend on this one's outputs
    return results
