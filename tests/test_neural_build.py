"""The neural scene on a scene built by the real pipeline (model image names hold images/contemporary/)."""

import json

import numpy as np
import pytest

from histscene.io import load_model
from histscene.neural import load_ray_cache, load_renderer
from histscene.neural.config import get_preset
from histscene.neural.data import load_scene

pytestmark = pytest.mark.slow


def test_build_then_neural_then_ray_cache(tiny_neural):
    layout = tiny_neural
    rec = load_model(layout)
    names = [im.name for im in rec.images.values() if im.has_pose]
    assert names and all(n.startswith("images/contemporary/") for n in names)  # the case that used to fail
    data = load_scene(layout, get_preset("tiny"))
    assert len(data.train) + len(data.test) == len(names)
    report = json.loads(layout.neural_report.read_text())
    assert report["preset"] == "tiny" and np.isfinite(report["heldout"]["psnr_db"])
    cache = load_ray_cache(layout)
    n = len(cache.origins)
    assert n == len(cache.points) * 27 and cache.directions.shape == (n, 3) and cache.colours.shape == (n, 3)
    assert np.allclose(np.linalg.norm(cache.directions, axis=1), 1, atol=1e-4)
    # the sign convention: u on the normal's side
    assert ((cache.normals[cache.point_index] * cache.directions).sum(1) > 0).all()
    box = report["box_enu_m"]
    assert (cache.points >= np.array(box["min"]) - 1e-3).all() and (cache.points <= np.array(box["max"]) + 1e-3).all()
    im = next(im for im in rec.images.values() if im.has_pose)
    cam = rec.cameras[im.camera_id]
    from histscene.geometry import pose_from_rigid3d

    out = load_renderer(layout, "cpu").render(pose_from_rigid3d(im.cam_from_world()), cam.calibration_matrix(), 16, 12)
    assert out["rgb"].shape == (12, 16, 3)
