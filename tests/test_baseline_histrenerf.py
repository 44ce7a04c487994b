"""The HistReNeRF rows (histrenerf, histrenerf+inerf) on the tiny demo with its neural scene: reduced presets
(the `tiny` token CycleGAN and localiser, a few iNeRF steps)."""

import json

import numpy as np
import pytest

from baselines.registry import BASELINES, NEEDS_NEURAL_SCENE, run_baseline
from histscene.adapt import AdaptCheckpointMismatch, adapt_tokens, load_checkpoint
from histscene.data import Scene
from histscene.errors import HistsceneError
from histscene.evaluation import load_predictions

pytestmark = pytest.mark.slow

TINY = {"preset": "tiny", "cyclegan_preset": "tiny"}


def _queries(layout):
    return sorted(json.loads(layout.ground_truth("test").read_text())["queries"])


def _edit_checkpoint(path, **fields):
    """Rewrite fields of a saved token CycleGAN (a checkpoint made for another backbone or scene)."""
    import torch

    blob = torch.load(path, map_location="cpu", weights_only=True)
    blob.update(fields)
    torch.save(blob, path)


def test_rows_are_registered():
    assert {"histrenerf", "histrenerf+inerf"} <= set(BASELINES)
    assert {"histrenerf", "histrenerf+inerf"} <= NEEDS_NEURAL_SCENE


def test_histrenerf_adapts_the_query_tokens_and_reuses_its_checkpoint(tiny_neural, tmp_path):
    import torch

    torch.set_num_threads(1)
    scene = Scene.open(tiny_neural.name, tiny_neural.dir.parent)
    preds = load_predictions(run_baseline("histrenerf", tiny_neural, out=tmp_path / "a.json", **TINY))
    assert sorted(preds.ids) == _queries(tiny_neural)
    assert np.isfinite(preds.extras["runtime_s"]).all() and (preds.extras["runtime_s"] > 0).all()
    meta = preds.metadata
    assert meta["backbone"]["embedder_used"] == "classical-patch" and meta["localiser_preset"] == "tiny"
    assert meta["localiser_checkpoint"] == str(tiny_neural.localiser_checkpoint("classical-patch", "tiny"))
    assert "localiser" in meta["frozen"] and "neural scene" in meta["frozen"] and "backbone" in meta["frozen"]
    tc = meta["token_cyclegan"]
    assert tc["status"] == "trained" and tc["preset"] == "tiny" and tc["backbone"] == "classical-patch"
    assert tc["steps"] == 20 and tc["grid_shape_hwc"] == [16, 16, 256]
    assert tc["historic_train_images"] == len(scene.historic_train) and tc["target_images"] == len(scene.targets)
    path = tiny_neural.token_cyclegan_checkpoint("classical-patch", "tiny")
    assert tc["checkpoint"] == str(path)

    # trained on historic-train vs target grids only, never a test image; it changes the query tokens
    model, _ = load_checkpoint(path, scene=tiny_neural.name, backbone="classical-patch")
    assert model.image_ids["historic"] == [im.image_id for im in scene.historic_train]
    assert model.image_ids["targets"] == [im.image_id for im in scene.targets]
    assert not {q.image_id for q in scene.test} & set(model.image_ids["historic"])
    from histscene.localise import token_grids

    raw, _ = token_grids(scene, scene.test, "classical-patch")
    adapted = adapt_tokens(model, raw, backbone="classical-patch")
    # G_h->m starts as the identity; 20 tiny steps move the tokens by about 1e-6, but they do move them
    assert adapted.shape == raw.shape and np.isfinite(adapted).all() and not np.array_equal(adapted, raw)

    # a second run reuses the checkpoint and gives the same poses
    again = load_predictions(run_baseline("histrenerf", tiny_neural, out=tmp_path / "b.json", **TINY))
    assert again.metadata["token_cyclegan"]["status"] == "skipped"
    assert again.metadata["localiser_status"] == "skipped"
    assert np.allclose(np.nan_to_num(again.translations), np.nan_to_num(preds.translations))

    # a checkpoint made with another backbone is retrained, saying why
    _edit_checkpoint(path, backbone="xfeat")
    third = load_predictions(run_baseline("histrenerf", tiny_neural, out=tmp_path / "c.json", **TINY))
    status = third.metadata["token_cyclegan"]["status"]
    assert status.startswith("retrained") and "'xfeat'" in status and "'classical-patch'" in status
    assert load_checkpoint(path)[0].backbone == "classical-patch"

    # the same image ids with other pixels (a re-rendered photo): its token grids' digest differs, so it retrains
    ids = load_checkpoint(path)[0].image_ids
    assert len(ids["tokens_sha256"]) == 16
    _edit_checkpoint(path, image_ids={**ids, "tokens_sha256": "0" * 16})
    fourth = load_predictions(run_baseline("histrenerf", tiny_neural, out=tmp_path / "e.json", **TINY))
    status = fourth.metadata["token_cyclegan"]["status"]
    assert status.startswith("retrained") and "other versions of these images" in status
    assert load_checkpoint(path)[0].image_ids["tokens_sha256"] == ids["tokens_sha256"]

    # one made for another scene (a copied scene folder) is refused before anything runs
    _edit_checkpoint(path, scene="elsewhere")
    with pytest.raises(AdaptCheckpointMismatch, match="scene 'elsewhere', not 'demo-tiny'"):
        run_baseline("histrenerf", tiny_neural, out=tmp_path / "d.json", **TINY)
    assert not (tmp_path / "d.json").exists()
    path.unlink()


def test_histrenerf_inerf_refines_the_poses(tiny_neural, tmp_path):
    import torch

    torch.set_num_threads(1)
    out = run_baseline("histrenerf+inerf", tiny_neural, out=tmp_path / "i.json", **TINY, inerf_preset="tiny",
                       inerf_steps=3)  # fmt: skip
    preds = load_predictions(out)
    assert sorted(preds.ids) == _queries(tiny_neural)
    assert (preds.extras["runtime_s"] > 0).all()
    meta = preds.metadata
    assert meta["method"].endswith("+ iNeRF") and meta["token_cyclegan"]["preset"] == "tiny"
    rec = meta["inerf"]
    assert "grey" in rec["compare"] and "assumed" in rec["intrinsics"]
    localised = [q for q, t in zip(preds.ids, preds.translations, strict=True) if np.isfinite(t).all()]
    assert set(rec["per_query"]) == set(localised)
    for r in rec["per_query"].values():
        if r["refined"]:
            assert r["steps"] == 3 and isinstance(r["loss_fell"], bool) and np.isfinite(r["moved_m"])
        else:
            assert "outside the scene box" in r["reason"]


def test_too_few_historic_training_images_says_how_many_are_needed(tiny_neural, tmp_path):
    n = len(Scene.open(tiny_neural.name, tiny_neural.dir.parent).historic_train)
    with pytest.raises(HistsceneError, match=f"needs at least {n + 1} historic training images.*has {n}"):
        run_baseline("histrenerf", tiny_neural, out=tmp_path / "x.json", **TINY,
                     cyclegan_overrides={"min_historic": n + 1})  # fmt: skip
    assert not (tmp_path / "x.json").exists()
    assert not list((tiny_neural.dir / "adapt").glob("token-cyclegan-*-custom-*.pt"))
