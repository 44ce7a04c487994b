"""Ground truth with σ: judged-query counts, bad σ / tier, exact vs pipeline truth, the circular mark."""

from __future__ import annotations

import json
import re

import numpy as np
import pandas as pd
import pytest
from test_evaluation import make_scene, perturb

from histscene.cli import main
from histscene.evaluation import PredictionsError, evaluate, format_summary, write_predictions
from histscene.evaluation import metrics as M
from histscene.evaluation.leaderboard import build_leaderboard


def set_gt(root, scene="demo", split="test", **per_query):
    """Add fields to the queries of gt/<split>.json: field -> list (one value per sorted query; ... = leave)."""
    path = root / scene / "gt" / f"{split}.json"
    doc = json.loads(path.read_text())
    for field, values in per_query.items():
        for qid, v in zip(sorted(doc["queries"]), values, strict=True):
            if v is not ...:
                doc["queries"][qid][field] = v
    path.write_text(json.dumps(doc))
    return path


# --------------------------------------------------------------------------- judged counts, hand-made


def test_judged_counts_and_recalls_on_hand_made_sigma(tmp_path):
    root = tmp_path / "root"
    gt = make_scene(root, n=5)
    ids = sorted(gt)
    # centre σ (m): 0 -> judged everywhere; 0.2 -> 3σ = 0.6, judged from 1 m; 1.0 -> from 4 m; absent; 4.0 -> none
    set_gt(root, sigma_center_m=[0.0, 0.2, 1.0, ..., 4.0], sigma_rotation_deg=[0.0, 2.0, 10.0, ..., 40.0])
    set_gt(root, tier=["exact", "exact", "coarse", ..., "coarse"])
    preds = {
        ids[0]: perturb(gt[ids[0]], [0.3, 0, 0], 1.0),  # within 0.5 m and 5°
        ids[1]: perturb(gt[ids[1]], [0, 3.0, 0], 20.0),  # within 4 m, 30°
        ids[2]: None,  # failed: a miss wherever it is judged
        ids[3]: perturb(gt[ids[3]], [0, 0, 0.8], 8.0),  # within 1 m, 15°
    }  # ids[4] missing: a miss wherever judged (it is judged nowhere: 3σ = 12 m > 10 m)
    write_predictions(tmp_path / "p.json", "m", preds)
    s = evaluate(tmp_path / "p.json", root=root, out_dir=tmp_path / "out")
    d = s["scenes"]["demo"]
    # translation thresholds 0.5 1 2.5 4 5 7.5 10: judged q0 everywhere, q1 from 1, q2 from 4, q3 everywhere
    assert d["judged_translation"] == [2, 3, 3, 4, 4, 4, 4]
    assert d["recall_translation"] == pytest.approx([1 / 2, 2 / 3, 2 / 3, 3 / 4, 3 / 4, 3 / 4, 3 / 4])
    # rotation thresholds 5 15 30 45 60 90: q1 (3σ = 6°) from 15°, q2 (30°) from 30°, q4 (120°) never
    assert d["judged_rotation"] == [2, 3, 4, 4, 4, 4]
    assert d["recall_rotation"] == pytest.approx([1 / 2, 2 / 3, 3 / 4, 3 / 4, 3 / 4, 3 / 4])
    # joint (0.25 m, 2°) (0.5 m, 5°) (5 m, 10°): need both
    assert d["judged_joint"] == [2, 2, 3]
    assert d["recall_joint"] == pytest.approx([0.0, 1 / 2, 2 / 3])  # (5 m, 10°): q0 and q3; q1 is 20° off
    assert d["sigma"] == {
        "queries_with_sigma_center": 4,
        "queries_with_sigma_rotation": 4,
        "tiers": {"coarse": 2, "exact": 2, "none": 1},
    }
    assert d["coverage"] == pytest.approx(3 / 5) and d["queries"] == 5  # coverage and means: every query
    for lo, hi in d["ci95"]["recall_translation"]:
        assert 0.0 <= lo <= hi <= 1.0
    pq = pd.read_csv(tmp_path / "out" / "per_query.csv").set_index("query_id")
    assert pq.loc[ids[2], "judged_from_translation"] == pytest.approx(3.0)
    assert pq.loc[ids[4], "tier"] == "coarse" and pq.loc[ids[0], "truth"] == "pipeline"
    text = format_summary(s)
    assert "judged" in text and "threshold >= 3 sigma" in text


def test_sigma_k_is_an_option(tmp_path):
    root = tmp_path / "root"
    gt = make_scene(root, n=2)
    set_gt(root, sigma_center_m=[1.0, 1.0])
    write_predictions(tmp_path / "p.json", "m", dict.fromkeys(gt))
    assert main(["eval", str(tmp_path / "p.json"), "--root", str(root), "--sigma-k", "1", "--json"]) == 0
    s = json.loads((tmp_path / "p-eval" / "summary.json").read_text())
    assert s["scenes"]["demo"]["judged_translation"] == [0, 2, 2, 2, 2, 2, 2]
    assert s["thresholds"]["judging"]["sigma_k"] == 1.0


def test_nobody_judged_gives_none_not_zero():
    t = np.array([0.1, 0.2])
    r = np.array([1.0, 1.0])
    s = M.score_errors(t, r, sigma_t=np.array([5.0, 5.0]), sigma_r_deg=np.array([np.nan, np.nan]))
    assert s["judged_translation"][0] == 0 and s["recall_translation"][0] is None
    assert s["ci95"]["recall_translation"][0] == [None, None]
    assert s["recall_rotation"][0] == 1.0  # absent σ: judged everywhere


def test_judged_recall_bootstrap_matches_a_direct_resample():
    rng = np.random.default_rng(2)
    n = 40
    t, r = rng.exponential(3, n), rng.exponential(20, n)
    t[::7] = np.nan
    r[::7] = np.nan
    sig = rng.exponential(0.5, n)
    s = M.score_errors(t, r, sigma_t=sig, sigma_r_deg=sig * 4)
    th = M.DEFAULT_THRESHOLDS
    idx = np.random.default_rng(th.bootstrap_seed).integers(0, n, size=(th.bootstrap_samples, n))
    rec = []
    for row in idx:
        judged = M.judged_at(sig[row], th.translation_m, n, k=3.0, rel_tol=th.rel_tol)
        rec.append(M.recall_at(t[row], th.translation_m, rel_tol=th.rel_tol, judged=judged))
    want = M.percentile_interval(np.array(rec), 0.95)
    np.testing.assert_allclose(np.array(s["ci95"]["recall_translation"], float), np.array(want, float))


# --------------------------------------------------------------------------- bad σ and tiers


@pytest.mark.parametrize(
    "field,value,needle",
    [
        ("sigma_center_m", -1.0, "must be a finite number >= 0"),
        ("sigma_center_m", "NaN", "got nan"),
        ("sigma_rotation_deg", "Infinity", "got inf"),
        ("sigma_rotation_deg", "1", "got '1'"),
        ("sigma_center_m", None, "got None"),
        ("sigma_center_m", True, "got True"),
        ("tier", "medium", "'medium' is not a tier (exact | coarse)"),
    ],
)
def test_bad_sigma_or_tier_names_file_query_and_field(tmp_path, field, value, needle):
    root = tmp_path / "root"
    gt = make_scene(root, n=3)
    path = root / "demo" / "gt" / "test.json"
    doc = json.loads(path.read_text())
    qid = sorted(doc["queries"])[1]
    doc["queries"][qid][field] = value
    text = json.dumps(doc)
    if value in ("NaN", "Infinity"):  # the literal a non-strict writer would produce
        text = text.replace(f'"{value}"', value)
    path.write_text(text)
    write_predictions(tmp_path / "p.json", "m", dict.fromkeys(gt))
    with pytest.raises(PredictionsError) as exc:
        evaluate(tmp_path / "p.json", root=root)
    msg = str(exc.value)
    assert str(path) in msg and repr(qid) in msg and field in msg and needle in msg
    assert main(["eval", str(tmp_path / "p.json"), "--root", str(root)]) == 2  # a message, no traceback


def test_split_without_sigma_is_judged_everywhere(tmp_path):
    root = tmp_path / "root"
    gt = make_scene(root, n=3)
    write_predictions(tmp_path / "p.json", "m", dict.fromkeys(gt))
    s = evaluate(tmp_path / "p.json", root=root)["scenes"]["demo"]
    assert s["judged_translation"] == [3] * 7 and s["sigma"]["queries_with_sigma_center"] == 0


# --------------------------------------------------------------------------- exact vs pipeline truth


def demo_like(root, n=6):
    """A scene with a pipeline ground truth (registered: off by 1 m) and an exact truth, as the audit writes it."""
    exact = make_scene(root, n=n, split="test-exact")
    pipe = {q: perturb(p, [1.0, 0, 0], 0.0) for q, p in exact.items()}
    doc = json.loads((root / "demo" / "gt" / "test-exact.json").read_text())
    doc["split"] = "test"
    for q, p in pipe.items():
        doc["queries"][q].update(qvec_wxyz=list(p.qvec_wxyz), tvec=list(p.translation), sigma_center_m=0.5)
    (root / "demo" / "gt" / "test.json").write_text(json.dumps(doc))
    return exact, pipe


def test_exact_truth_is_the_default_where_it_exists(tmp_path):
    root = tmp_path / "root"
    exact, pipe = demo_like(root)
    write_predictions(tmp_path / "p.json", "pipe-copy", pipe, metadata={"ground_truth_pipeline": True})
    s = evaluate(tmp_path / "p.json", root=root, out_dir=tmp_path / "o")
    assert s["truth"]["demo"]["kind"] == "exact" and s["truth"]["demo"]["file"].endswith("test-exact.json")
    assert s["scenes"]["demo"]["mte"] == pytest.approx(1.0) and not s["circular"] and s["warnings"] == []
    assert s["scenes"]["demo"]["judged_translation"] == [6] * 7  # the exact truth has no σ
    assert set(pd.read_csv(tmp_path / "o" / "per_query.csv")["truth"]) == {"exact"}
    assert "truth for demo: exact" in format_summary(s)
    p = evaluate(tmp_path / "p.json", root=root, truth="pipeline")
    assert p["truth"]["demo"]["kind"] == "pipeline" and p["scenes"]["demo"]["mte"] == pytest.approx(0, abs=1e-9)


def test_exact_truth_requested_where_none_exists(tmp_path):
    gt = make_scene(tmp_path / "root", n=2)
    write_predictions(tmp_path / "p.json", "m", dict.fromkeys(gt))
    with pytest.raises(PredictionsError, match="no exact truth for split 'test'"):
        evaluate(tmp_path / "p.json", root=tmp_path / "root", truth="exact")
    assert evaluate(tmp_path / "p.json", root=tmp_path / "root")["truth"]["demo"]["kind"] == "pipeline"


def test_stale_exact_truth_is_refused(tmp_path):
    root = tmp_path / "root"
    exact, pipe = demo_like(root)
    doc = json.loads((root / "demo" / "gt" / "test.json").read_text())
    doc["queries"].pop(sorted(doc["queries"])[0])
    (root / "demo" / "gt" / "test.json").write_text(json.dumps(doc))
    write_predictions(tmp_path / "p.json", "m", dict.fromkeys(list(pipe)[1:]))
    with pytest.raises(PredictionsError, match="exact truth is stale"):
        evaluate(tmp_path / "p.json", root=root)


# --------------------------------------------------------------------------- circular mark


def test_ground_truth_pipeline_on_its_own_truth_is_marked_circular_everywhere(tmp_path, capsys):
    root = tmp_path / "root"
    gt = make_scene(root, n=4)
    write_predictions(tmp_path / "gtp.json", "sift_pnp", gt, metadata={"ground_truth_pipeline": True})
    write_predictions(tmp_path / "other.json", "other", {q: perturb(p, [2, 0, 0], 3) for q, p in gt.items()})
    assert main(["eval", str(tmp_path / "gtp.json"), "--root", str(root)]) == 0
    out = capsys.readouterr().out
    assert "CIRCULAR" in out and "sift_pnp" in out
    s = json.loads((tmp_path / "gtp-eval" / "summary.json").read_text())  # the default output folder
    assert (
        s["circular"] and s["scenes"]["demo"]["circular"] and s["scenes"]["demo"]["mte"] == pytest.approx(0, abs=1e-9)
    )
    assert main(["eval", str(tmp_path / "other.json"), "--root", str(root), "--out", str(tmp_path / "o2")]) == 0
    assert not json.loads((tmp_path / "o2" / "summary.json").read_text())["circular"]
    build_leaderboard([tmp_path / "gtp-eval" / "summary.json", tmp_path / "o2" / "summary.json"], tmp_path / "lb")
    md = (tmp_path / "lb" / "README.md").read_text()
    assert "| sift\\_pnp †" in md and "† circular" in md and "| other |" in md
    assert "Scored against: demo: the dataset's ground truth" in md
    for tex in ("table2_mte_mae.tex", "table4_recall.tex"):
        t = (tmp_path / "lb" / tex).read_text()
        assert "sift\\_pnp$^\\dagger$" in t and "circular" in t and "Scored against" in t
        spec = re.search(r"\\begin\{tabularx?\}(?:\{\\textwidth\})?\{([^}]*)\}", t).group(1)
        ncols = sum(c.isalpha() for c in spec)  # the footnote rows span exactly the table's columns
        assert set(re.findall(r"\\multicolumn\{(\d+)\}\{l\}", t)) == {str(ncols)}
    csv = pd.read_csv(tmp_path / "lb" / "results.csv")
    assert csv.groupby("method")["circular"].all().to_dict() == {"other": False, "sift_pnp": True}
    assert set(csv["truth"]) == {"pipeline"}
    assert "circular" in (tmp_path / "lb" / "index.html").read_text()


def test_leaderboard_shows_judged_counts_and_refuses_mixed_truths(tmp_path):
    root = tmp_path / "root"
    exact, pipe = demo_like(root, n=4)
    for name in ("m", "m2"):
        write_predictions(tmp_path / f"{name}.json", name, {q: perturb(p, [0.3, 0, 0], 1) for q, p in pipe.items()})
    evaluate(tmp_path / "m.json", root=root, truth="pipeline", out_dir=tmp_path / "pipe")
    evaluate(tmp_path / "m2.json", root=root, out_dir=tmp_path / "exact")
    build_leaderboard([tmp_path / "pipe" / "summary.json"], tmp_path / "lb")
    md = (tmp_path / "lb" / "README.md").read_text()
    assert "(0/4)" in md and "(4/4)" not in md  # 0.5 m: 3 x 0.5 m σ judges none of the 4
    assert "\\scriptsize(0)" in (tmp_path / "lb" / "table4_recall.tex").read_text()
    csv = pd.read_csv(tmp_path / "lb" / "results.csv")
    assert csv.loc[0, "judged_t0.5"] == 0 and csv.loc[0, "judged_t2.5"] == 4
    with pytest.raises(ValueError, match="different truths"):
        build_leaderboard([tmp_path / "pipe" / "summary.json", tmp_path / "exact" / "summary.json"], tmp_path / "x")


def test_run_baseline_flags_the_ground_truth_pipeline(tmp_path, monkeypatch):
    from baselines import registry
    from histscene.layout import SceneLayout

    gt = make_scene(tmp_path / "root", n=2)

    def fake(*, layout, split="test"):
        return registry.BaselineOutput(poses=dict(gt))

    monkeypatch.setattr(registry, "get_baseline", lambda name: fake)
    layout = SceneLayout.of("demo", tmp_path / "root")
    for name, flagged in (("sift_pnp", True), ("retrieval", False)):
        out = registry.run_baseline(name, layout, out=tmp_path / f"{name}.json")
        meta = json.loads(out.read_text())["metadata"]
        assert meta.get("ground_truth_pipeline", False) is flagged
