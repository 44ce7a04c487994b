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
        raise ValueError(f"unknown source kind {kind!r}; known: {', '.join(SOURCES)}")
    return importlib.import_module(SOURCES[kind])
