"""Run every reference baseline on a built scene, score each, and write the leaderboard folder.

    histscene baseline publish demo --out leaderboards      # on the demo: scored against its exact truth
    histscene baseline publish demo --out leaderboards --backbone efficientnet-lite0 --only no_adaptation histrenerf

writes ``<out>/summaries/<baseline>/{summary.json, per_query.csv}`` (the evaluator's outputs, kept so the
tables can be rebuilt with ``histscene leaderboard <out>/summaries/*/summary.json --out <out> --paper-tables``),
the tables and plots of ``histscene leaderboard`` in ``<out>``, and ``<out>/paper_tables.md``: every row of the
paper's Tables 2 and 4 (its own numbers, on its own scenes) beside the matching baseline's measured figures.

``--backbone B`` runs the neural baselines (those on the ray-query localiser) on patch backbone ``B`` instead of
their default ``classical-patch`` and names their rows ``<baseline>@<B>`` (predictions
``<scene>/predictions/<baseline>@<B>.json``, summaries ``<out>/summaries/<baseline>@<B>/``), so rows of several
backbones stand side by side; the other baselines keep their names (and without ``--only`` are not run again).
The tables are built from every summary
under ``<out>/summaries/``, so a second publish with another backbone adds its rows to the first's.
"""

from __future__ import annotations

import logging
from pathlib import Path

from baselines.registry import BASELINES, DEFAULT_BACKBONE, NEEDS_NEURAL_SCENE, backbone_row, run_baseline
from histscene.layout import SceneLayout

log = logging.getLogger("baselines.publish")


def publish(
    layout: SceneLayout,
    out_dir: Path,
    *,
    names: list[str] | None = None,
    split: str = "test",
    truth: str = "auto",
    backbone: str | None = None,
) -> dict:
    """Run ``names`` (default: every baseline the scene has the inputs for) and build the leaderboard in ``out_dir``
    from every summary there (module docstring).

    truth: which truth scores them ("auto": the exact truth where the scene has one, i.e. on the demo);
    backbone: the neural baselines' patch backbone (None: their default), their rows then named ``<name>@<backbone>``.
    """
    from histscene.evaluation import evaluate
    from histscene.evaluation.leaderboard import build_leaderboard

    tagged = backbone is not None and backbone != DEFAULT_BACKBONE
    if names is None:  # every baseline the scene can run; one that needs a neural scene waits for it
        names = [n for n in BASELINES if n not in NEEDS_NEURAL_SCENE or layout.ray_cache.is_file()]
        if tagged:  # the others do not use a patch backbone: their rows stay as they are
            names = [n for n in names if n in NEEDS_NEURAL_SCENE]
        for n in sorted(set(BASELINES) - set(names)):
            log.warning(f"publish: {n} skipped: {layout.name} has no ray cache (run `histscene neural {layout.name}`)")
    names = list(names)
    out_dir = Path(out_dir)
    for name in names:
        options, label = backbone_row(name, backbone)
        pred = run_baseline(name, layout, split=split, label=label, **options)
        result_dir = out_dir / "summaries" / label
        s = evaluate(pred, root=layout.dir.parent, scene=layout.name, split=split, out_dir=result_dir, truth=truth)
        log.info(f"publish: {label} scored against the {s['scenes'][layout.name]['truth']} truth -> {result_dir}")
        for w in s["warnings"]:
            log.warning(w)
    return build_leaderboard(sorted((out_dir / "summaries").glob("*/summary.json")), out_dir, paper_tables=True)
