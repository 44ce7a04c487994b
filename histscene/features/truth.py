"""How well the target selection matches the demo truth (a measurement for the audit; no build stage reads it).

``selection_quality(layout)`` compares the filter stage's output (``layout.targets``) with the demo truth
(``layout.truth_cameras``, column ``sees_landmark``): precision / recall / F1 of the kept set, and the ROC AUC
of the negated nearest-historic distance (the score Eq. 1 thresholds) for "sees the landmark".
"""

from __future__ import annotations

import numpy as np

from histscene.errors import HistsceneError
from histscene.layout import SceneLayout

WHAT = (
    "kept contemporary targets vs demo truth 'sees_landmark': precision / recall / F1 of the kept set; ROC AUC of "
    "-nearest_distance (probability that a random landmark view is nearer to the historic set than a random "
    "distractor view; 0.5 = chance)"
)


def precision_recall(kept: np.ndarray, truth: np.ndarray) -> dict:
    """Precision / recall / F1 of a kept mask (M,) bool against truth (M,) bool (None when undefined)."""
    kept, truth = np.asarray(kept, bool), np.asarray(truth, bool)
    tp = int(np.sum(kept & truth))
    fp, fn = int(np.sum(kept & ~truth)), int(np.sum(~kept & truth))
    precision = tp / (tp + fp) if tp + fp else None
    recall = tp / (tp + fn) if tp + fn else None
    f1 = 2 * precision * recall / (precision + recall) if precision and recall else None
    return {"tp": tp, "fp": fp, "fn": fn, "tn": int(np.sum(~kept & ~truth)), "precision": precision,
            "recall": recall, "f1": f1}  # fmt: skip


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """Area under the ROC curve of ``scores`` (M,) (higher = more positive) for bool ``labels`` (M,).

    The probability that a random positive scores above a random negative (Mann-Whitney U / (n+ n-)); ties
    count half. None when one class is empty.
    """
    from scipy.stats import rankdata

    scores, labels = np.asarray(scores, np.float64), np.asarray(labels, bool)
    npos, nneg = int(labels.sum()), int((~labels).sum())
    if npos == 0 or nneg == 0:
        return None
    ranks = rankdata(scores)
    return float((ranks[labels].sum() - npos * (npos + 1) / 2) / (npos * nneg))


def truth_labels(layout: SceneLayout) -> dict[str, bool] | None:
    """``{image_id: sees_landmark}`` from ``layout.truth_cameras``; None when there is no demo truth."""
    import pandas as pd

    path = layout.truth_cameras
    if not path.exists():
        return None
    frame = pd.read_parquet(path)
    if "sees_landmark" not in frame.columns or "image_id" not in frame.columns:
        return None
    return dict(zip(frame["image_id"].astype(str), frame["sees_landmark"].astype(bool), strict=True))


def selection_quality(layout: SceneLayout) -> dict | None:
    """Quality of the filter's kept set (``layout.targets``) against the demo truth ``sees_landmark``.

    Returns None when the scene has no demo truth (``layout.truth_cameras`` or its ``sees_landmark`` column is
    missing). Raises FileNotFoundError when there is truth but no selection (the filter stage has not run).
    Only readable (``status == "ok"``) contemporary images that appear in the truth are counted. Keys:
    ``images``, ``sees_landmark`` (positives), ``kept``, ``tp/fp/fn/tn``, ``precision``, ``recall``, ``f1``,
    ``roc_auc_nearest_distance`` (unitless, 0.5 = chance), ``embedder_used``, ``fallback``, ``what``.
    """
    import pandas as pd

    truth = truth_labels(layout)
    if truth is None:
        return None
    if not layout.targets.exists():
        raise FileNotFoundError(f"{layout.targets}: no target selection; run the filter stage first")
    sel = pd.read_parquet(layout.targets)
    for column in ("image_id", "status", "nearest_distance", "kept"):
        if column not in sel.columns:
            raise HistsceneError(f"{layout.targets}: selection has no column {column!r} (docs/FEATURES.md)")
    sel = sel[(sel["status"] == "ok") & sel["image_id"].astype(str).isin(truth.keys())]
    labels = np.array([truth[str(i)] for i in sel["image_id"]], bool)
    kept = sel["kept"].to_numpy(bool)
    used = sorted(set(sel["embedder_used"].astype(str))) if "embedder_used" in sel.columns else []
    return {
        "what": WHAT,
        "images": int(len(sel)),
        "sees_landmark": int(labels.sum()),
        "kept": int(kept.sum()),
        **precision_recall(kept, labels),
        "roc_auc_nearest_distance": roc_auc(-sel["nearest_distance"].to_numpy(np.float64), labels),
        "embedder_used": used[0] if len(used) == 1 else used,
        "fallback": bool(sel["fallback"].any()) if "fallback" in sel.columns else None,
    }
