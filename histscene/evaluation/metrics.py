"""Pose-error metrics: pure, vectorised numpy functions.

Conventions: rotations are ``cam_from_world`` matrices (..., 3, 3); camera centres are world points
(..., 3). A query that was not localised (explicit failure or missing) carries NaN errors; every recall
counts it as a miss, and every mean/median is over localised queries only.
"""

from __future__ import annotations

import numpy as np

from histscene.evaluation.thresholds import DEFAULT_THRESHOLDS, Thresholds


def camera_centres(rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """Camera centres ``C = -R^T t`` (N, 3) from cam_from_world rotations (N, 3, 3) and translations (N, 3)."""
    return -np.einsum("nji,nj->ni", rotations, translations)


def translation_errors(centres_gt: np.ndarray, centres_pred: np.ndarray) -> np.ndarray:
    """Distance between camera centres (N,), in the scene's units. Inputs (N, 3)."""
    return np.linalg.norm(np.asarray(centres_pred, float) - np.asarray(centres_gt, float), axis=-1)


def rotation_errors_deg(r_gt: np.ndarray, r_pred: np.ndarray) -> np.ndarray:
    """Geodesic angle arccos((tr(R_gt^T R) - 1) / 2) in degrees, in [0, 180]. Inputs (N, 3, 3), output (N,)."""
    # trace(A^T B) is the elementwise product sum: no matrix product needed
    tr = np.einsum("nij,nij->n", np.asarray(r_gt, float), np.asarray(r_pred, float))
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def recall_at(errors: np.ndarray, thresholds, *, inclusive: bool = True) -> np.ndarray:
    """Share of queries with error within each threshold.

    errors: (..., N), NaN for a query that was not localised (a miss at every threshold).
    thresholds: (T,). Returns (..., T) fractions in [0, 1]; NaN where N == 0.
    """
    e = np.asarray(errors, float)[..., None, :]
    t = np.asarray(thresholds, float)[:, None]
    with np.errstate(invalid="ignore"):
        hit = e <= t if inclusive else e < t  # NaN compares False: a miss
    n = e.shape[-1]
    if n == 0:
        return np.full(e.shape[:-2] + (len(t),), np.nan)
    return hit.mean(axis=-1)


def joint_recall_at(t_errors: np.ndarray, r_errors_deg: np.ndarray, pairs, *, inclusive: bool = True) -> np.ndarray:
    """Share of queries within BOTH translation and rotation threshold of each (t, R) pair.

    t_errors, r_errors_deg: (..., N), NaN when not localised. pairs: (P, 2) of (translation, degrees).
    Returns (..., P).
    """
    p = np.asarray(pairs, float).reshape(-1, 2)
    te = np.asarray(t_errors, float)[..., None, :]
    re = np.asarray(r_errors_deg, float)[..., None, :]
    tt, rt = p[:, 0, None], p[:, 1, None]
    with np.errstate(invalid="ignore"):
        hit = (te <= tt) & (re <= rt) if inclusive else (te < tt) & (re < rt)
    if te.shape[-1] == 0:
        return np.full(te.shape[:-2] + (len(p),), np.nan)
    return hit.mean(axis=-1)


def nanmean(values: np.ndarray, axis=-1) -> np.ndarray:
    """Mean over the non-NaN entries (NaN where there are none), without numpy's empty-slice warning."""
    v = np.asarray(values, float)
    ok = ~np.isnan(v)
    n = ok.sum(axis=axis)
    s = np.where(ok, v, 0.0).sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def nanmedian(values: np.ndarray) -> float:
    """Median of the non-NaN entries of a 1-D array (NaN where there are none)."""
    v = np.asarray(values, float).ravel()
    v = v[~np.isnan(v)]
    return float(np.median(v)) if len(v) else float("nan")


def bootstrap_indices(n: int, samples: int, seed: int) -> np.ndarray:
    """(samples, n) query indices drawn with replacement from a seeded generator."""
    rng = np.random.default_rng(seed)
    return rng.integers(0, n, size=(samples, n)) if n > 0 else np.zeros((samples, 0), int)


def percentile_interval(stats: np.ndarray, confidence: float) -> list[float | None]:
    """[low, high] percentile interval of bootstrap statistics (B,) or (B, K) → list or list of lists."""
    s = np.asarray(stats, float)
    alpha = (1.0 - confidence) / 2.0
    ok = ~np.isnan(s)
    if s.ndim == 1:
        if not ok.any():
            return [None, None]
        lo, hi = np.quantile(s[ok], [alpha, 1.0 - alpha])
        return [float(lo), float(hi)]
    return [percentile_interval(s[:, k], confidence) for k in range(s.shape[1])]


def score_errors(t_errors: np.ndarray, r_errors_deg: np.ndarray, thresholds: Thresholds = DEFAULT_THRESHOLDS) -> dict:
    """All metrics of one set of queries.

    t_errors, r_errors_deg: (N,) per query of the split, NaN where the query was not localised (an explicit
    failure, a missing query, or — for translation only — a query whose scene is non-metric when pooled).
    Returns plain floats (fractions for recalls, NaN → None) and bootstrap intervals.
    """
    t = np.asarray(t_errors, float)
    r = np.asarray(r_errors_deg, float)
    n = len(r)
    localised = ~np.isnan(r)
    out: dict = {
        "queries": int(n),
        "localised": int(localised.sum()),
        "coverage": float(localised.mean()) if n else None,
        "mean_over": "localised queries only",
        "mte": _f(nanmean(t)),
        "median_te": _f(nanmedian(t)),
        "mae_deg": _f(nanmean(r)),
        "median_ae_deg": _f(nanmedian(r)),
        "recall_rotation": _fl(recall_at(r, thresholds.rotation_deg, inclusive=thresholds.inclusive)),
        "recall_translation": _fl(recall_at(t, thresholds.translation_m, inclusive=thresholds.inclusive)),
        "recall_joint": _fl(joint_recall_at(t, r, thresholds.joint_m_deg, inclusive=thresholds.inclusive)),
    }
    idx = bootstrap_indices(n, thresholds.bootstrap_samples, thresholds.bootstrap_seed)
    tb, rb = t[idx], r[idx]  # (B, N)
    c, inc = thresholds.confidence, thresholds.inclusive
    out["ci95"] = {
        "mte": percentile_interval(nanmean(tb), c),
        "mae_deg": percentile_interval(nanmean(rb), c),
        "coverage": percentile_interval((~np.isnan(rb)).mean(axis=-1) if n else np.full(len(idx), np.nan), c),
        "recall_rotation": percentile_interval(recall_at(rb, thresholds.rotation_deg, inclusive=inc), c),
        "recall_translation": percentile_interval(recall_at(tb, thresholds.translation_m, inclusive=inc), c),
        "recall_joint": percentile_interval(joint_recall_at(tb, rb, thresholds.joint_m_deg, inclusive=inc), c),
    }
    return out


def _f(x) -> float | None:
    x = float(x)
    return None if np.isnan(x) else x


def _fl(xs) -> list[float | None]:
    return [_f(x) for x in np.asarray(xs).ravel()]
