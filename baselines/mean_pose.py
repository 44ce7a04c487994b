"""Baseline *mean_pose*: one pose for every query, made without looking at the photo: the chance level.

Every query gets the mean of the scene's posed contemporary cameras: their mean centre (scene ENU, metres) and the
chordal L2 mean of their cam_from_world rotations (the rotation nearest, in Frobenius norm, to the sum of theirs).
A method that scores no better than this row has not localised the photos: it has guessed the middle of the
cameras. Around a landmark photographed from all sides the mean centre lies near the landmark, which makes the row
a strong floor on MTE; its rotation is near chance. It reads the scene only through histscene.data and uses no
image, no feature and no neural scene.
"""

from __future__ import annotations

import numpy as np

from baselines.registry import BaselineOutput
from histscene.data import Scene
from histscene.errors import HistsceneError
from histscene.geometry import Pose
from histscene.layout import SceneLayout


def chordal_mean_rotation(rotations: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) nearest in Frobenius norm to the mean of ``rotations`` (N, 3, 3): its polar factor."""
    u, _, vt = np.linalg.svd(np.asarray(rotations, float).mean(0))
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


def mean_pose(poses: list[Pose]) -> Pose:
    """cam_from_world of the mean centre and the chordal mean rotation of ``poses``."""
    if not poses:
        raise HistsceneError("mean_pose: no posed contemporary camera to average")
    rotations = np.stack([p.rotation for p in poses])
    return Pose.from_centre(chordal_mean_rotation(rotations), np.mean([p.centre for p in poses], axis=0))


def predict(*, layout: SceneLayout, split: str = "test") -> BaselineOutput:
    scene = Scene.open(layout.name, layout.dir.parent, split=split)
    posed = [f.cam_from_world for f in scene.contemporary if f.cam_from_world is not None]
    if not posed:
        raise HistsceneError(f"{layout.dir}: no contemporary image has a pose in the SfM model")
    pose = mean_pose(posed)
    return BaselineOutput(
        poses={q.query_id: pose for q in scene.test},
        extras={q.query_id: {"runtime_s": 0.0} for q in scene.test},
        metadata={
            "method": "the posed contemporary cameras' mean centre and chordal mean rotation, for every query",
            "contemporary_cameras": len(posed),
            "centre_enu_m": pose.centre.tolist(),
            "caveat": "uses no image: the chance level a method has to beat",
        },
    )
