"""CLI verbs: validate-poses, review, table3."""

from __future__ import annotations

import json
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("validate-poses", help="render + reproject at every registered historic pose; diagnostics")
    p.add_argument("scene", help="scene name (folder under --root)")
    p.add_argument("--root", default=None, help="parent folder of scene folders (default: $HISTSCENE_ROOT)")
    p.add_argument("--renderer", default="auto", help="auto (neural if trained, else sparse) | sparse | neural")
    p.add_argument("--modern-sample", type=int, default=20, help="contemporary images scored (seeded sample)")
    p.add_argument("--overwrite", action="store_true", help="recompute every image")
    p.set_defaults(func=_validate)

    p = sub.add_parser("review", help="review page, or record accept / reject decisions from the terminal")
    p.add_argument("scene")
    p.add_argument("--root", default=None)
    p.add_argument("--accept", nargs="+", default=[], metavar="ID", help="historic image ids to accept")
    p.add_argument("--reject", nargs="+", default=[], metavar="ID", help="historic image ids to reject")
    p.add_argument("--reason", default=None, help="a note stored with these decisions")
    p.add_argument("--import", dest="import_path", default=None, metavar="FILE",
                   help="record the person decisions of a decisions.json downloaded from the page")  # fmt: skip
    p.add_argument("--serve", action="store_true", help="serve the page on 127.0.0.1 with a save endpoint")
    p.add_argument("--port", type=int, default=8765, help="port for --serve (0: any free port)")
    p.set_defaults(func=_review)

    p = sub.add_parser("table3", help="per-scene means of the diagnostics, modern vs historic (Markdown, LaTeX)")
    p.add_argument("scenes", nargs="+", metavar="SCENE")
    p.add_argument("--root", default=None)
    p.add_argument("--historic", choices=("all", "accepted"), default="all", help="which historic images count")
    p.add_argument("--out", default=None, help="folder to write table3.md and table3.tex into")
    p.set_defaults(func=_table3)


def _validate(args) -> int:
    from histscene.layout import SceneLayout
    from histscene.review.validation import ValidateConfig, validate_poses

    cfg = ValidateConfig(renderer=args.renderer, modern_sample=args.modern_sample)
    summary = validate_poses(SceneLayout.of(args.scene, args.root), config=cfg, overwrite=args.overwrite)
    summary.pop("config")
    print(json.dumps(summary, indent=2))
    return 0


def _review(args) -> int:
    from histscene.layout import SceneLayout

    layout = SceneLayout.of(args.scene, args.root).require()
    if args.serve:
        from histscene.review.server import serve

        return serve(layout, args.port)
    if args.accept or args.reject or args.import_path:
        from histscene.review.actions import record_decisions

        counts = record_decisions(
            layout, accept=args.accept, reject=args.reject, import_path=args.import_path, reason=args.reason
        )
        print(f"{layout.decisions}: {json.dumps(counts)}")
        return 0
    from histscene.review.page import write_review_page

    print(write_review_page(layout))
    return 0


def _table3(args) -> int:
    from histscene.layout import SceneLayout
    from histscene.review.table3 import table3_rows, to_latex, to_markdown

    rows = table3_rows([SceneLayout.of(s, args.root).require() for s in args.scenes], historic=args.historic)
    md, tex = to_markdown(rows), to_latex(rows)
    if args.out:
        from histscene.layout import atomic_path

        for name, text in (("table3.md", md), ("table3.tex", tex)):
            with atomic_path(Path(args.out) / name) as tmp:
                tmp.write_text(text)
    print(md)
    print(tex)
    return 0
