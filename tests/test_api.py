"""histscene.data: the public scene API, its predictions helper and the docs/API.md example."""

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from histscene.data import Scene, SceneDataset, SceneImage
from histscene.evaluation import load_predictions
from histscene.geometry import Pose, look_at_cam_from_world
from histscene.layout import SceneLayout

API_DOC = Path(__file__).parents[1] / "docs" / "API.md"


def _record(tmp_path, image_id, subset="test", pose=None):
    import cv2

    path = tmp_path / f"{image_id}.png"
    cv2.imwrite(str(path), np.full((6, 8, 3), 128, np.uint8))
    return SceneImage(
        image_id=image_id,
        query_id=f"s/{image_id}",
        role="historic",
        subset=subset,
        path=path,
        width=8,
        height=6,
        intrinsics=None,
        cam_from_world=pose,
    )


def _scene(tmp_path, queries):
    return Scene(
        name="s",
        layout=SceneLayout(tmp_path / "s"),
        split="test",
        metric=True,
        test=queries,
        historic_train=[],
        targets=[],
        contemporary=[],
    )


def test_write_predictions_refuses_unknown_and_missing_queries(tmp_path):
    scene = _scene(tmp_path, [_record(tmp_path, "h1"), _record(tmp_path, "h2")])
    pose = look_at_cam_from_world(np.array([5.0, 0, 1.6]), np.zeros(3))
    out = tmp_path / "p.json"
    with pytest.raises(ValueError, match=r"not queries of split 'test'.*s/h9"):
        scene.write_predictions(out, "m", {"s/h1": pose, "s/h2": None, "s/h9": pose})
    with pytest.raises(ValueError, match=r"no prediction for 1 query.*s/h2"):
        scene.write_predictions(out, "m", {"s/h1": pose})
    assert not out.exists()  # nothing half-written
    scene.write_predictions(
        out, "m", {"s/h1": pose, "s/h2": None}, reasons={"s/h2": "no rays"}, extras={"s/h1": {"runtime_s": 0.5}}
    )
    preds = load_predictions(out)  # the evaluator's own validator accepts it
    assert preds.metadata["scene"] == "s" and preds.method == "m"
    i1, i2 = preds.ids.index("s/h1"), preds.ids.index("s/h2")
    assert np.allclose(-preds.rotations[i1].T @ preds.translations[i1], pose.centre)
    assert preds.failed[i2] and preds.reasons[i2] == "no rays" and preds.extras["runtime_s"][i1] == 0.5


def test_dataset_items_nan_for_unknown_and_resized(tmp_path):
    pose = Pose(np.eye(3), np.array([1.0, 2.0, 3.0]))
    ds = SceneDataset([_record(tmp_path, "a", pose=pose), _record(tmp_path, "b")], size=(4, 3))
    assert isinstance(ds, torch.utils.data.Dataset) and len(ds) == 2
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    assert batch["image"].shape == (2, 3, 3, 4) and batch["image"].dtype == torch.float32
    assert torch.allclose(batch["cam_from_world"][0], torch.from_numpy(pose.matrix()))
    assert torch.isnan(batch["cam_from_world"][1]).all() and torch.isnan(batch["K"]).all()
    assert batch["query_id"] == ["s/a", "s/b"]


def test_open_missing_scene_names_the_build_command(tmp_path):
    with pytest.raises(FileNotFoundError, match="histscene build nowhere"):
        Scene.open("nowhere", tmp_path)


@pytest.mark.slow
def test_open_a_built_scene(tiny_neural):
    layout = tiny_neural
    scene = Scene.open(layout.name, layout.dir.parent)
    assert scene.test and scene.contemporary and scene.targets and scene.metric
    assert all(q.cam_from_world is None and q.intrinsics is None for q in scene.test)  # the answer stays hidden
    assert {q.image_id for q in scene.test}.isdisjoint(h.image_id for h in scene.historic_train)
    assert {t.image_id for t in scene.targets} <= {c.image_id for c in scene.contemporary}
    posed = [c for c in scene.contemporary if c.cam_from_world is not None]
    assert len(posed) >= len(scene.contemporary) // 2 and all(c.intrinsics.origin == "sfm" for c in posed)
    assert all(c.provenance["licence"] and c.path.exists() for c in scene.contemporary)
    # poses agree with the SfM model the evaluator's frame is defined by (ENU)
    from histscene.neural.data import camera_centres

    centres = np.array([c.cam_from_world.centre for c in posed])
    assert np.allclose(np.sort(centres, axis=0), np.sort(camera_centres(layout), axis=0))
    revealed = Scene.open(layout.name, layout.dir.parent, reveal_test_poses=True)
    assert all(q.cam_from_world is not None and q.intrinsics.origin == "reference" for q in revealed.test)
    assert np.allclose(scene.down_vector() @ np.array([0, 0, 1.0]), -1, atol=0.05)  # ENU: down is -z
    assert len(scene.ray_cache().origins) > 0


@pytest.mark.slow
def test_api_doc_example_runs(tiny_neural, tmp_path, monkeypatch, capsys):
    text = API_DOC.read_text()
    code = re.search(r"<!-- api-example -->\n```python\n(.*?)```", text, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "histscene-data").symlink_to(tiny_neural.dir.parent)
    exec(compile(code, str(API_DOC), "exec"), {})
    assert "test queries" in capsys.readouterr().out
    from histscene.evaluation import evaluate

    summary = evaluate(tmp_path / "predictions.json", root=tmp_path / "histscene-data", out_dir=tmp_path / "eval")
    assert summary is not None
