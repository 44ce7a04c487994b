"""The pixel-space baselines (cyclegan, cut, unit, munit) and the +inerf rows on the tiny demo with its neural
scene: reduced presets (a few translator training steps, a few iNeRF steps)."""

import json
import shutil

import numpy as np
import pytest

from baselines.registry import BASELINES, NEEDS_NEURAL_SCENE, PIXEL_BASELINES, run_baseline
from histscene.evaluation import load_predictions
from histscene.layout import SceneLayout

pytestmark = pytest.mark.slow

# histrenerf: its own file
ROWS = [*PIXEL_BASELINES, "resample", *(f"{n}+inerf" for n in ("no_adaptation", *PIXEL_BASELINES))]
TINY = {"preset": "tiny", "translator_preset": "tiny"}
INERF = {"inerf_preset": "tiny", "inerf_steps": 3}


def _options(name):
    opts = dict(TINY) if not name.startswith("no_adaptation") else {"preset": "tiny"}
    return {**opts, **(INERF if name.endswith("+inerf") else {})}


def test_rows_are_registered():
    assert set(PIXEL_BASELINES) == {"cyclegan", "cut", "unit", "munit"}
    assert {f"{n}+inerf" for n in ("no_adaptation", *PIXEL_BASELINES)} <= set(BASELINES)
    assert set(ROWS) <= NEEDS_NEURAL_SCENE


@pytest.mark.parametrize("name", ROWS)
def test_pixel_and_inerf_rows_write_predictions(tiny_neural, tmp_path, name):
    import torch

    torch.set_num_threads(1)
    out = run_baseline(name, tiny_neural, out=tmp_path / f"{name}.json", **_options(name))
    preds = load_predictions(out)
    queries = json.loads(tiny_neural.ground_truth("test").read_text())["queries"]
    assert sorted(preds.ids) == sorted(queries)
    assert np.isfinite(preds.extras["runtime_s"]).all() and (preds.extras["runtime_s"] > 0).all()
    meta = preds.metadata
    model = name.split("+")[0]
    if model in PIXEL_BASELINES:
        assert meta["translator"]["model"] == model and meta["translator"]["preset"] == "tiny"
        saved = sorted((tiny_neural.dir / meta["translated_images"]).glob("*.png"))
        assert len(saved) == len(queries)
        if model == "munit":
            assert "not sampled" in meta["translator"]["style"]
    if name == "resample":  # the control: the translators' scale, no model
        from histscene.adapt.pixel import get_preset

        assert meta["resampled"]["short_side_px"] == get_preset("cyclegan", "tiny").size and "translator" not in meta
        assert not list((tiny_neural.dir / "adapt").glob("resample*"))
    if name.endswith("+inerf"):
        rec = meta["inerf"]
        assert "grey" in rec["compare"] and "assumed" in rec["intrinsics"]
        localised = [q for q, t in zip(preds.ids, preds.translations, strict=True) if np.isfinite(t).all()]
        assert set(rec["per_query"]) == set(localised)
        for r in rec["per_query"].values():
            if r["refined"]:
                assert isinstance(r["loss_fell"], bool) and np.isfinite(r["moved_m"]) and np.isfinite(r["moved_deg"])
                assert r["steps"] == 3
            else:
                assert "outside the scene box" in r["reason"]


def test_pixel_row_without_a_neural_scene_names_the_command(tiny_neural, tmp_path):
    layout = SceneLayout(tmp_path / "demo-tiny")
    shutil.copytree(tiny_neural.dir, layout.dir, ignore=shutil.ignore_patterns("neural", "localiser", "adapt"))
    for name in ("cyclegan", "no_adaptation+inerf"):
        with pytest.raises(FileNotFoundError, match="histscene neural demo-tiny"):
            run_baseline(name, layout, out=tmp_path / "x.json", **_options(name))
    assert not (tmp_path / "x.json").exists() and not (layout.dir / "adapt").exists()
