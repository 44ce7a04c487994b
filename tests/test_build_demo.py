"""`histscene build` end to end on the tiny demo, every classical baseline scored on it, resume, own folders."""

import json
import shutil
import sqlite3

import numpy as np
import pandas as pd
import pycolmap
import pytest

from baselines.registry import BASELINES, NEEDS_NEURAL_SCENE, run_baseline
from histscene.build import register as register_stage
from histscene.build.pipeline import STAGES, build, upstream
from histscene.build.run import build_scene
from histscene.config import LearnedConfig, get_scene_config
from histscene.evaluation import evaluate
from histscene.layout import SceneLayout

BUILD_STAGES = ["ingest", "reconstruct", "align", "register", "filter", "validate", "split", "audit"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("root")
    build_scene("demo-tiny", root=root)
    return SceneLayout.of("demo-tiny", root)


def test_every_stage_finished_and_outputs_agree(tiny):
    for stage in BUILD_STAGES:
        marker = json.loads(tiny.stage_marker(stage).read_text())
        assert marker["stage"] == stage and marker["seconds"] >= 0
    audit = json.loads(tiny.audit.read_text())
    # the reconstruction and the registered historic poses agree with the exact truth
    assert audit["contemporary"]["registered_pct"] >= 60
    assert audit["contemporary"]["errors_enu"]["rotation_deg"]["median"] < 1.0
    assert audit["historic"]["registered"] >= 1
    assert audit["historic"]["false_registrations"]["count"] == 0
    assert audit["metric"] is True
    reg = pd.read_parquet(tiny.registration)
    splits = json.loads(tiny.splits.read_text())
    gt = json.loads(tiny.ground_truth("test").read_text())
    registered = sorted(reg.loc[reg.status == "registered", "image_id"])
    # test = registered poses accepted in review (here: the automatic pre-screen's proposals)
    assert set(splits["test"]) <= set(registered) and splits["test"]
    assert "pre-screen" in splits["how"]["test"]
    assert sorted(splits["test"] + splits["train"]) == sorted(reg["image_id"])
    assert sorted(gt["queries"]) == [f"demo-tiny/{i}" for i in splits["test"]]
    assert gt["metric"] and gt["units"] == "m" and "(w, x, y, z)" in gt["pose_convention"]
    # a failure stays a failure: no pose for a failed image
    failed = reg[reg.status != "registered"]
    assert failed[["qw", "tx"]].isna().all().all()
    exact = json.loads(tiny.ground_truth("test-exact").read_text())  # the audit's exact-truth copy of the split
    assert sorted(exact["queries"]) == sorted(gt["queries"]) and exact["split"] == "test-exact"
    stats = json.loads(tiny.stats.read_text())
    assert stats["test"] + stats["train"] == stats["historic"] == 8


@pytest.mark.parametrize("name", sorted(set(BASELINES) - NEEDS_NEURAL_SCENE))  # this build has no neural scene
def test_every_baseline_is_scored(tiny, name, tmp_path):
    pred = run_baseline(name, tiny, out=tmp_path / f"{name}.json")
    summary = evaluate(pred, root=tiny.dir.parent, out_dir=tmp_path / "eval", truth="pipeline")
    assert "demo-tiny" in summary["scenes"] and summary["truth"]["demo-tiny"]["kind"] == "pipeline"
    assert summary["circular"] is (name == "sift_pnp")  # the ground-truth pipeline scored on its own truth
    per_query = pd.read_csv(tmp_path / "eval" / "per_query.csv")
    assert len(per_query) == len(json.loads(tiny.ground_truth("test").read_text())["queries"])
    localised = per_query[per_query.status == "localised"]
    if name == "sift_pnp":
        # the same machinery as the ground truth on the same images: it must find the same poses again
        assert len(localised) == len(per_query)
        assert localised.rotation_error_deg.max() < 0.5 and localised.translation_error.max() < 0.5
    else:  # retrieval always answers, with the pose of a contemporary image
        assert len(localised) == len(per_query)
        assert np.isfinite(localised.translation_error).all()


def test_rerun_skips_finished_stages(tiny):
    cfg = get_scene_config("demo-tiny")
    results = build(cfg, tiny, stages=BUILD_STAGES)
    assert all(r.skipped for r in results)


def test_interrupted_registration_resumes(tiny, tmp_path, monkeypatch):
    layout = SceneLayout(tmp_path / "demo-tiny")
    shutil.copytree(tiny.dir, layout.dir)
    cfg = get_scene_config("demo-tiny")
    build(cfg, layout, stages=BUILD_STAGES, only=["register"], overwrite=True)  # a fresh registration ...
    work = sorted(layout.registration_work.glob("*.json"))
    kept = {p.name: p.read_text() for p in work[:3]}
    for p in work[3:]:
        p.unlink()  # ... of which only three images had finished when the run was stopped
    layout.stage_marker("register").unlink()

    real = register_stage.register_image
    calls = []

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the user presses Ctrl-C during the second remaining image
        return real(*args, **kwargs)

    monkeypatch.setattr(register_stage, "register_image", interrupted)
    with pytest.raises(KeyboardInterrupt):
        build(cfg, layout, stages=BUILD_STAGES)
    assert not layout.stage_marker("register").exists()
    assert len(list(layout.registration_work.glob("*.json"))) == 4  # three kept + one finished before Ctrl-C

    calls.clear()
    monkeypatch.setattr(register_stage, "register_image", lambda *a, **k: (calls.append(1), real(*a, **k))[1])
    results = build(cfg, layout, stages=BUILD_STAGES)
    # the register stage and the ones reading it; the target filter (manifests only) stays done
    later = [s for s in BUILD_STAGES if s == "register" or "register" in upstream(s)]
    assert [r.stage for r in results if not r.skipped] == later and "filter" not in later
    assert len(calls) == 8 - 4  # only the images without a finished result were registered again
    for name, text in kept.items():
        assert (layout.registration_work / name).read_text() == text
    assert len(pd.read_parquet(layout.registration)) == 8
    resumed = pd.read_parquet(layout.registration).drop(columns="seconds")
    pd.testing.assert_frame_equal(resumed, pd.read_parquet(tiny.registration).drop(columns="seconds"))


def _database_rows(path) -> dict:
    con = sqlite3.connect(path)
    try:
        return {
            "images": con.execute("SELECT image_id, name FROM images ORDER BY image_id").fetchall(),
            "keypoints": con.execute("SELECT image_id, data FROM keypoints ORDER BY image_id").fetchall(),
            "geometries": con.execute(
                "SELECT pair_id, rows, data, F FROM two_view_geometries ORDER BY pair_id"
            ).fetchall(),
        }
    finally:
        con.close()


def test_reconstruction_repeats_exactly(tiny, tmp_path):
    """Extracted, matched and mapped again from the images: the same database and the same model."""
    layout = SceneLayout(tmp_path / "demo-tiny")
    shutil.copytree(tiny.dir, layout.dir)
    cfg = get_scene_config("demo-tiny")
    assert not cfg.build.reconstruct.reuse_matches
    build(cfg, layout, stages=BUILD_STAGES, only=["reconstruct"], overwrite=True)
    first, again = _database_rows(tiny.database), _database_rows(layout.database)
    names = pd.read_parquet(tiny.manifest("contemporary"))["path"].tolist()
    assert [name for _, name in first["images"]] == names  # image ids follow the manifest, not the threads
    for table in first:
        assert first[table] == again[table], table
    a, b = pycolmap.Reconstruction(str(tiny.model_dir)), pycolmap.Reconstruction(str(layout.model_dir))
    assert a.num_points3D() == b.num_points3D() > 0
    poses = {im.name: im.cam_from_world().matrix() for im in b.images.values() if im.has_pose}
    assert len(poses) == a.num_reg_images()
    for im in a.images.values():
        if im.has_pose:
            np.testing.assert_allclose(im.cam_from_world().matrix(), poses[im.name], atol=1e-9)


def test_matching_in_several_processes_gives_the_matches_of_one(tiny, tmp_path):
    from histscene.build.sfm_features import match_pairs

    pairs = [tuple(line.split()) for line in tiny.pairs.read_text().splitlines()]
    assert len(pairs) >= 200  # enough for two processes
    found = {}
    for workers in (1, 2):
        db = tmp_path / f"{workers}.db"
        shutil.copy2(tiny.database, db)
        con = sqlite3.connect(db)
        con.execute("DELETE FROM matches")
        con.execute("DELETE FROM two_view_geometries")
        con.commit()
        con.close()
        (tmp_path / str(workers)).mkdir()
        match_pairs(db, pairs, max_ratio=0.8, seed=0, workers=workers, tmp=tmp_path / str(workers))
        found[workers] = _database_rows(db)
    assert len(found[2]["geometries"]) == len(pairs)
    assert found[1] == found[2] == _database_rows(tiny.database)


def test_register_stage_runs_with_learned_features_from_checkpoint_files(tiny, tmp_path):
    """The register stage's learned path end to end (features cached, records, report) on the tiny demo.

    The checkpoints are freshly initialised networks written by the test (no published weights offline): the
    stage loads them, says which weights ran, detects the configured number of keypoints with them, and, since no
    match of such networks survives the epipolar verification, keeps every photo a failure with its reason and no
    pose. (The acceptance rule itself is tested on hand-made PnP results in test_registration.py.)
    """
    import dataclasses

    import torch
    from kornia.feature import ALIKED, LightGlue

    from histscene.build import learned

    torch.manual_seed(0)
    weights = tmp_path / "weights"
    weights.mkdir()
    torch.save(ALIKED(model_name="aliked-n16").state_dict(), weights / learned.WEIGHT_FILES["extractor"])
    torch.save(LightGlue(features=None, input_dim=128).state_dict(), weights / learned.WEIGHT_FILES["matcher"])
    layout = SceneLayout(tmp_path / "demo-tiny")
    shutil.copytree(tiny.dir, layout.dir)
    cfg = get_scene_config("demo-tiny")
    cfg.build.register = dataclasses.replace(
        cfg.build.register, features="aliked-lightglue",
        learned=LearnedConfig(weights_dir=str(weights), max_keypoints=256, max_side=320, top_k=3, device="cpu"),
    )  # fmt: skip
    summary = register_stage.run(scene=cfg, layout=layout, overwrite=True)
    assert summary["features"] == "aliked-lightglue" and summary["historic"] == 8
    assert {w["published"] for w in summary["learned_weights"].values()} == {False}
    assert len(list(layout.learned_features.glob("*.npz"))) >= 20  # the posed contemporary frames, cached
    table = pd.read_parquet(layout.registration)
    assert len(table) == 8 and (table.num_features == 256).all()  # the checkpoint's ALIKED, at learned_max_keypoints
    assert all(json.loads(p)["method"].startswith("ALIKED + LightGlue") for p in table.provenance)
    assert (summary["registered"], summary["failed"]) == (0, 8) and (table.status == "failed").all()
    assert table.failure_reason.str.contains("2D-3D correspondences").all()
    assert table[["qw", "qx", "qy", "qz", "tx", "ty", "tz"]].isna().all().all()
    # a model whose tracks are learned features of other settings, or SIFT registration on such a model: refused
    report = json.loads(layout.reconstruct_report.read_text())
    report.update(features="aliked-lightglue", learned_matching={"features_tag": "aliked-n16/4096/1600"})
    layout.reconstruct_report.write_text(json.dumps(report))
    with pytest.raises(ValueError, match="tracks are learned features 'aliked-n16/4096/1600'"):
        register_stage.run(scene=cfg, layout=layout, overwrite=True)
    cfg.build.register = dataclasses.replace(cfg.build.register, features="sift")
    with pytest.raises(ValueError, match="reconstructed with learned features"):
        register_stage.run(scene=cfg, layout=layout, overwrite=True)


def test_the_default_features_run_the_published_weights_and_repeat_exactly(tiny, tmp_path, published_weights):
    """``features = "auto"`` with the published ALIKED + LightGlue checkpoints installed: the register stage runs
    SIFT, then the learned features for the photos SIFT leaves, says so, and a rerun gives the same table."""
    import dataclasses

    layout = SceneLayout(tmp_path / "demo-tiny")
    shutil.copytree(tiny.dir, layout.dir)
    cfg = get_scene_config("demo-tiny")
    assert cfg.build.register.features == "auto"
    learned = LearnedConfig(weights_dir=str(published_weights), max_keypoints=512, max_side=480, top_k=3)
    cfg.build.register = dataclasses.replace(cfg.build.register, learned=learned)
    tables = []
    for _ in range(2):
        summary = register_stage.run(scene=cfg, layout=layout, overwrite=True)
        tables.append(pd.read_parquet(layout.registration).drop(columns=["seconds", "extract_seconds"],
                                                                 errors="ignore"))  # fmt: skip
    assert summary["features"] == "sift+aliked-lightglue"
    choice = summary["features_choice"]
    assert choice["requested_register"] == "auto" and choice["weights_installed"] and not choice["warning"]
    assert {w["published"] for w in summary["learned_weights"].values()} == {True}
    sift_registered = json.loads(tiny.registration_report.read_text())["registered"]
    assert summary["registered"] >= sift_registered
    assert set(summary["registered_by_features"]) <= {"sift", "aliked-lightglue"}
    pd.testing.assert_frame_equal(tables[0], tables[1])  # the same poses, counts and reasons on a rerun


def test_without_weights_the_default_runs_sift_and_every_report_says_so(tiny):
    """The module's build ran with no weights installed (the tests' empty weights folder): SIFT ran, warned."""
    for report in (tiny.registration_report, tiny.reconstruct_report):
        choice = json.loads(report.read_text())["features_choice"]
        assert choice["requested_register"] == "auto" and not choice["weights_installed"]
        assert "histscene weights" in choice["warning"]
    assert json.loads(tiny.registration_report.read_text())["features"] == "sift"
    assert json.loads(tiny.reconstruct_report.read_text())["features"] == "sift"


def _own_folders(tiny, tmp_path, with_gps):
    c, h = tmp_path / "c", tmp_path / "h"
    shutil.copytree(tiny.images_dir("contemporary"), c)
    shutil.copytree(tiny.images_dir("historic"), h)
    gps = None
    if with_gps:
        m = pd.read_parquet(tiny.manifest("contemporary"))
        gps = tmp_path / "gps.csv"
        pd.DataFrame({"image": m["path"].map(lambda p: p.split("/")[-1]), "lat": m["lat"], "lon": m["lon"]}).to_csv(
            gps, index=False
        )
    return c, h, gps


@pytest.mark.parametrize("with_gps", [False, True])
def test_own_folders_with_and_without_gps(tiny, tmp_path, with_gps):
    c, h, gps = _own_folders(tiny, tmp_path, with_gps)
    root = tmp_path / "root"
    build_scene("mine", root=root, contemporary=c, historic=h, gps=gps)
    layout = SceneLayout.of("mine", root)
    alignment = json.loads(layout.alignment.read_text())
    gt = json.loads(layout.ground_truth("test").read_text())
    assert alignment["metric"] is with_gps
    assert gt["metric"] is with_gps
    assert gt["units"] == ("m" if with_gps else "model units")
    assert not layout.audit.exists() or "skipped" in json.loads(layout.audit.read_text())
    if with_gps:
        # the ENU origin is the mean GPS position; the scale is metric (camera spacing of a few metres)
        s = alignment["scale_m_per_model_unit"]
        assert np.isfinite(s) and s > 0
        assert alignment["residual_horizontal_m"]["median"] < 8.0
    # a second build of the same name reuses the saved config without the folder arguments
    results = build_scene("mine", root=root)
    assert set(results) == set(BUILD_STAGES)


def test_stage_registry_is_complete():
    import importlib

    for name, module in STAGES.items():
        assert callable(importlib.import_module(module).run), name


def _joint_copy(tiny, tmp_path, published_weights, features: str):
    """A copy of the tiny demo and its config with the learned features (``features``) and a joint step sized
    for 8 photos: (layout, config, the joint settings)."""
    import dataclasses

    from histscene.config import JointConfig

    layout = SceneLayout(tmp_path / "demo-tiny")
    shutil.copytree(tiny.dir, layout.dir)
    cfg = get_scene_config("demo-tiny")
    learned = LearnedConfig(weights_dir=str(published_weights), max_keypoints=512, max_side=480, top_k=3)
    joint = JointConfig(enabled=True, min_pair_inliers=15, mapper_init_min_inliers=30, min_cross_inliers=12)
    cfg.build.register = dataclasses.replace(cfg.build.register, features=features, learned=learned, joint=joint)
    return layout, cfg, joint


def test_joint_registration_on_the_learned_features(tiny, tmp_path, published_weights):
    """``[build.register.joint]`` with the learned features: the historic photos matched by LightGlue, their
    cross-temporal correspondences into each photo's triangulated points; a change of the joint settings alone
    reuses every photo's own record; no joint pose is falsely registered against the demo's exact truth."""
    import dataclasses

    from histscene.geometry import Pose, rotation_angle_deg

    layout, cfg, joint = _joint_copy(tiny, tmp_path, published_weights, "aliked-lightglue")
    register_stage.run(scene=cfg, layout=layout, overwrite=True)
    saved = sorted(p.name for p in layout.registration_work.glob("*.learned.npz"))
    assert len(saved) == 8  # every photo's learned features and correspondences, kept for the joint step
    report = json.loads(layout.registration_joint.read_text())
    assert report["features"] == "aliked-lightglue" and report["photos_with_features"] == 8
    assert report["matched_pairs"] <= report["candidate_pairs"]
    stamps = {p.name: p.stat().st_mtime_ns for p in layout.registration_work.glob("*.json")}
    # only the joint settings change: the photos' own records are reused, the joint step runs again
    cfg.build.register = dataclasses.replace(
        cfg.build.register, joint=dataclasses.replace(joint, combine="fill+better")
    )
    summary = register_stage.run(scene=cfg, layout=layout)
    assert {p.name: p.stat().st_mtime_ns for p in layout.registration_work.glob("*.json")} == stamps
    assert json.loads(layout.registration_joint.read_text())["combine"] == "fill+better"
    table = pd.read_parquet(layout.registration)
    truth = pd.read_parquet(layout.truth_cameras).set_index("image_id")
    for row in table[table.status == "registered"].itertuples():
        est = Pose.from_qt([row.qw, row.qx, row.qy, row.qz], [row.tx, row.ty, row.tz])
        t = truth.loc[row.image_id]
        true = Pose.from_qt([t.qw, t.qx, t.qy, t.qz], [t.tx, t.ty, t.tz])
        assert rotation_angle_deg(est.rotation, true.rotation) < 5.0, row.image_id
        assert np.linalg.norm(est.centre - true.centre) < 2.0, row.image_id
    assert summary["jointly"] == sum(json.loads(p)["reached"] == "jointly" for p in table.provenance)


def test_joint_registration_leaves_out_what_sift_registered_unless_bridges(tiny, tmp_path, published_weights):
    """With SIFT first and learned where it fails, the learned joint step takes the photos the learned path saw;
    the photos SIFT registered alone (no learned cross-temporal observations) are left out, or take part as
    bridges with ``joint.bridges`` (their own records reused)."""
    import dataclasses

    layout, cfg, joint = _joint_copy(tiny, tmp_path, published_weights, "sift+aliked-lightglue")
    register_stage.run(scene=cfg, layout=layout, overwrite=True)
    work = layout.registration_work
    records = {p.stem: json.loads(p.read_text()) for p in work.glob("*.json")}
    by_sift = sorted(i for i, r in records.items() if r["features"] == "sift" and r["status"] == "registered")
    learned_seen = sorted(p.name.removesuffix(".learned.npz") for p in work.glob("*.learned.npz"))
    assert by_sift and sorted(set(records) - set(by_sift)) == learned_seen
    report = json.loads(layout.registration_joint.read_text())
    assert report["sift_registered"] == {"bridges": False, "left_out": by_sift}
    assert report["photos_with_features"] == len(learned_seen)
    stamps = {p.name: p.stat().st_mtime_ns for p in work.glob("*.json")}
    cfg.build.register = dataclasses.replace(cfg.build.register, joint=dataclasses.replace(joint, bridges=True))
    register_stage.run(scene=cfg, layout=layout)
    assert {p.name: p.stat().st_mtime_ns for p in work.glob("*.json")} == stamps
    report = json.loads(layout.registration_joint.read_text())
    assert report["sift_registered"] == {"bridges": True, "left_out": []}
    assert report["photos_with_features"] == len(records)


def test_joint_registration_runs_on_the_learned_features_only_by_default(tiny, tmp_path):
    """On by default, the joint step runs where the learned features do: on SIFT alone it is skipped unless
    ``joint.sift_path``, and an earlier run's joint report is removed (it would not describe this run)."""
    import dataclasses

    layout = SceneLayout(tmp_path / "demo-tiny")
    shutil.copytree(tiny.dir, layout.dir)
    cfg = get_scene_config("demo-tiny")
    assert cfg.build.register.joint.enabled and not cfg.build.register.joint.sift_path
    cfg.build.register = dataclasses.replace(cfg.build.register, features="sift")
    layout.registration_joint.parent.mkdir(parents=True, exist_ok=True)
    layout.registration_joint.write_text('{"features": "aliked-lightglue"}')
    summary = register_stage.run(scene=cfg, layout=layout, overwrite=True)
    assert not layout.registration_joint.exists() and summary["jointly"] == 0
