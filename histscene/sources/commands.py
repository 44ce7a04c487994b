"""CLI verbs of the sources: ``histscene manifests`` and ``histscene dataset-card``."""

from __future__ import annotations

import argparse
from collections import Counter

import pandas as pd

from histscene.config import get_scene_config
from histscene.errors import HistsceneError
from histscene.layout import SceneLayout
from histscene.sources import get_source
from histscene.sources.base import CREDENTIALS, check_credentials

REMOTE = ("mapillary", "europeana", "commons")  # sources that take dry_run


def fetch_manifests(scene_name: str, *, root=None, dry_run: bool = False, overwrite: bool = False) -> dict:
    """Run every remote source of a scene, writing ``layout.raw_manifest(source)``; return counts.

    ``dry_run``: metadata only (no image is downloaded). Otherwise images are downloaded too (resuming).
    Returns ``{source: {"images": n, "licence": {...}, "decade": {...}}}``.
    """
    scene = get_scene_config(scene_name)
    layout = SceneLayout.of(scene.name, root)
    remote = [s for s in scene.sources if s.kind in REMOTE]
    if not remote:
        raise HistsceneError(f"scene {scene.name!r} has no remote source ({', '.join(REMOTE)})")
    if any(s.kind in CREDENTIALS for s in remote):
        check_credentials(scene)
    out = {}
    for s in remote:
        df: pd.DataFrame = get_source(s.kind).ingest(
            scene=scene, source=s, layout=layout, overwrite=overwrite, dry_run=dry_run
        )
        years = pd.to_numeric(df["year"], errors="coerce")
        decades = Counter("unknown" if pd.isna(y) else f"{int(y) // 10 * 10}s" for y in years)
        out[s.kind] = {
            "images": len(df),
            "licence": dict(sorted(Counter(df["licence"].fillna("unknown")).items())),
            "decade": dict(sorted(decades.items())),
            "manifest": str(layout.raw_manifest(s.kind)),
        }
    return out


def _manifests(args) -> int:
    summary = fetch_manifests(args.scene, root=args.root, dry_run=args.dry_run, overwrite=args.overwrite)
    for kind, s in summary.items():
        print(f"{kind}: {s['images']} images{' (dry run: not downloaded)' if args.dry_run else ''} -> {s['manifest']}")
        print("  per licence: " + ", ".join(f"{k} {v}" for k, v in s["licence"].items()))
        print("  per decade:  " + ", ".join(f"{k} {v}" for k, v in s["decade"].items()))
    return 0


def _card(args) -> int:
    from histscene.sources.card import write_dataset_card

    scene = get_scene_config(args.scene)
    path = write_dataset_card(scene, SceneLayout.of(scene.name, args.root))
    print(f"dataset card: {path}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("manifests", help="fetch the remote sources' manifests (and images), print counts")
    p.add_argument("scene", help="built-in scene name or path to a scene TOML")
    p.add_argument("--root", help="parent folder of scene folders (default: $HISTSCENE_ROOT or ./histscene-data)")
    p.add_argument("--dry-run", action="store_true", help="metadata only: write manifests, download nothing")
    p.add_argument("--overwrite", action="store_true", help="download again even files already complete")
    p.set_defaults(func=_manifests)
    p = sub.add_parser("dataset-card", help="write the scene's dataset card (counts, licences, attribution)")
    p.add_argument("scene", help="built-in scene name or path to a scene TOML")
    p.add_argument("--root", help="parent folder of scene folders (default: $HISTSCENE_ROOT or ./histscene-data)")
    p.set_defaults(func=_card)
