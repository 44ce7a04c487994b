"""Pair selection of the contemporary images (``build.reconstruct.pairing``).

Exhaustive matching costs O(n²) and is already minutes on two cores for ~200 images with 2 k features, so
``auto`` matches exhaustively only up to ``exhaustive_max_images``; frames cut from panoramas (several images per
pano id or per identical GPS position) get stitch-aware ``pano`` pairs (:mod:`histscene.build.rigs`); other images
are paired with their GPS neighbours (plus sequential neighbours for images without GPS).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from histscene.build.rigs import duplicate_primary, pano_groups, pano_pairs
from histscene.config import ReconstructConfig
from histscene.geometry import geodetic_to_enu


def spatial_pairs(names: list[str], enu: np.ndarray, *, neighbours: int, max_distance_m: float) -> set[tuple[str, str]]:
    """Each image with its ``neighbours`` nearest GPS neighbours within ``max_distance_m`` (ENU metres).

    Rows of ``enu`` that are NaN (no GPS) are paired with every other image.
    """
    pairs: set[tuple[str, str]] = set()
    have = ~np.isnan(enu).any(axis=1)
    idx = np.flatnonzero(have)
    if len(idx):
        xy = enu[idx, :2]
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
        for a in range(len(idx)):
            order = np.argsort(d[a], kind="stable")
            for b in order[1 : neighbours + 1]:
                if d[a, b] <= max_distance_m:
                    pairs.add(tuple(sorted((names[idx[a]], names[idx[b]]))))
    for i in np.flatnonzero(~have):
        for j in range(len(names)):
            if j != i:
                pairs.add(tuple(sorted((names[i], names[j]))))
    return pairs


def sequential_pairs(names: list[str], overlap: int) -> set[tuple[str, str]]:
    order = sorted(names)
    return {
        tuple(sorted((order[i], order[j])))
        for i in range(len(order))
        for j in range(i + 1, min(len(order), i + 1 + overlap))
    }


def exhaustive_pairs(names: list[str]) -> set[tuple[str, str]]:
    return {(a, b) for i, a in enumerate(sorted(names)) for b in sorted(names)[i + 1 :]}


def choose_pairs(manifest: pd.DataFrame, names: list[str], cfg: ReconstructConfig, origin) -> tuple[str, set]:
    """(method used, set of image-name pairs)."""
    method = cfg.pairing
    has_gps = manifest["lat"].notna() & manifest["lon"].notna()
    groups = pano_groups(manifest)
    panoramic = len(set(groups.values())) < 0.75 * len(groups)  # several frames per pano / GPS position
    if method == "auto":
        if len(names) <= cfg.exhaustive_max_images:
            method = "exhaustive"
        elif has_gps.mean() >= 0.5:
            method = "pano" if panoramic else "spatial"
        else:
            method = "sequential"
    enu = np.full((len(names), 3), np.nan)
    ok = has_gps.to_numpy()
    enu[ok] = geodetic_to_enu(manifest["lat"][ok], manifest["lon"][ok], np.zeros(ok.sum()) + origin[2], origin)
    if method not in PAIRINGS:
        raise ValueError(f"build.reconstruct.pairing {cfg.pairing!r} must be auto or one of {sorted(PAIRINGS)}")
    return method, PAIRINGS[method](manifest, names, enu, groups, cfg)


def _pano(manifest, names, enu, groups, cfg) -> set:
    centres: dict[str, list] = {}
    for name, xyz in zip(names, enu, strict=True):
        centres.setdefault(groups[name], []).append(xyz)
    mean = {g: np.mean(v, axis=0) for g, v in centres.items()}
    return pano_pairs(
        groups,
        mean,
        duplicate_primary(manifest),
        neighbours=cfg.pano.neighbours,
        max_distance_m=cfg.spatial.max_distance_m,
    )


PAIRINGS = {
    "exhaustive": lambda manifest, names, enu, groups, cfg: exhaustive_pairs(names),
    "spatial": lambda manifest, names, enu, groups, cfg: spatial_pairs(
        names, enu, neighbours=cfg.spatial.neighbours, max_distance_m=cfg.spatial.max_distance_m
    ),
    "sequential": lambda manifest, names, enu, groups, cfg: sequential_pairs(names, cfg.spatial.neighbours),
    "pano": _pano,
}
