"""Where images come from.

``SOURCES`` maps a source kind (the ``kind`` of a ``[[sources]]`` entry) to the module path that implements
it. Each source module exposes::

    def ingest(*, scene: SceneConfig, source: SourceConfig, layout: SceneLayout,
               overwrite: bool = False) -> pandas.DataFrame

which writes the images it provides into ``layout.images_dir(role)`` (atomically, skipping files already
complete) and returns their manifest rows (columns: docs/CONTRACTS.md#manifests, ``role`` included). The
ingest stage (histscene/build/ingest.py) merges the rows of all sources and writes the manifests.
"""

from __future__ import annotations

import importlib

import pandas as pd

from histscene.errors import HistsceneError

# The manifest schema (docs/CONTRACTS.md#manifests): column -> pandas dtype, in the documented order.
MANIFEST_COLUMNS: dict[str, str] = {
    "image_id": "string", "role": "string", "source": "string", "source_id": "string", "path": "string",
    "url": "string", "licence": "string", "licence_url": "string", "creator": "string", "attribution": "string",
    "title": "string", "date": "string", "year": "Int64", "lat": "float64", "lon": "float64", "alt": "float64",
    "compass_deg": "float64", "focal_px": "float64", "width": "Int64", "height": "Int64", "sha256": "string",
    "extra": "string",
}  # fmt: skip


def manifest_frame(rows: pd.DataFrame | list[dict]) -> pd.DataFrame:
    """Rows as a manifest: exactly the documented columns and dtypes (missing ones null), sorted by image id."""
    frame = pd.DataFrame(rows) if not isinstance(rows, pd.DataFrame) else rows
    frame = frame.reindex(columns=list(MANIFEST_COLUMNS))
    for col, dtype in MANIFEST_COLUMNS.items():
        if dtype == "string":
            frame[col] = frame[col].astype("string")
        else:
            frame[col] = pd.to_numeric(frame[col], errors="coerce").astype(dtype)
    return frame.sort_values("image_id", kind="stable").reset_index(drop=True)


SOURCES: dict[str, str] = {
    "demo": "histscene.sources.demo",  # the procedural landmark rendered at known poses
    "local": "histscene.sources.local",  # a user's own folders (+ optional GPS CSV)
    "mapillary": "histscene.sources.mapillary",  # contemporary street-level images, Graph API v4
    "europeana": "histscene.sources.europeana",  # historic images, Search API
    "commons": "histscene.sources.commons",  # historic images, MediaWiki API
}


def get_source(kind: str):
    """The module implementing a source kind."""
    if kind not in SOURCES:
        raise HistsceneError(f"unknown source kind {kind!r}; known: {', '.join(SOURCES)}")
    return importlib.import_module(SOURCES[kind])
