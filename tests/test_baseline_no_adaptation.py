"""The no-adaptation reference submission on the tiny demo (reduced localiser preset)."""

import json
import shutil

import numpy as np
import pandas as pd
import pytest

from baselines.registry import BASELINES, NEEDS_NEURAL_SCENE, run_baseline
from histscene.evaluation import evaluate, load_predictions
from histscene.layout import SceneLayout

pytestmark = pytest.mark.slow


def test_no_adaptation_writes_scored_predictions(tiny_neural, tmp_path):
    assert "no_adaptation" in BASELINES and "no_adaptation" in NEEDS_NEURAL_SCENE
    out = run_baseline("no_adaptation", tiny_neural, out=tmp_path / "na.json", preset="tiny")
    preds = load_predictions(out)
    queries = json.loads(tiny_neural.ground_truth("test").read_text())["queries"]
    assert sorted(preds.ids) == sorted(queries)
    assert np.isfinite(preds.extras["runtime_s"]).all() and (preds.extras["runtime_s"] > 0).all()
    assert preds.metadata["backbone"]["embedder_used"] == "classical-patch"
    assert preds.metadata["localiser_preset"] == "tiny"
    summary = evaluate(out, root=tiny_neural.dir.parent, out_dir=tmp_path / "eval")
    assert "demo-tiny" in summary["scenes"]
    per_query = pd.read_csv(tmp_path / "eval" / "per_query.csv")
    assert len(per_query) == len(queries)
    # a second run reuses the trained localiser and gives the same poses
    again = load_predictions(run_baseline("no_adaptation", tiny_neural, out=tmp_path / "b.json", preset="tiny"))
    assert again.metadata["localiser_status"] == "skipped"
    assert np.allclose(np.nan_to_num(again.translations), np.nan_to_num(preds.translations))


def test_no_adaptation_without_a_ray_cache_names_the_command(tiny_neural, tmp_path):
    layout = SceneLayout(tmp_path / "demo-tiny")
    shutil.copytree(tiny_neural.dir, layout.dir, ignore=shutil.ignore_patterns("neural", "localiser"))
    with pytest.raises(FileNotFoundError, match="histscene neural"):
        run_baseline("no_adaptation", layout, out=tmp_path / "x.json", preset="tiny")
    assert not (tmp_path / "x.json").exists()
