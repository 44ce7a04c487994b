"""Stage *ingest*: collect every source's images and write the manifests.

Reads the scene's ``[[sources]]``, asks each source (``histscene.sources.SOURCES``) for its images, checks that
every image decodes fully, and writes ``manifests/{contemporary,historic}.parquet`` (columns:
docs/CONTRACTS.md). Unusable images are listed with their reason in ``manifests/rejected.json`` and left out.
"""

from __future__ import annotations

import logging

import pandas as pd

from histscene.config import SceneConfig
from histscene.io import ImageError, check_image
from histscene.layout import ROLES, SceneLayout, write_json, write_parquet
from histscene.sources import MANIFEST_COLUMNS, get_source, manifest_frame

log = logging.getLogger("histscene.ingest")


def run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict:
    if not scene.sources:
        raise ValueError(f"scene {scene.name!r} has no [[sources]]: nothing to ingest")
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
        raise ValueError(f"two sources produced the same image id(s): {dup[:5]}")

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
    rows = rows.loc[keep]
    summary: dict = {"rejected": len(rejected)}
    for role in ROLES:
        part = manifest_frame(rows[rows["role"] == role])
        write_parquet(layout.manifest(role), part)
        summary[role] = len(part)
    write_json(layout.ingest_report, {"rejected": rejected})
    if summary["contemporary"] == 0:
        raise ValueError(f"scene {scene.name!r}: no usable contemporary image (see {layout.ingest_report})")
    if summary["historic"] == 0:
        log.warning(f"ingest: scene {scene.name!r} has no usable historic image")
    log.info(
        f"ingest: {summary['contemporary']} contemporary, {summary['historic']} historic images"
        + (f", {len(rejected)} rejected (see {layout.ingest_report})" if rejected else "")
    )
    return summary


def read_manifest(layout: SceneLayout, role: str) -> pd.DataFrame:
    """The manifest of one role (raises FileNotFoundError naming the stage to run first)."""
    path = layout.manifest(role)
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: run the ingest stage first (histscene build {layout.name})")
    return pd.read_parquet(path)
