"""CLI verbs ``histscene baseline list`` and ``histscene baseline run NAME SCENE``."""

from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("baseline", help="run a reference submission on a scene (writes predictions.json)")
    verbs = p.add_subparsers(dest="baseline_command", metavar="VERB")
    ls = verbs.add_parser("list", help="list the reference baselines")
    ls.set_defaults(func=_list)
    run = verbs.add_parser("run", help="run one baseline on a built scene")
    run.add_argument("name", help="baseline name (see `histscene baseline list`)")
    run.add_argument("scene", help="scene name (a folder under --root)")
    run.add_argument("--root", help="parent folder of scene folders")
    run.add_argument("--split", default="test")
    run.add_argument("-o", "--out", type=Path, help="predictions file (default: <scene>/predictions/<name>.json)")
    run.add_argument(
        "--backbone",
        help="patch backbone of a neural baseline (default: classical-patch); the method is then named "
        "<name>@<backbone>",
    )
    run.set_defaults(func=_run)
    pub = verbs.add_parser("publish", help="run every baseline on a scene, score them, write the leaderboard")
    pub.add_argument("scene", help="scene name (a folder under --root)")
    pub.add_argument("--root", help="parent folder of scene folders")
    pub.add_argument("--split", default="test")
    pub.add_argument("--only", nargs="+", metavar="NAME", help="these baselines only")
    pub.add_argument(
        "--truth",
        default="auto",
        choices=["auto", "exact", "pipeline"],
        help="truth that scores them: auto (default) = the exact truth where the scene has one (the demo)",
    )
    pub.add_argument(
        "--backbone",
        help="patch backbone of the neural baselines (default: theirs, classical-patch); their rows are then named "
        "<baseline>@<backbone>, beside the rows already under --out",
    )
    pub.add_argument("-o", "--out", type=Path, default=Path("leaderboards"), help="leaderboard folder")
    pub.set_defaults(func=_publish)
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])


def _list(args) -> int:
    from baselines.registry import BASELINES, get_baseline

    for name in BASELINES:
        # a function's own one-line ``summary`` (several rows in one module), else the module's first line
        doc = getattr(get_baseline(name), "summary", None)
        doc = doc or __import__(BASELINES[name].split(":")[0], fromlist=["x"]).__doc__
        print(f"{name:<20} {doc.strip().splitlines()[0] if doc else ''}")
    return 0


def _run(args) -> int:
    from baselines.registry import DEFAULT_BACKBONE, NEEDS_NEURAL_SCENE, backbone_row, run_baseline
    from histscene.errors import HistsceneError
    from histscene.layout import SceneLayout

    if args.backbone and args.backbone != DEFAULT_BACKBONE and args.name not in NEEDS_NEURAL_SCENE:
        raise HistsceneError(f"--backbone: baseline {args.name!r} uses no patch backbone")
    options, label = backbone_row(args.name, args.backbone)
    layout = SceneLayout.of(args.scene, args.root)
    out = run_baseline(args.name, layout, split=args.split, out=args.out, label=label, **options)
    root = f" --root {args.root}" if args.root else ""
    print(f"predictions written to {out}\nscore them with: histscene eval {out}{root}")
    return 0


def _publish(args) -> int:
    from baselines.publish import publish
    from histscene.layout import SceneLayout

    result = publish(
        SceneLayout.of(args.scene, args.root), args.out, names=args.only, split=args.split, truth=args.truth,
        backbone=args.backbone,
    )  # fmt: skip
    print(f"leaderboard written to {args.out}: {', '.join(result['files'])}")
    return 0
