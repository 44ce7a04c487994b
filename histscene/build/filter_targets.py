"""Build stage ``filter``: select the contemporary images used as the adaptation target (paper Sec. 3.2).

A contemporary image m is kept when its nearest historic image in the global embedding space is close
enough::

    min_i d_cos(e_m, e_h_i)  <=  alpha * max_{i,j} d_cos(e_h_i, e_h_j)        (paper Eq. 1, alpha = 1.5)

with d_cos(a, b) = 1 - a.b / (|a| |b|) (unitless, 0..2). The historic set is every readable historic image of
the manifest: the train/test split is decided after this stage (the split stage reads ``layout.targets``).

Outputs (all written atomically): ``layout.targets`` (Parquet, one row per contemporary image),
``layout.targets_report`` (JSON), ``layout.targets_distance_plot`` and ``layout.targets_contact_sheet`` (PNG).
This stage never reads demo truth; how well the kept set matches it is measured by the audit through
``histscene.features.truth.selection_quality(layout)``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from histscene.config import SceneConfig
from histscene.errors import HistsceneError
from histscene.features import LoadedEmbedder, encode_cached, load_embedder
from histscene.features.scene import embedder_options, scene_images
from histscene.layout import SceneLayout, write_json, write_parquet

log = logging.getLogger(__name__)

DISTANCE_UNITS = "cosine distance 1 - cos(a, b) between embeddings (unitless, 0..2)"
RULE = "keep a contemporary image when min_i d_cos(e_m, e_h_i) <= alpha * max_{i,j} d_cos(e_h_i, e_h_j)"


# --------------------------------------------------------------------------- the rule (pure functions)


def cosine_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise cosine distances 1 - cos: a (M, D), b (N, D) -> (M, N) float64 in [0, 2]."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    return np.clip(1.0 - a @ b.T, 0.0, 2.0)


@dataclass(kw_only=True)
class Selection:
    alpha: float  # the multiplier of Eq. 1
    max_historic_distance: float  # max_{i,j} d_cos(e_h_i, e_h_j)
    max_pair: tuple[int, int]  # indices (i, j) of the historic pair at that distance
    threshold: float  # alpha * max_historic_distance
    nearest_distance: np.ndarray  # (M,) min_i d_cos(e_m, e_h_i) per contemporary image
    nearest_index: np.ndarray  # (M,) the argmin i
    kept: np.ndarray  # (M,) bool


def select_targets(contemporary: np.ndarray, historic: np.ndarray, *, alpha: float) -> Selection:
    """Apply Eq. 1. contemporary: (M, D), historic: (N, D) embeddings; N >= 2 (else ValueError)."""
    if not alpha > 0:
        raise HistsceneError(f"alpha must be positive, got {alpha}")
    n = len(historic)
    if n < 2:
        raise HistsceneError(
            f"target selection needs at least 2 readable historic images, found {n}: the threshold is "
            f"alpha x the largest pairwise distance among historic images ({RULE}), which needs a pair"
        )
    hh = cosine_distances(historic, historic)
    np.fill_diagonal(hh, -1.0)
    i, j = np.unravel_index(int(np.argmax(hh)), hh.shape)
    spread = float(hh[i, j])
    threshold = alpha * spread
    if len(contemporary):
        mh = cosine_distances(contemporary, historic)
        idx = np.argmin(mh, axis=1)
        nearest = mh[np.arange(len(mh)), idx]
    else:
        idx, nearest = np.zeros(0, int), np.zeros(0)
    return Selection(
        alpha=alpha,
        max_historic_distance=spread,
        max_pair=(int(min(i, j)), int(max(i, j))),
        threshold=threshold,
        nearest_distance=nearest,
        nearest_index=idx,
        kept=nearest <= threshold,
    )


# --------------------------------------------------------------------------- the stage


def _embed_roles(loaded: LoadedEmbedder, layout: SceneLayout, overwrite: bool):
    out = {}
    for role in ("historic", "contemporary"):
        images = scene_images(layout, role)
        feats, unreadable = encode_cached(
            loaded.embedder, images, cache_root=layout.feature_cache_dir, overwrite=overwrite
        )
        out[role] = ([i for i, _, _ in images], feats, unreadable)
    return out


def _select(embedded, alpha: float):
    h_all, h_feats, _ = embedded["historic"]
    c_all, c_feats, _ = embedded["contemporary"]
    h_ids = [i for i in h_all if i in h_feats]
    c_ids = [i for i in c_all if i in c_feats]
    hist = np.stack([h_feats[i] for i in h_ids]) if h_ids else np.zeros((0, 1))
    cont = np.stack([c_feats[i] for i in c_ids]) if c_ids else np.zeros((0, hist.shape[1]))
    return h_ids, c_ids, select_targets(cont, hist, alpha=alpha)


def filter_targets(
    *,
    scene: SceneConfig,
    layout: SceneLayout,
    embedder: str | None = None,
    alpha: float | None = None,
    overwrite: bool = False,
) -> dict:
    """Select the contemporary targets and write ``layout.targets``, its report and two PNGs.

    embedder / alpha override ``scene.build.filter``. Embeddings are cached in ``layout.feature_cache_dir``
    (each image encoded once unless ``overwrite``). Returns the report (JSON-able).
    """
    import pandas as pd

    t0 = time.perf_counter()
    cfg = scene.build.filter
    name = embedder or cfg.embedder
    alpha = cfg.alpha if alpha is None else float(alpha)
    loaded = load_embedder(name, options=embedder_options(scene, name), kind="global")
    embedded = _embed_roles(loaded, layout, overwrite)
    h_ids, c_ids, sel = _select(embedded, alpha)
    info = loaded.info()

    c_all, _, c_unreadable = embedded["contemporary"]
    h_all, _, h_unreadable = embedded["historic"]
    pos = {i: k for k, i in enumerate(c_ids)}
    rows = []
    for image_id in c_all:
        k = pos.get(image_id)
        rows.append(
            {
                "image_id": image_id,
                "status": "ok" if k is not None else "unreadable",
                "nearest_historic_id": h_ids[sel.nearest_index[k]] if k is not None else None,
                "nearest_distance": float(sel.nearest_distance[k]) if k is not None else float("nan"),
                "threshold": sel.threshold,
                "kept": bool(sel.kept[k]) if k is not None else False,
                "embedder_used": info["embedder_used"],
                "fallback": info["fallback"],
            }
        )
    frame = pd.DataFrame(rows, columns=["image_id", "status", "nearest_historic_id", "nearest_distance",
                                        "threshold", "kept", "embedder_used", "fallback"])  # fmt: skip
    write_parquet(layout.targets, frame)

    report: dict = {
        "format": "histscene-targets/1",
        "scene": scene.name,
        "rule": RULE,
        "distance": DISTANCE_UNITS,
        "alpha": alpha,
        "max_historic_distance": sel.max_historic_distance,
        "max_historic_pair": [h_ids[sel.max_pair[0]], h_ids[sel.max_pair[1]]],
        "threshold": sel.threshold,
        "historic_set": "every readable historic image of the manifest (splits are decided after this stage)",
        **info,
        "counts": {
            "contemporary": len(c_all),
            "contemporary_readable": len(c_ids),
            "contemporary_unreadable": len(c_unreadable),
            "kept": int(sel.kept.sum()),
            "dropped": int(len(c_ids) - sel.kept.sum()),
            "historic": len(h_all),
            "historic_readable": len(h_ids),
            "historic_unreadable": len(h_unreadable),
        },
        "unreadable": {**h_unreadable, **c_unreadable},
        "nearest_distance_quantiles": _quantiles(sel.nearest_distance),
        "targets": str(layout.rel(layout.targets)),
        "distance_plot": str(layout.rel(layout.targets_distance_plot)),
        "contact_sheet": str(layout.rel(layout.targets_contact_sheet)),
    }

    hist_d = cosine_distances(np.stack([embedded["historic"][1][i] for i in h_ids]), np.stack(
        [embedded["historic"][1][i] for i in h_ids]))[np.triu_indices(len(h_ids), 1)]  # fmt: skip
    plot_distances(layout.targets_distance_plot, sel, hist_d, title=f"{scene.name}: {info['embedder_used']}"
                   + (" (fallback)" if info["fallback"] else ""))  # fmt: skip
    contact_sheet(layout.targets_contact_sheet, layout, frame)
    report["seconds"] = round(time.perf_counter() - t0, 3)
    write_json(layout.targets_report, report)
    log.info(
        "filter: kept %d of %d contemporary images (threshold %.4f = %.2f x %.4f, %s%s)",
        report["counts"]["kept"],
        len(c_ids),
        sel.threshold,
        alpha,
        sel.max_historic_distance,
        info["embedder_used"],
        ", FALLBACK" if info["fallback"] else "",
    )
    return report


def run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict:
    """The pipeline entry point: ``filter_targets`` with the scene's config; returns a short summary."""
    report = filter_targets(scene=scene, layout=layout, overwrite=overwrite)
    keys = ("embedder_used", "fallback", "alpha", "threshold", "counts", "seconds")
    return {k: report[k] for k in keys}


def _quantiles(x: np.ndarray) -> dict:
    if not len(x):
        return {}
    q = np.quantile(x, [0.0, 0.1, 0.5, 0.9, 1.0])
    return dict(zip(["min", "p10", "median", "p90", "max"], map(float, q), strict=True))


# --------------------------------------------------------------------------- figures


def plot_distances(path, sel: Selection, historic_pairwise: np.ndarray, *, title: str) -> None:
    """Histogram of nearest-historic distances of kept and dropped images, with the threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from histscene.layout import atomic_path

    d = sel.nearest_distance
    hi = max(float(d.max()) if len(d) else 0.0, sel.threshold, float(historic_pairwise.max())) * 1.05 + 1e-6
    bins = np.linspace(0, hi, 40)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    ax.hist(historic_pairwise, bins=bins, color="0.8", label="historic pairs (all pairs)", density=True)
    for mask, colour, label in ((sel.kept, "tab:green", "kept"), (~sel.kept, "tab:red", "dropped")):
        if mask.any():  # a density histogram of no values is undefined
            ax.hist(d[mask], bins=bins, alpha=0.6, color=colour, label=f"contemporary, {label}", density=True)
    ax.axvline(sel.threshold, color="k", lw=2, label=f"threshold {sel.threshold:.4f} = {sel.alpha:g} x max")
    ax.axvline(sel.max_historic_distance, color="k", ls="--", lw=1, label="max historic pairwise")
    ax.set_xlabel("nearest-historic cosine distance 1 - cos (unitless)")
    ax.set_ylabel("density (per unit distance)")
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def contact_sheet(path, layout: SceneLayout, frame, *, per_group: int = 48, thumb_h: int = 96) -> None:
    """Thumbnails of kept (green) then dropped (red) images, sorted by distance, at most ``per_group`` each."""
    import cv2

    from histscene.features import UnreadableImage, load_image
    from histscene.layout import atomic_path

    paths = {i: p for i, p, _ in scene_images(layout, "contemporary")}
    cols, thumb_w, label_h = 8, int(thumb_h * 4 / 3), 16
    blocks = []
    for kept, colour, title in ((True, (40, 160, 40), "kept"), (False, (200, 40, 40), "dropped")):
        sub = frame[(frame["kept"] == kept) & (frame["status"] == "ok")].sort_values("nearest_distance")
        header = np.full((24, cols * thumb_w, 3), 255, np.uint8)
        shown = min(len(sub), per_group)
        cv2.putText(header, f"{title}: {len(sub)} (showing {shown}, by distance)", (4, 17),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)  # fmt: skip
        tiles = []
        for row in sub.head(per_group).itertuples(index=False):
            tile = np.full((thumb_h + label_h, thumb_w, 3), 255, np.uint8)
            try:
                im = load_image(paths[row.image_id])
                s = min(thumb_h / im.shape[0], thumb_w / im.shape[1])
                small = cv2.resize(im, (max(1, int(im.shape[1] * s)), max(1, int(im.shape[0] * s))),
                                   interpolation=cv2.INTER_AREA)  # fmt: skip
                tile[: small.shape[0], : small.shape[1]] = small
            except (UnreadableImage, KeyError):
                pass
            cv2.rectangle(tile, (0, 0), (thumb_w - 1, thumb_h - 1), colour, 2)
            cv2.putText(tile, f"{row.image_id} {row.nearest_distance:.3f}", (2, thumb_h + 12),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.32, (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
            tiles.append(tile)
        while len(tiles) % cols or not tiles:
            tiles.append(np.full((thumb_h + label_h, thumb_w, 3), 255, np.uint8))
        grid = np.concatenate([np.concatenate(tiles[r : r + cols], axis=1) for r in range(0, len(tiles), cols)])
        blocks += [header, grid]
    sheet = np.concatenate(blocks)
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), sheet[:, :, ::-1]):
            raise OSError(f"{path}: could not write the contact sheet")
