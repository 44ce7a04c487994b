"""Evaluator metrics, scoring, convention guard, leaderboard and converters on small synthetic scenes."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from histscene.cli import main
from histscene.evaluation import evaluate, format_summary, load_predictions, write_predictions
from histscene.evaluation import metrics as M
from histscene.evaluation.convert import convert
from histscene.evaluation.leaderboard import build_leaderboard
from histscene.geometry import Pose, look_at_cam_from_world, quat_wxyz_to_matrix


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


def make_scene(root, name="demo", n=12, metric=True, seed=0, split="test"):
    """Write gt/<split>.json for a synthetic scene; return {query_id: Pose}."""
    rng = np.random.default_rng(seed)
    poses, queries = {}, {}
    for k in range(n):
        centre = rng.normal(0, 15, 3) + [0, 0, 2]
        pose = look_at_cam_from_world(centre, [0, 0, 5] + rng.normal(0, 1, 3))
        qid = f"{name}/{name}-h{k:03d}"
        poses[qid] = pose
        queries[qid] = {
            "qvec_wxyz": list(pose.qvec_wxyz),
            "tvec": list(pose.translation),
            "camera": {"model": "SIMPLE_PINHOLE", "width": 64, "height": 48, "params": [50, 32, 24]},
        }
    gt = {
        "format": "histscene-gt/1",
        "scene": name,
        "dataset_version": "test-1",
        "split": split,
        "frame": "ENU",
        "metric": metric,
        "units": "m" if metric else "model units",
        "pose_convention": "cam_from_world, OpenCV axes, quaternion (w, x, y, z)",
        "queries": queries,
    }
    (root / name / "gt").mkdir(parents=True, exist_ok=True)
    (root / name / "gt" / f"{split}.json").write_text(json.dumps(gt))
    return poses


def perturb(pose: Pose, d_centre, rot_deg: float) -> Pose:
    """Move the centre by d_centre (world) and rotate the camera by rot_deg about its own z axis."""
    return Pose.from_centre(rot_z(rot_deg) @ pose.rotation, pose.centre + np.asarray(d_centre, float))


# --------------------------------------------------------------------------- metrics (hand-computed)


def test_translation_error_is_centre_distance_not_tvec_distance():
    r = np.stack([np.eye(3), rot_z(90)])
    t = np.array([[0, 0, 0], [1.0, 0, 0]])
    c = M.camera_centres(r, t)
    # R = rot_z(90), t = (1,0,0): C = -R^T t = -(0,-1,0)... R^T (1,0,0) = (0,-1,0) -> C = (0, 1, 0)
    np.testing.assert_allclose(c, [[0, 0, 0], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(M.translation_errors(c, [[3, 4, 0], [0, 1, 2]]), [5.0, 2.0])


def test_rotation_error_hand_values():
    gt = np.stack([np.eye(3)] * 4)
    pred = np.stack([np.eye(3), rot_z(30), rot_z(-90), rot_z(180)])
    np.testing.assert_allclose(M.rotation_errors_deg(gt, pred), [0, 30, 90, 180], atol=1e-6)


def test_recall_counts_nan_as_miss_and_is_inclusive():
    e = np.array([0.5, 1.0, 3.0, np.nan])
    np.testing.assert_allclose(M.recall_at(e, [0.5, 1.0, 10.0]), [0.25, 0.5, 0.75])
    np.testing.assert_allclose(M.recall_at(e, [0.5], inclusive=False), [0.0])
    j = M.joint_recall_at(np.array([0.2, 0.2, 4.0, np.nan]), np.array([1.0, 6.0, 1.0, 0.0]), [(0.25, 2), (5, 10)])
    np.testing.assert_allclose(j, [0.25, 0.75])


def test_score_errors_means_over_localised_and_coverage():
    s = M.score_errors(np.array([1.0, 3.0, np.nan, np.nan]), np.array([10.0, 20.0, np.nan, np.nan]))
    assert s["mte"] == pytest.approx(2.0) and s["mae_deg"] == pytest.approx(15.0)
    assert s["coverage"] == pytest.approx(0.5) and s["queries"] == 4 and s["localised"] == 2
    assert s["recall_rotation"][0] == 0.0 and s["recall_rotation"][1] == pytest.approx(0.25)  # 10° <= 15°
    lo, hi = s["ci95"]["mte"]
    assert 1.0 <= lo <= 2.0 <= hi <= 3.0
    for lo, hi in s["ci95"]["recall_rotation"]:
        assert 0.0 <= lo <= hi <= 1.0


def test_bootstrap_is_seeded():
    rng = np.random.default_rng(3)
    t, r = rng.exponential(2, 20), rng.exponential(20, 20)
    assert M.score_errors(t, r)["ci95"] == M.score_errors(t, r)["ci95"]


def test_errors_invariant_under_rigid_motion_of_both():
    rng = np.random.default_rng(5)
    n = 30
    q = rng.normal(size=(n, 4))
    r_gt = quat_wxyz_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))
    c_gt = rng.normal(0, 10, (n, 3))
    q2 = q + rng.normal(0, 0.2, (n, 4))
    r_pr = quat_wxyz_to_matrix(q2 / np.linalg.norm(q2, axis=1, keepdims=True))
    c_pr = c_gt + rng.normal(0, 1, (n, 3))
    rq = rng.normal(size=4)
    a = quat_wxyz_to_matrix(rq / np.linalg.norm(rq))  # world motion x' = A x + b
    b = rng.normal(0, 50, 3)
    te0, re0 = M.translation_errors(c_gt, c_pr), M.rotation_errors_deg(r_gt, r_pr)
    # a camera's cam_from_world' = R A^T; its centre moves with the world
    te1 = M.translation_errors(c_gt @ a.T + b, c_pr @ a.T + b)
    re1 = M.rotation_errors_deg(r_gt @ a.T, r_pr @ a.T)
    np.testing.assert_allclose(te0, te1, atol=1e-9)
    np.testing.assert_allclose(re0, re1, atol=1e-6)


# --------------------------------------------------------------------------- evaluate


def test_evaluate_hand_computed_scene(tmp_path):
    gt = make_scene(tmp_path / "root", n=4)
    ids = sorted(gt)
    preds = {
        ids[0]: perturb(gt[ids[0]], [0.3, 0, 0], 1.0),
        ids[1]: perturb(gt[ids[1]], [0, 3.0, 0], 20.0),
        ids[2]: None,
    }  # ids[3] missing
    write_predictions(tmp_path / "p.json", "m", preds)
    s = evaluate(tmp_path / "p.json", root=tmp_path / "root", out_dir=tmp_path / "out")
    d = s["scenes"]["demo"]
    assert d["queries"] == 4 and d["localised"] == 2 and d["failed"] == 1 and d["missing"] == 1
    assert d["mte"] == pytest.approx(1.65) and d["mae_deg"] == pytest.approx(10.5)
    assert d["median_te"] == pytest.approx(1.65)
    assert d["recall_rotation"] == pytest.approx([0.25, 0.25, 0.5, 0.5, 0.5, 0.5])
    assert d["recall_translation"] == pytest.approx([0.25, 0.25, 0.25, 0.5, 0.5, 0.5, 0.5])
    assert d["recall_joint"] == pytest.approx([0.0, 0.25, 0.25])
    assert s["pooled"]["mte"] == pytest.approx(1.65) and s["convention_warnings"] == []
    saved = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert saved["evaluator_version"] and saved["dataset_versions"] == {"demo": "test-1"}
    pq = pd.read_csv(tmp_path / "out" / saved["per_query"])
    assert sorted(pq["status"]) == ["failed", "localised", "localised", "missing"]
    assert "demo" in format_summary(s)


def test_pooling_is_micro_and_nonmetric_scene_says_model_units(tmp_path):
    root = tmp_path / "root"
    a = make_scene(root, "alpha", n=2, seed=1)
    b = make_scene(root, "beta", n=4, metric=False, seed=2)
    preds = {q: perturb(p, [1.0, 0, 0], 10.0) for q, p in a.items()}
    preds.update({q: perturb(p, [0, 0, 2.0], 40.0) for q, p in b.items()})
    write_predictions(tmp_path / "p.json", "m", preds)
    s = evaluate(tmp_path / "p.json", root=root)
    assert s["scenes"]["beta"]["translation_units"] == "model units" and not s["scenes"]["beta"]["metric"]
    assert s["pooled"]["mae_deg"] == pytest.approx((2 * 10 + 4 * 40) / 6)  # each query weighs the same
    assert s["pooled"]["mte"] == pytest.approx(1.0) and s["pooled"]["translation_scenes"] == ["alpha"]
    text = format_summary(s)
    assert "model units" in text and "non-metric" in text
    only = evaluate(tmp_path / "p.json", root=root, scene="alpha")
    assert list(only["scenes"]) == ["alpha"] and only["counts"]["ignored_other_scenes"] == 4


@pytest.mark.parametrize("mistake", ["inverted", "xyzw"])
def test_convention_guard_flags_but_does_not_fix(tmp_path, mistake):
    gt = make_scene(tmp_path / "root", n=10)
    doc = {"format": "histscene-predictions/1", "method": mistake, "predictions": {}}
    for qid, pose in gt.items():
        noisy = perturb(pose, [0.2, 0.1, 0], 2.0)
        if mistake == "inverted":
            inv = noisy.inverse()  # world_from_cam
            entry = {"qvec_wxyz": list(inv.qvec_wxyz), "tvec": list(inv.translation)}
        else:
            w, x, y, z = noisy.qvec_wxyz
            entry = {"qvec_wxyz": [x, y, z, w], "tvec": list(noisy.translation)}
        doc["predictions"][qid] = entry
    (tmp_path / "p.json").write_text(json.dumps(doc))
    s = evaluate(tmp_path / "p.json", root=tmp_path / "root")
    assert len(s["convention_warnings"]) == 1
    expected = "inverted" if mistake == "inverted" else "(x, y, z, w)"
    assert expected in s["convention_warnings"][0] and "CONVENTION WARNING" in format_summary(s)
    assert s["scenes"]["demo"]["mae_deg"] > 10  # scored as submitted, not silently fixed


def test_convention_guard_quiet_on_correct_poses(tmp_path):
    gt = make_scene(tmp_path / "root", n=10)
    write_predictions(tmp_path / "p.json", "ok", {q: perturb(p, [2, 0, 0], 30) for q, p in gt.items()})
    assert evaluate(tmp_path / "p.json", root=tmp_path / "root")["convention_warnings"] == []


def test_rotation_matrix_entries_score_like_quaternions(tmp_path):
    gt = make_scene(tmp_path / "root", n=5)
    preds = {q: perturb(p, [0, 1, 0], 5) for q, p in gt.items()}
    write_predictions(tmp_path / "q.json", "q", preds)
    doc = {
        "format": "histscene-predictions/1",
        "method": "m",
        "predictions": {
            q: {"rotation_matrix": p.rotation.tolist(), "tvec": list(p.translation)} for q, p in preds.items()
        },
    }
    (tmp_path / "m.json").write_text(json.dumps(doc))
    a = evaluate(tmp_path / "q.json", root=tmp_path / "root")["scenes"]["demo"]
    b = evaluate(tmp_path / "m.json", root=tmp_path / "root")["scenes"]["demo"]
    assert a["mte"] == pytest.approx(b["mte"]) and a["mae_deg"] == pytest.approx(b["mae_deg"], abs=1e-5)


# --------------------------------------------------------------------------- leaderboard


def test_leaderboard_files_and_bold_best(tmp_path):
    gt = make_scene(tmp_path / "root", n=6)
    for name, shift, deg in (("good", 0.5, 3), ("bad", 5.0, 50)):
        write_predictions(tmp_path / f"{name}.json", name, {q: perturb(p, [shift, 0, 0], deg) for q, p in gt.items()})
        evaluate(tmp_path / f"{name}.json", root=tmp_path / "root", out_dir=tmp_path / name)
    res = build_leaderboard([tmp_path / "good/summary.json", tmp_path / "bad/summary.json"], tmp_path / "lb")
    for f in (
        "README.md",
        "table2_mte_mae.tex",
        "table4_recall.tex",
        "results.csv",
        "index.html",
        "plots/cumulative_demo.png",
        "plots/cumulative_demo.svg",
    ):
        assert f in res["files"] and (tmp_path / "lb" / f).stat().st_size > 0
    md = (tmp_path / "lb/README.md").read_text()
    assert "**0.500**" in md and "**3.0**" in md and "5.000" in md
    t2 = (tmp_path / "lb/table2_mte_mae.tex").read_text()
    assert "\\textbf{0.500}" in t2 and "\\textbf{5.000}" not in t2
    t4 = (tmp_path / "lb/table4_recall.tex").read_text()
    assert "\\newcommand{\\heatcell}" in t4 or "\\providecommand{\\heatcell}" in t4
    assert "\\heatcell{100.0}" in t4
    csv = pd.read_csv(tmp_path / "lb/results.csv")
    assert set(csv["scene"]) == {"demo", "pooled"} and len(csv) == 4
    with pytest.raises(ValueError, match="already given"):
        build_leaderboard([tmp_path / "good/summary.json"] * 2, tmp_path / "lb2")


# --------------------------------------------------------------------------- converters


def _pose_lines(gt):
    return [(q.split("/")[1], p.qvec_wxyz, p.translation) for q, p in gt.items()]


def test_convert_ltl_colmap_kapture_round_trip(tmp_path):
    gt = make_scene(tmp_path / "root", n=3)
    rows = _pose_lines(gt)
    (tmp_path / "ltl.txt").write_text(
        "".join(f"query/{n}.jpg {' '.join(map(str, q))} {' '.join(map(str, t))}\n" for n, q, t in rows)
    )
    (tmp_path / "images.txt").write_text(
        "# Image list\n"
        + "".join(
            f"{i + 1} {' '.join(map(str, q))} {' '.join(map(str, t))} 1 {n}.png\n1.0 2.0 -1\n"
            for i, (n, q, t) in enumerate(rows)
        )
    )
    (tmp_path / "traj.txt").write_text(
        "# timestamp, device_id, qw, qx, qy, qz, tx, ty, tz\n"
        + "".join(
            f"{i}, cam0, {', '.join(map(str, q))}, {', '.join(map(str, t))}\n" for i, (n, q, t) in enumerate(rows)
        )
    )
    (tmp_path / "records.txt").write_text("".join(f"{i}, cam0, images/{n}.jpg\n" for i, (n, _, _) in enumerate(rows)))
    for fmt, src, extra in (
        ("ltl", "ltl.txt", {}),
        ("colmap", "images.txt", {}),
        ("kapture", "traj.txt", {"records": tmp_path / "records.txt"}),
    ):
        res = convert(tmp_path / src, fmt=fmt, scene="demo", method=fmt, out=tmp_path / f"{fmt}.json", **extra)
        assert res["entries"] == 3
        s = evaluate(tmp_path / f"{fmt}.json", root=tmp_path / "root")["scenes"]["demo"]
        assert s["mte"] == pytest.approx(0, abs=1e-6) and s["coverage"] == 1.0
    assert load_predictions(tmp_path / "ltl.json").metadata["converted_from"]["format"] == "ltl"


def test_convert_rejects_bad_lines(tmp_path):
    (tmp_path / "bad.txt").write_text("a 1 0 0\n")
    with pytest.raises(ValueError, match="8 fields"):
        convert(tmp_path / "bad.txt", fmt="ltl", scene="demo", method="m", out=tmp_path / "o.json")
    (tmp_path / "nn.txt").write_text("a 2 0 0 0 1 2 3\n")
    with pytest.raises(ValueError, match="norm"):
        convert(tmp_path / "nn.txt", fmt="ltl", scene="demo", method="m", out=tmp_path / "o.json")


# --------------------------------------------------------------------------- CLI


@pytest.mark.parametrize("verb", ["eval", "leaderboard", "convert"])
def test_cli_help(verb, capsys):
    with pytest.raises(SystemExit) as exc:
        main([verb, "--help"])
    assert exc.value.code == 0 and verb in capsys.readouterr().out


def test_cli_eval_and_error_exit_code(tmp_path, capsys):
    gt = make_scene(tmp_path / "root", n=3)
    write_predictions(tmp_path / "p.json", "m", dict.fromkeys(gt))
    assert main(["eval", str(tmp_path / "p.json"), "--root", str(tmp_path / "root"), "--out", str(tmp_path / "o")]) == 0
    assert (tmp_path / "o/summary.json").is_file()
    (tmp_path / "bad.json").write_text("{")
    assert main(["eval", str(tmp_path / "bad.json"), "--root", str(tmp_path / "root")]) == 2
    assert "not valid JSON" in capsys.readouterr().err
