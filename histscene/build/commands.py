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
    p.add_argument("scene", help="built-in scene name, path to a scene .toml, or a new name with --contemporary")
    p.add_argument("--root", help=f"parent folder of scene folders (default: ${ROOT_ENV} or ./histscene-data)")
    p.add_argument("--overwrite", action="store_true", help="redo the selected stages even when done")
    p.add_argument(
        "--dry-run", action="store_true", help="list the stages that would run and why; run nothing, write nothing"
    )
    p.add_argument("--only", nargs="+", choices=list(STAGES), metavar="STAGE", help="run only these stages")
    p.add_argument(
        "--stages", nargs="+", choices=list(STAGES), metavar="STAGE",
        help=f"the stage list to run instead of the config's (known: {', '.join(STAGES)})",
    )  # fmt: skip
    p.add_argument("--contemporary", type=Path, help="folder of your contemporary photos (local source)")
    p.add_argument("--historic", type=Path, help="folder of your historic photos (local source)")
    p.add_argument("--gps", type=Path, help="CSV of contemporary GPS (image, lat, lon[, alt]); else non-metric")
    p.add_argument("--naive", action="store_true", help="register with the plain pipeline (for comparison)")
    p.add_argument(
        "--features", choices=["auto", "sift", "aliked-lightglue", "sift+aliked-lightglue"],
        help="local features of reconstruct (known-pose scenes; aliked-lightglue only) and register (sift+...: "
        "learned for the photos SIFT leaves); the learned ones need `histscene weights` once (default: the "
        "config's, auto: the learned ones where their weights are installed, else SIFT with a warning)",
    )  # fmt: skip
    p.set_defaults(func=_build)

    s = sub.add_parser("scenes", help="list the built-in scenes")
    s.set_defaults(func=_scenes)

    st = sub.add_parser(
        "status",
        help="which build stages of a scene are done and which would rerun, and why",
        description="Compare each stage's recorded inputs with the scene's current config and files "
        "(what `histscene build SCENE --dry-run` prints). Nothing is written.",
    )
    st.add_argument("scene", help="built-in scene name, path to a scene .toml, or a scene built from own folders")
    st.add_argument("--root", help=f"parent folder of scene folders (default: ${ROOT_ENV} or ./histscene-data)")
    st.set_defaults(func=_status)


def _build(args) -> int:
    from histscene.build.run import build_scene, scene_status

    (scene_status if args.dry_run else build_scene)(
        args.scene,
        root=args.root,
        overwrite=args.overwrite,
        only=args.only,
        stages=args.stages,
        contemporary=args.contemporary,
        historic=args.historic,
        gps=args.gps,
        naive=args.naive,
        features=args.features,
    )
    return 0


def _status(args) -> int:
    from histscene.build.run import scene_status

    scene_status(args.scene, root=args.root)
    return 0


def _scenes(args) -> int:
    from histscene.config import builtin_scenes, load_config

    for name, path in sorted(builtin_scenes().items()):
        cfg = load_config(path)
        kinds = ", ".join(s.kind for s in cfg.sources)
        print(f"{name:<20} {cfg.title or ''}  [sources: {kinds}]")
    return 0
