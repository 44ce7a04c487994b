"""Run every reference baseline on a built scene, score each, and write the leaderboard folder.

    histscene baseline publish demo --out leaderboards      # on the demo: scored against its exact truth

writes ``<out>/summaries/<baseline>/{summary.json, per_query.csv}`` (the evaluator's outputs, kept so the
tables can be rebuilt with ``histscene leaderboard <out>/summaries/*/summary.json --out <out> --paper-tables``),
the tables and plots of ``histscene leaderboard`` in ``<out>``, and ``<out>/paper_tables.md``: every row of the
paper's Tables 2 and 4 (its own numbers, on its own scenes) beside the matching baseline's measured figures.
"""

from __future__ import annotations

import logging
from pathlib import Path

from baselines.registry import BASELINES, NEEDS_NEURAL_SCENE, run_baseline
from histscene.layout import SceneLayout

log = logging.getLogger("baselines.publish")


def publish(
    layout: SceneLayout,
    out_dir: Path,
    *,
    names: list[str] | None = None,
    split: str = "test",
    truth: str = "auto",
) -> dict:
    """Run ``names`` (default: every baseline the scene has the inputs for) and build the leaderboard in ``out_dir``.

    truth: which truth scores them ("auto": the exact truth where the scene has one, i.e. on the demo).
    """
    from histscene.evaluation import evaluate
    from histscene.evaluation.leaderboard import build_leaderboard

    if names is None:  # every baseline the scene can run; one that needs a neural scene waits for it
        names = [n for n in BASELINES if n not in NEEDS_NEURAL_SCENE or layout.ray_cache.is_file()]
        for n in sorted(set(BASELINES) - set(names)):
            log.warning(f"publish: {n} skipped: {layout.name} has no ray cache (run `histscene neural {layout.name}`)")
    names = list(names)
    out_dir = Path(out_dir)
    summaries = []
    for name in names:
        pred = run_baseline(name, layout, split=split)
        result_dir = out_dir / "summaries" / name
        s = evaluate(pred, root=layout.dir.parent, scene=layout.name, split=split, out_dir=result_dir, truth=truth)
        summaries.append(result_dir / "summary.json")
        log.info(f"publish: {name} scored against the {s['scenes'][layout.name]['truth']} truth -> {result_dir}")
        for w in s["warnings"]:
            log.warning(w)
    return build_leaderboard(summaries, out_dir, paper_tables=True)
