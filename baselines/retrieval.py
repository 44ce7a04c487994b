"""Baseline *retrieval*: the pose of the most similar contemporary image by a global image descriptor.

The descriptor is the scene's configured global embedder (CLIP by default; the classical fallback offline —
the predictions' metadata says which ran). Only contemporary images with a pose in the SfM model are
candidates. A query always gets a pose (there is no failure mode), which is what makes it a useful floor.
"""

from __future__ import annotations

import numpy as np

from baselines.registry import BaselineOutput, query_ids
from histscene.build.ingest import read_manifest
from histscene.features.cache import encode_cached
from histscene.features.registry import load_embedder
from histscene.features.scene import scene_images
from histscene.geometry import pose_from_rigid3d
from histscene.io import load_model
from histscene.layout import SceneLayout


def predict(*, layout: SceneLayout, split: str = "test", embedder: str = "clip") -> BaselineOutput:
    queries = query_ids(layout, split)
    model = load_model(layout, frame="enu")
    contemporary = read_manifest(layout, "contemporary").set_index("path")
    poses_db = {}
    for image in model.images.values():
        if image.has_pose and image.name in contemporary.index:
            poses_db[contemporary.loc[image.name, "image_id"]] = pose_from_rigid3d(image.cam_from_world())
    loaded = load_embedder(embedder, kind="global")
    wanted = {q.split("/", 1)[1] for q in queries}
    hist = [x for x in scene_images(layout, "historic") if x[0] in wanted]
    cont = [x for x in scene_images(layout, "contemporary") if x[0] in poses_db]
    feats_q, _ = encode_cached(loaded.embedder, hist, cache_root=layout.feature_cache_dir)
    feats_db, _ = encode_cached(loaded.embedder, cont, cache_root=layout.feature_cache_dir)
    db_ids = sorted(feats_db)
    db = np.stack([feats_db[i] for i in db_ids])
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    poses, reasons, extras = {}, {}, {}
    for q in queries:
        image_id = q.split("/", 1)[1]
        if image_id not in feats_q:
            poses[q] = None
            reasons[q] = "query image unreadable"
            continue
        f = feats_q[image_id] / np.linalg.norm(feats_q[image_id])
        sims = db @ f
        best = int(np.argmax(sims))
        poses[q] = poses_db[db_ids[best]]
        extras[q] = {"confidence": float(sims[best])}
    return BaselineOutput(
        poses=poses,
        reasons=reasons,
        extras=extras,
        metadata={"descriptor": loaded.info(), "database_images": len(db_ids)},
    )
