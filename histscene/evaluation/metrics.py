"""Pose-error metrics: pure, vectorised numpy functions.

Conventions: rotations are ``cam_from_world`` matrices (..., 3, 3); camera centres are world points
(..., 3). A query that was not localised (explicit failure or missing) carries NaN errors; every recall
counts it as a miss, and every mean/median is over localised queries only.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from histscene.evaluation.thresholds import DEFAULT_THRESHOLDS, Thresholds

# the keys of score_errors' result
SCORE_KEYS = (
    "queries", "localised", "coverage", "mean_over", "mte", "median_te", "mae_deg", "median_ae_deg",
    "recall_rotation", "recall_translation", "recall_joint", "judged_rotation", "judged_translation",
    "judged_joint", "ci95",
)  # fmt: skip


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


def within(errors: np.ndarray, thresholds, *, inclusive: bool = True, rel_tol: float = 0.0) -> np.ndarray:
    """(N, T) bool: error within each threshold, compared with a relative tolerance.

    errors: (N,), NaN for a query that was not localised (never within). thresholds: (T,). Inclusive:
    ``error <= t (1 + rel_tol)``; exclusive: ``error < t (1 - rel_tol)``.
    """
    e = np.asarray(errors, float)[:, None]
    t = np.asarray(thresholds, float)[None, :]
    with np.errstate(invalid="ignore"):
        return e <= t * (1.0 + rel_tol) if inclusive else e < t * (1.0 - rel_tol)  # NaN compares False


def judged_at(sigma: np.ndarray | None, thresholds, n: int, *, k: float, rel_tol: float = 0.0) -> np.ndarray:
    """(N, T) bool: which thresholds a query's ground truth can judge: ``t (1 + rel_tol) >= k sigma``.

    sigma: (N,) the ground truth's standard deviation in the thresholds' unit, NaN where it gives none (then
    judged at every threshold); None: no query has one. n: the number of queries (N).
    """
    t = np.asarray(thresholds, float)[None, :]
    if sigma is None:
        return np.ones((n, t.shape[1]), bool)
    s = np.asarray(sigma, float)[:, None]
    return np.isnan(s) | (t * (1.0 + rel_tol) >= k * s)


def recall_at(
    errors: np.ndarray, thresholds, *, inclusive: bool = True, rel_tol: float = 0.0, judged: np.ndarray | None = None
) -> np.ndarray:
    """Share of the judged queries with error within each threshold.

    errors: (N,), NaN for a query that was not localised (a miss wherever it is judged). thresholds: (T,).
    judged: (N, T) bool (default: every query at every threshold). Returns (T,) fractions in [0, 1]; NaN where
    no query is judged.
    """
    hit = within(errors, thresholds, inclusive=inclusive, rel_tol=rel_tol)
    return _share(hit, judged)


def joint_recall_at(
    t_errors: np.ndarray,
    r_errors_deg: np.ndarray,
    pairs,
    *,
    inclusive: bool = True,
    rel_tol: float = 0.0,
    judged: np.ndarray | None = None,
) -> np.ndarray:
    """Share of the judged queries within BOTH translation and rotation threshold of each (t, R) pair.

    t_errors, r_errors_deg: (N,), NaN when not localised. pairs: (P, 2) of (translation, degrees).
    judged: (N, P) bool (default: all). Returns (P,).
    """
    p = np.asarray(pairs, float).reshape(-1, 2)
    hit = within(t_errors, p[:, 0], inclusive=inclusive, rel_tol=rel_tol) & within(
        r_errors_deg, p[:, 1], inclusive=inclusive, rel_tol=rel_tol
    )
    return _share(hit, judged)


def _share(hit: np.ndarray, judged: np.ndarray | None) -> np.ndarray:
    if judged is not None:
        hit = hit & judged
    den = np.full(hit.shape[1], hit.shape[0]) if judged is None else judged.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, hit.sum(axis=0) / np.maximum(den, 1), np.nan)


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


def bootstrap_indices(n: int, samples: int, seed: int, *, chunk_cells: int = 4_000_000) -> Iterator[np.ndarray]:
    """Yield (b, n) query indices drawn with replacement, b <= max(1, chunk_cells // n), ``samples`` rows in all.

    One seeded generator draws the chunks in turn, so the rows are those of a single (samples, n) draw.
    """
    rng = np.random.default_rng(seed)
    rows = max(1, chunk_cells // max(n, 1))
    for start in range(0, samples, rows):
        b = min(rows, samples - start)
        yield rng.integers(0, n, size=(b, n)) if n > 0 else np.zeros((b, 0), int)


def bootstrap_sums(
    values: np.ndarray, flags: np.ndarray, *, samples: int, seed: int, chunk_cells: int = 4_000_000
) -> tuple[np.ndarray, np.ndarray]:
    """Sums of ``values`` and counts of ``flags`` over each bootstrap resample of the N queries.

    values: (N, V) finite floats; flags: (N, F) bool. Returns sums (samples, V) and counts (samples, F).
    Memory stays ~``chunk_cells`` x 24 bytes: the resamples are drawn in chunks, and the flags are counted
    through the few distinct flag patterns (categories) the queries fall into, not per query.
    """
    n = len(values)
    cats, inverse = np.unique(np.packbits(flags, axis=1), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    cat_flags = np.zeros((len(cats), flags.shape[1]))
    cat_flags[inverse] = flags
    sums, counts = [], []
    for idx in bootstrap_indices(n, samples, seed, chunk_cells=chunk_cells):
        b = len(idx)
        sums.append(np.stack([values[:, v][idx].sum(axis=1) for v in range(values.shape[1])], axis=1))
        cat = inverse[idx]
        cat += (np.arange(b) * len(cats))[:, None]
        per_cat = np.bincount(cat.ravel(), minlength=b * len(cats)).reshape(b, len(cats))
        counts.append(per_cat @ cat_flags)
    return np.concatenate(sums), np.concatenate(counts)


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


def score_errors(
    t_errors: np.ndarray,
    r_errors_deg: np.ndarray,
    thresholds: Thresholds = DEFAULT_THRESHOLDS,
    *,
    sigma_t: np.ndarray | None = None,
    sigma_r_deg: np.ndarray | None = None,
) -> dict:
    """All metrics of one set of queries.

    t_errors, r_errors_deg: (N,) per query of the split, NaN where the query was not localised (an explicit
    failure, a missing query, or — for translation only — a query whose scene is non-metric when pooled).
    sigma_t, sigma_r_deg: (N,) the ground truth's centre σ (translation units) and rotation σ (degrees), NaN
    where a query has none; None when no query has one. Each recall is over the queries judged at its
    threshold (``judged_*`` counts them). Returns plain floats (fractions for recalls, NaN → None) and
    bootstrap intervals.
    """
    th = thresholds
    t = np.asarray(t_errors, float)
    r = np.asarray(r_errors_deg, float)
    n = len(r)
    localised = ~np.isnan(r)
    kw = {"inclusive": th.inclusive, "rel_tol": th.rel_tol}
    jr = judged_at(sigma_r_deg, th.rotation_deg, n, k=th.sigma_k, rel_tol=th.rel_tol)
    jt = judged_at(sigma_t, th.translation_m, n, k=th.sigma_k, rel_tol=th.rel_tol)
    pairs = np.asarray(th.joint_m_deg, float).reshape(-1, 2)
    jj = judged_at(sigma_t, pairs[:, 0], n, k=th.sigma_k, rel_tol=th.rel_tol) & judged_at(
        sigma_r_deg, pairs[:, 1], n, k=th.sigma_k, rel_tol=th.rel_tol
    )
    hr = within(r, th.rotation_deg, **kw) & jr
    ht = within(t, th.translation_m, **kw) & jt
    hj = within(t, pairs[:, 0], **kw) & within(r, pairs[:, 1], **kw) & jj
    out: dict = {
        "queries": int(n),
        "localised": int(localised.sum()),
        "coverage": float(localised.mean()) if n else None,
        "mean_over": "localised queries only",
        "mte": _f(nanmean(t)),
        "median_te": _f(nanmedian(t)),
        "mae_deg": _f(nanmean(r)),
        "median_ae_deg": _f(nanmedian(r)),
        "recall_rotation": _fl(_share(hr, jr)),
        "recall_translation": _fl(_share(ht, jt)),
        "recall_joint": _fl(_share(hj, jj)),
        "judged_rotation": jr.sum(axis=0).tolist(),
        "judged_translation": jt.sum(axis=0).tolist(),
        "judged_joint": jj.sum(axis=0).tolist(),
    }
    c = th.confidence
    if n == 0:
        out["ci95"] = {k: [None, None] for k in ("mte", "mae_deg", "coverage")}
        for key, m in (("recall_rotation", hr), ("recall_translation", ht), ("recall_joint", hj)):
            out["ci95"][key] = [[None, None]] * m.shape[1]
        return out
    t_ok = ~np.isnan(t)
    values = np.stack([np.where(t_ok, t, 0.0), np.where(localised, r, 0.0)], axis=1)
    flags = np.concatenate([t_ok[:, None], localised[:, None], hr, ht, hj, jr, jt, jj], axis=1)
    sums, counts = bootstrap_sums(
        values, flags, samples=th.bootstrap_samples, seed=th.bootstrap_seed, chunk_cells=th.bootstrap_chunk_cells
    )
    nr, nt, m = hr.shape[1], ht.shape[1], hr.shape[1] + ht.shape[1] + hj.shape[1]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = counts[:, 2 : 2 + m] / counts[:, 2 + m :]  # hits / judged per threshold, NaN where none judged
        mte, mae = sums[:, 0] / counts[:, 0], sums[:, 1] / counts[:, 1]
    out["ci95"] = {
        "mte": percentile_interval(mte, c),
        "mae_deg": percentile_interval(mae, c),
        "coverage": percentile_interval(counts[:, 1] / n, c),
        "recall_rotation": percentile_interval(ratio[:, :nr], c),
        "recall_translation": percentile_interval(ratio[:, nr : nr + nt], c),
        "recall_joint": percentile_interval(ratio[:, nr + nt :], c),
    }
    return out


def _f(x) -> float | None:
    x = float(x)
    return None if np.isnan(x) else x


def _fl(xs) -> list[float | None]:
    return [_f(x) for x in np.asarray(xs).ravel()]
