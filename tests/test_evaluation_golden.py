"""Golden outputs: a scene without σ scores exactly as the evaluator did before σ-aware judging existed.

``tests/fixtures/eval_golden/expected`` was written by the evaluator before judged-query counts, the
threshold tolerance and the chunked bootstrap were added. Every number in it must be reproduced (bootstrap
interval ends to 1e-12: the resampled means are now summed in another order).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pandas as pd
import pytest

from histscene.evaluation import evaluate

GOLDEN = Path(__file__).parent / "fixtures" / "eval_golden"


def _same(expected, got, where: str) -> None:
    if isinstance(expected, dict):
        for k, v in expected.items():
            if k in ("ground_truth", "comparison"):  # a path where the fixture was written; wording
                continue
            assert k in got, f"{where}.{k} missing"
            _same(v, got[k], f"{where}.{k}")
    elif isinstance(expected, list):
        assert isinstance(got, list) and len(got) == len(expected), where
        for i, (a, b) in enumerate(zip(expected, got, strict=True)):
            _same(a, b, f"{where}[{i}]")
    elif isinstance(expected, float) and not isinstance(got, bool):
        assert got is not None and math.isclose(expected, got, rel_tol=1e-12, abs_tol=1e-15), where
    else:
        assert expected == got, f"{where}: {expected!r} != {got!r}"


# text fields that describe the scoring (their wording may change); paths that depend on where it ran
DESCRIPTIVE = {"recall_denominator", "predictions", "evaluator_version", "histscene_version", "per_query"}


def test_scene_without_sigma_scores_as_before(tmp_path):
    expected = json.loads((GOLDEN / "expected" / "summary.json").read_text())
    got = evaluate(GOLDEN / "predictions.json", root=GOLDEN / "root", out_dir=tmp_path)
    for key, value in expected.items():
        if key not in DESCRIPTIVE:
            _same(value, got[key], key)
    want = pd.read_csv(GOLDEN / "expected" / "per_query.csv")
    have = pd.read_csv(tmp_path / "per_query.csv")
    pd.testing.assert_frame_equal(want, have[want.columns])


@pytest.mark.parametrize("scene", ["alpha", "beta"])
def test_golden_ground_truth_has_no_sigma(scene):
    gt = json.loads((GOLDEN / "root" / scene / "gt" / "test.json").read_text())
    assert not any("sigma_center_m" in q or "tier" in q for q in gt["queries"].values())
