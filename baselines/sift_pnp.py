"""Baseline *sift_pnp*: SIFT matches against the sparse model's observations, then PnP-RANSAC.

It shares its machinery with the ground-truth registration (histscene.build.register), so on real data its
scores are an optimistic reference: it can only be evaluated on images that this very machinery registered.
On the demo the truth is exact and independent of it. Settings: the scene's register config, or the plain
pipeline with ``naive=True``.
"""

from __future__ import annotations

import dataclasses
import time

from baselines.registry import BaselineOutput, query_ids
from histscene.build.align import read_alignment
from histscene.build.ingest import read_manifest
from histscene.build.point_index import PointIndex
from histscene.build.register import ground_height, register_image
from histscene.config import load_config
from histscene.io import load_model, read_grey
from histscene.layout import SceneLayout

CAVEAT = (
    "shares SIFT + PnP-RANSAC machinery with the ground-truth registration: an optimistic reference on real "
    "data (exact-truth comparison only on the demo)"
)


def predict(*, layout: SceneLayout, split: str = "test", naive: bool = False) -> BaselineOutput:
    queries = query_ids(layout, split)
    cfg = load_config(layout.config).build.register
    cfg = dataclasses.replace(cfg, naive=naive)
    metric = bool(read_alignment(layout)["metric"])
    model = load_model(layout, frame="enu")
    index = PointIndex.build(model, layout.database)
    ground_z = ground_height(model)
    historic = read_manifest(layout, "historic").set_index("image_id")
    poses, reasons, extras = {}, {}, {}
    for q in queries:
        image_id = q.split("/", 1)[1]
        t0 = time.perf_counter()
        rec = register_image(read_grey(layout.abs(historic.loc[image_id, "path"])), index, cfg, metric=metric,
                             ground_z=ground_z)  # fmt: skip
        if rec.status == "registered":
            poses[q] = rec.pose()
            extras[q] = {"focal_px": rec.focal_px, "runtime_s": time.perf_counter() - t0}
        else:
            poses[q] = None
            reasons[q] = rec.failure_reason or "failed"
    return BaselineOutput(poses=poses, reasons=reasons, extras=extras, metadata={"caveat": CAVEAT, "naive": naive})
