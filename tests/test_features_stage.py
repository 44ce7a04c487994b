"""The filter stage end to end on a tiny synthetic scene folder, and the CLI verbs."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from test_features import distractor_image, landmark_image, write_png

from histscene.build import filter_targets as stage
from histscene.config import FilterConfig, Origin, SceneConfig
from histscene.features.truth import selection_quality
from histscene.layout import SceneLayout, read_json, write_parquet


def make_scene(tmp_path, n_hist=5, n_land=8, n_dist=8, bad_hist=0):
    rng = np.random.default_rng(0)
    layout = SceneLayout(tmp_path / "tiny")
    rows = {"historic": [], "contemporary": []}
    truth = []
    specs = [("historic", f"h{k:03d}", landmark_image(rng, grey=True), None) for k in range(n_hist)]
    specs += [("contemporary", f"c{k:03d}", landmark_image(rng), True) for k in range(n_land)]
    specs += [("contemporary", f"c{n_land + k:03d}", distractor_image(rng), False) for k in range(n_dist)]
    for role, sid, img, sees in specs:
        image_id = f"demo-{sid}"
        path = layout.images_dir(role) / f"{image_id}.png"
        write_png(path, img)
        rows[role].append({"image_id": image_id, "role": role, "source": "demo", "source_id": sid,
                           "path": layout.rel(path), "sha256": None})  # fmt: skip
        if sees is not None:
            truth.append({"image_id": image_id, "role": role, "sees_landmark": sees})
    for k in range(bad_hist):
        path = layout.images_dir("historic") / f"demo-bad{k}.png"
        path.write_bytes(b"\x89PNG broken")
        rows["historic"].append({"image_id": f"demo-bad{k}", "role": "historic", "source": "demo",
                                 "source_id": f"bad{k}", "path": layout.rel(path), "sha256": None})  # fmt: skip
    for role, r in rows.items():
        write_parquet(layout.manifest(role), pd.DataFrame(r))
    write_parquet(layout.truth_cameras, pd.DataFrame(truth))
    scene = SceneConfig(name="tiny", origin=Origin(lat=46.5, lon=6.6))
    scene.build.filter = FilterConfig(embedder="classical-global")
    return scene, layout


def test_filter_stage_writes_selection_report_and_figures(tmp_path):
    scene, layout = make_scene(tmp_path, bad_hist=1)
    summary = stage.run(scene=scene, layout=layout)
    sel = pd.read_parquet(layout.targets)
    report = read_json(layout.targets_report)
    assert len(sel) == 16 and set(sel["status"]) == {"ok"}
    assert report["counts"]["historic_unreadable"] == 1 and "demo-bad0" in report["unreadable"]
    # the rule, recomputed from the stored distances
    assert report["threshold"] == pytest.approx(1.5 * report["max_historic_distance"])
    assert (sel["kept"] == (sel["nearest_distance"] <= report["threshold"])).all()
    assert summary["counts"]["kept"] == int(sel["kept"].sum()) and summary["embedder_used"] == "classical-global"
    assert not report["fallback"] and (sel["embedder_used"] == "classical-global").all()
    assert "truth_check" not in report  # the stage never reads demo truth
    check = selection_quality(layout)
    assert check["images"] == 16 and check["sees_landmark"] == 8 and check["kept"] == summary["counts"]["kept"]
    assert check["roc_auc_nearest_distance"] > 0.9 and check["embedder_used"] == "classical-global"
    assert check["tp"] + check["fn"] == 8 and check["tp"] + check["fp"] == check["kept"]
    assert check["fallback"] is False
    for png in (layout.targets_distance_plot, layout.targets_contact_sheet):
        assert png.read_bytes()[:4] == b"\x89PNG"
    # a rerun uses the cache and gives the same selection
    again = stage.filter_targets(scene=scene, layout=layout, alpha=0.5)
    sel2 = pd.read_parquet(layout.targets)
    np.testing.assert_allclose(sel2["nearest_distance"], sel["nearest_distance"])
    assert again["alpha"] == 0.5 and sel2["kept"].sum() <= sel["kept"].sum()


def test_fallback_is_recorded_in_every_output(tmp_path, monkeypatch):
    scene, layout = make_scene(tmp_path, n_hist=3, n_land=2, n_dist=2)
    monkeypatch.setenv("HISTSCENE_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-hub"))
    scene.build.filter = FilterConfig(embedder="clip", options={"clip": {"cache_dir": str(tmp_path / "hub")}})
    report = stage.filter_targets(scene=scene, layout=layout)
    assert report["fallback"] is True and report["embedder_used"] == "classical-global"
    assert report["embedder_requested"] == "clip"
    assert pd.read_parquet(layout.targets)["fallback"].all()
    assert selection_quality(layout)["fallback"] is True


def test_stage_does_not_read_demo_truth(tmp_path):
    scene, layout = make_scene(tmp_path, n_hist=3, n_land=3, n_dist=3)
    stage.run(scene=scene, layout=layout)
    first = pd.read_parquet(layout.targets)
    layout.truth_cameras.unlink()
    stage.filter_targets(scene=scene, layout=layout)
    pd.testing.assert_frame_equal(pd.read_parquet(layout.targets), first)
    assert selection_quality(layout) is None  # no demo truth -> no measurement


def test_selection_quality_by_hand(tmp_path):
    layout = SceneLayout(tmp_path / "s")
    write_parquet(layout.truth_cameras, pd.DataFrame({"image_id": ["a", "b", "c", "d", "h"],
                  "sees_landmark": [True, True, False, False, True]}))  # fmt: skip
    with pytest.raises(FileNotFoundError, match="run the filter stage first"):
        selection_quality(layout)
    sel = pd.DataFrame({"image_id": ["a", "b", "c", "d", "e"], "status": ["ok", "ok", "ok", "ok", "unreadable"],
                        "nearest_distance": [0.1, 0.4, 0.3, 0.5, float("nan")], "kept": [True, False, True, False,
                        False], "embedder_used": "classical-global", "fallback": False})  # fmt: skip
    write_parquet(layout.targets, sel)
    q = selection_quality(layout)
    assert (q["images"], q["sees_landmark"], q["kept"], q["tp"], q["fp"], q["fn"]) == (4, 2, 2, 1, 1, 1)
    assert q["precision"] == pytest.approx(0.5) and q["recall"] == pytest.approx(0.5)
    # -distance: positives -0.1, -0.4; negatives -0.3, -0.5: pairs won 3 of 4
    assert q["roc_auc_nearest_distance"] == pytest.approx(0.75)


def test_too_few_historic_images_is_a_clear_error(tmp_path):
    scene, layout = make_scene(tmp_path, n_hist=1, n_land=2, n_dist=1, bad_hist=2)
    with pytest.raises(ValueError, match="at least 2 readable historic images, found 1"):
        stage.run(scene=scene, layout=layout)
    assert not layout.targets.exists()


def test_cli_verbs(tmp_path, capsys):
    from histscene.cli import main

    scene, layout = make_scene(tmp_path, n_hist=3, n_land=3, n_dist=3)
    toml = tmp_path / "tiny.toml"
    toml.write_text('[scene]\nname = "tiny"\n[scene.origin]\nlat = 46.5\nlon = 6.6\n'
                    '[build.filter]\nembedder = "classical-global"\n')  # fmt: skip
    assert main(["filter-targets", str(toml), "--root", str(tmp_path), "--alpha", "1.2"]) == 0
    out = capsys.readouterr().out
    assert "alpha 1.2" in out and "classical-global" in out
    assert main(["embed", str(toml), "--root", str(tmp_path), "--embedder", "classical-patch"]) == 0
    assert '"embedder_used": "classical-patch"' in capsys.readouterr().out
    for verb in ("filter-targets", "embed"):
        with pytest.raises(SystemExit) as exc:
            main([verb, "--help"])
        assert exc.value.code == 0
