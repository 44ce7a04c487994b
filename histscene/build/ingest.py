"""Stage *ingest*: collect every source's images and write the manifests.

Reads the scene's ``[[sources]]``, asks each source (``histscene.sources.SOURCES``) for its images, checks that
every image decodes fully, and writes ``manifests/{contemporary,historic}.parquet`` (columns:
docs/CONTRACTS.md). Unusable images are listed with their reason in ``manifests/rejected.json`` and left out.
"""

from __future__ import annotations

import logging

import pandas as pd

from histscene.config import SceneConfig
from histscene.errors import HistsceneError
from histscene.io import ImageError, check_image, sha256_file
from histscene.layout import ROLES, SceneLayout, write_json, write_parquet
from histscene.sources import MANIFEST_COLUMNS, get_source, manifest_frame

log = logging.getLogger("histscene.ingest")


def check(*, scene: SceneConfig) -> None:
    """What can be checked before anything is written: the scene has sources, and each source that can check
    its options (``check(scene=, source=)`` in its module, e.g. the local folders and GPS file) does."""
    if not scene.sources:
        raise HistsceneError(f"scene {scene.name!r} has no [[sources]]: nothing to ingest")
    for source in scene.sources:
        module = get_source(source.kind)
        if hasattr(module, "check"):
            module.check(scene=scene, source=source)


def _set_apart_duplicates(rows: pd.DataFrame, layout: SceneLayout) -> tuple[pd.DataFrame, list[dict]]:
    """Byte-identical files (same SHA-256) of one role count once: the first image id in sorted order is kept,
    the others are listed with ``duplicate_of``. A file given as both contemporary and historic stays in both,
    with a warning (a historic photo identical to a model frame would register trivially)."""
    missing = rows["sha256"].isna() if "sha256" in rows else pd.Series(True, index=rows.index)
    if "sha256" not in rows:
        rows["sha256"] = None
    for i in rows.index[missing]:
        rows.loc[i, "sha256"] = sha256_file(layout.abs(rows.loc[i, "path"]))
    order = rows.sort_values("image_id", kind="stable")
    first = order.drop_duplicates(["role", "sha256"])
    kept_by_sha = {(r.role, r.sha256): r.image_id for r in first.itertuples()}
    dups = order[~order.index.isin(first.index)]
    rejected = [
        {
            "image_id": r.image_id,
            "path": r.path,
            "reason": f"byte-identical to {kept_by_sha[r.role, r.sha256]} (SHA-256 {r.sha256[:12]}…): counted once",
            "duplicate_of": kept_by_sha[r.role, r.sha256],
        }
        for r in dups.itertuples()
    ]
    for r in rejected:
        log.warning(f"ingest: skipping {r['image_id']}: {r['reason']}")
    both = first.groupby("sha256")["role"].nunique()
    for sha in both[both > 1].index:
        ids = sorted(first.loc[first["sha256"] == sha, "image_id"])
        log.warning(f"ingest: {' and '.join(ids)} are the same file as contemporary and as historic image")
    return rows.drop(index=dups.index), rejected


def _warn_missing_gps(rows: pd.DataFrame, kept: pd.DataFrame) -> None:
    """Per source that gave a position to some contemporary images, how many usable ones have none."""
    contemporary = kept[kept["role"] == "contemporary"]
    with_gps = (
        set(rows.loc[(rows["role"] == "contemporary") & rows["lat"].notna(), "source"]) if "lat" in rows else set()
    )
    for source in sorted(with_gps):
        part = contemporary[contemporary["source"] == source]
        n = int(part["lat"].isna().sum())
        if n:
            log.warning(
                f"ingest: {n} of {len(part)} usable contemporary image(s) of source {source} have no GPS position"
            )


def run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict:
    check(scene=scene)
    frames = []
    for source in scene.sources:
        module = get_source(source.kind)
        log.info(f"ingest: source {source.kind} ({source.role})")
        rows = module.ingest(scene=scene, source=source, layout=layout, overwrite=overwrite)
        if source.role != "both":
            rows = rows[rows["role"] == source.role]
        frames.append(rows)
    rows = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=list(MANIFEST_COLUMNS))
    dup = rows["image_id"][rows["image_id"].duplicated()].tolist()
    if dup:
        raise HistsceneError(f"two sources produced the same image id(s): {dup[:5]}")

    rejected = []
    keep = []
    for i, row in rows.iterrows():
        path = layout.abs(row["path"])
        try:
            w, h = check_image(path)
        except (ImageError, FileNotFoundError) as err:
            log.warning(f"ingest: skipping {row['image_id']}: {err}")
            rejected.append({"image_id": row["image_id"], "path": row["path"], "reason": str(err)})
            continue
        rows.loc[i, ["width", "height"]] = [w, h]
        keep.append(i)
    kept, duplicates = _set_apart_duplicates(rows.loc[keep].copy(), layout)
    rejected += duplicates
    _warn_missing_gps(rows, kept)
    summary: dict = {"rejected": len(rejected), "duplicates": len(duplicates)}
    for role in ROLES:
        part = manifest_frame(kept[kept["role"] == role])
        write_parquet(layout.manifest(role), part)
        summary[role] = len(part)
    write_json(layout.ingest_report, {"rejected": rejected})
    if summary["contemporary"] == 0:
        raise HistsceneError(f"scene {scene.name!r}: no usable contemporary image (see {layout.ingest_report})")
    if summary["historic"] == 0:
        if any(s.role in ("historic", "both") for s in scene.sources):
            raise HistsceneError(
                f"scene {scene.name!r}: no usable historic image among "
                f"{int((rows['role'] == 'historic').sum())} (see {layout.ingest_report}); nothing to register"
            )
        log.warning(f"ingest: scene {scene.name!r} has no historic source")
    log.info(
        f"ingest: {summary['contemporary']} contemporary, {summary['historic']} historic images"
        + (f", {len(rejected)} rejected (see {layout.ingest_report})" if rejected else "")
        + (f", of which {len(duplicates)} byte-identical copies" if duplicates else "")
    )
    return summary


def read_manifest(layout: SceneLayout, role: str) -> pd.DataFrame:
    """The manifest of one role (raises FileNotFoundError naming the stage to run first)."""
    path = layout.manifest(role)
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: run the ingest stage first (histscene build {layout.name})")
    return pd.read_parquet(path)
