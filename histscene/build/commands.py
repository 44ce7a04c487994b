"""CLI verbs ``histscene build`` and ``histscene scenes``."""

from __future__ import annotations

import argparse
from pathlib import Path

from histscene.build.pipeline import STAGES
from histscene.layout import ROOT_ENV


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "build",
        help="build a scene's dataset (ingest → reconstruct → align → register → split → audit)",
        description=(
            "Build a scene folder: a built-in scene (see `histscene scenes`), a scene config file (.toml), or your "
            "own photos with --contemporary/--historic. Finished stages are skipped; an interrupted build resumes."
        ),
    )
    p.add_argument(
        "scene", help="built-in scene name, path to a scene .toml, or a new name with --contemporary"
    )
    p.add_argument(
        "--root", help=f"parent folder of scene folders (default: ${ROOT_ENV} or ./histscene-data)"
    )
    p.add_argument("--overwrite", action="store_true", help="redo the selected stages even when done")
    p.add_argument("--only", nargs="+", choices=list(STAGES), metavar="STAGE", help="run only these stages")
    p.add_argument(
        "--stages", nargs="+", choices=list(STAGES), metavar="STAGE",
        help=f"the stage list to run instead of the config's (known: {', '.join(STAGES)})",
    )  # fmt: skip
    p.add_argument("--contemporary", type=Path, help="folder of your contemporary photos (local source)")
    p.add_argument("--historic", type=Path, help="folder of your historic photos (local source)")
    p.add_argument(
        "--gps", type=Path, help="CSV of contemporary GPS (image, lat, lon[, alt]); else non-metric"
    )
    p.add_argument("--naive", action="store_true", help="register with the plain pipeline (for comparison)")
    p.set_defaults(func=_build)

    s = sub.add_parser("scenes", help="list the built-in scenes")
    s.set_defaults(func=_scenes)


def _build(args) -> int:
    from histscene.build.run import build_scene

    build_scene(
        args.scene,
        root=args.root,
        overwrite=args.overwrite,
        only=args.only,
        stages=args.stages,
        contemporary=args.contemporary,
        historic=args.historic,
        gps=args.gps,
        naive=args.naive,
    )
    return 0


def _scenes(args) -> int:
    from histscene.config import builtin_scenes, load_config

    for name, path in sorted(builtin_scenes().items()):
        cfg = load_config(path)
        kinds = ", ".join(s.kind for s in cfg.sources)
        print(f"{name:<20} {cfg.title or ''}  [sources: {kinds}]")
    return 0
