"""Reading the evaluator ground truth ``gt/<split>.json`` (format: docs/CONTRACTS.md)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from histscene.errors import HistsceneError
from histscene.geometry import quat_wxyz_to_matrix
from histscene.layout import SceneLayout

GT_FORMAT = "histscene-gt/1"


@dataclass(frozen=True)
class GroundTruth:
    """One scene's reference poses for one split; arrays aligned with ``ids`` (sorted)."""

    scene: str
    split: str
    dataset_version: str | None
    metric: bool
    units: str  # "m", or "model units" for a non-metric scene
    ids: list[str]  # "<scene>/<image id>"
    rotations: np.ndarray  # (N, 3, 3) cam_from_world, ENU
    translations: np.ndarray  # (N, 3)
    path: str

    @property
    def centres(self) -> np.ndarray:
        """(N, 3) camera centres -R^T t."""
        return -np.einsum("nji,nj->ni", self.rotations, self.translations)


def load_ground_truth(scene: str, *, root: str | os.PathLike | None = None, split: str = "test") -> GroundTruth:
    """The reference poses of ``scene`` (a folder under ``root``). ValueError if the scene or split is unknown."""
    layout = SceneLayout.of(scene, root)
    path = layout.ground_truth(split)
    if not layout.dir.is_dir():
        raise HistsceneError(f"unknown scene {scene!r}: no scene folder {layout.dir} (set --root)")
    if not path.is_file():
        raise HistsceneError(f"scene {scene!r} has no ground truth for split {split!r} ({path}); build it first")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise HistsceneError(f"{path}: ground truth is not valid JSON ({err})") from err
    if doc.get("format") != GT_FORMAT:
        raise HistsceneError(f"{path}: ground truth format {doc.get('format')!r}, expected {GT_FORMAT!r}")
    queries = doc.get("queries") or {}
    ids = sorted(queries)
    bad = [q for q in ids if not q.startswith(f"{scene}/")]
    if bad:
        raise HistsceneError(f"{path}: query {bad[0]!r} is not keyed '<scene>/<image id>' for scene {scene!r}")
    try:
        q = np.array([queries[i]["qvec_wxyz"] for i in ids], float).reshape(-1, 4)
        t = np.array([queries[i]["tvec"] for i in ids], float).reshape(-1, 3)
    except (KeyError, ValueError, TypeError) as err:
        raise HistsceneError(f"{path}: malformed query pose ({err})") from err
    metric = bool(doc.get("metric", False))
    return GroundTruth(
        scene=scene,
        split=split,
        dataset_version=doc.get("dataset_version"),
        metric=metric,
        units="m" if metric else "model units",
        ids=ids,
        rotations=quat_wxyz_to_matrix(q) if len(q) else np.zeros((0, 3, 3)),
        translations=t,
        path=str(path),
    )
