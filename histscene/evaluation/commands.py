"""CLI verbs ``eval``, ``leaderboard`` and ``convert``."""

from __future__ import annotations

import argparse
import json


def register(sub) -> None:
    p = sub.add_parser(
        "eval",
        help="score a predictions file against a split's ground truth",
        description="Validate and score a histscene-predictions/1 file (cam_from_world, quaternion w,x,y,z, "
        "scene ENU frame, metres). Writes summary.json and per_query.csv to --out.",
    )
    p.add_argument("predictions", help="predictions JSON (format histscene-predictions/1)")
    p.add_argument("--root", default=None, help="parent folder of the scene folders (default: $HISTSCENE_ROOT)")
    p.add_argument("--scene", default=None, help="score this scene only (default: every scene in the file)")
    p.add_argument("--split", default="test", help="ground-truth split (default: test)")
    p.add_argument("--out", default=None, help="folder for summary.json and per_query.csv")
    p.add_argument("--json", action="store_true", help="print the summary JSON instead of the table")
    p.set_defaults(func=_eval)

    p = sub.add_parser(
        "leaderboard",
        help="tables (Markdown, LaTeX, CSV, HTML) and cumulative plots from evaluator summaries",
        description="Build leaderboard files from summary.json files only: README.md, table2_mte_mae.tex, "
        "table4_recall.tex, results.csv, index.html, plots/cumulative_<scene>.{png,svg}.",
    )
    p.add_argument("summaries", nargs="+", help="summary.json files written by histscene eval")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-plots", action="store_true", help="skip the cumulative error plots")
    p.set_defaults(func=_leaderboard)

    p = sub.add_parser(
        "convert",
        help="convert pose files (long-term localisation, COLMAP images.txt, kapture) to predictions",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="""Convert a pose file to histscene-predictions/1.

Input frame conventions (all world-to-camera = cam_from_world, OpenCV camera axes; the poses
must already be in the scene's ENU frame, metres):
  ltl      'name qw qx qy qz tx ty tz' per line (Aachen Day-Night / RobotCar Seasons submissions)
  colmap   COLMAP images.txt: 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME' + a 2D-points line
  kapture  trajectories.txt 'timestamp, device_id, qw, qx, qy, qz, tx, ty, tz' (world-to-device,
           device = camera); image names from --records records_camera.txt, else the device id
A name maps to '<scene>/<prefix><stem>': 'query/demo-h003.jpg' with --scene demo -> 'demo/demo-h003'.
Queries absent from the input are simply missing (they count as failures when scored).""",
    )
    p.add_argument("input", help="pose file")
    p.add_argument("--from", dest="fmt", required=True, choices=["ltl", "colmap", "kapture"], help="input format")
    p.add_argument("--scene", required=True, help="scene name used in the query ids")
    p.add_argument("--prefix", default="", help="prepended to every stem to make the image id (e.g. 'local-')")
    p.add_argument("--records", default=None, help="kapture records_camera.txt (maps timestamps to images)")
    p.add_argument("--method", required=True, help="method name written into the predictions")
    p.add_argument("--out", required=True, help="predictions JSON to write")
    p.set_defaults(func=_convert)


def _eval(args) -> int:
    from histscene.evaluation import evaluate, format_summary

    summary = evaluate(args.predictions, root=args.root, scene=args.scene, split=args.split, out_dir=args.out)
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    if args.out:
        print(f"\nwrote {args.out}/summary.json and {args.out}/{summary['per_query']}")
    return 0


def _leaderboard(args) -> int:
    from histscene.evaluation.leaderboard import build_leaderboard

    res = build_leaderboard(args.summaries, args.out, plots=not args.no_plots)
    print("\n".join(f"wrote {args.out}/{f}" for f in res["files"]))
    return 0


def _convert(args) -> int:
    from histscene.evaluation.convert import convert

    res = convert(
        args.input,
        fmt=args.fmt,
        scene=args.scene,
        method=args.method,
        out=args.out,
        prefix=args.prefix,
        records=args.records,
    )
    print(f"wrote {res['written']} ({res['entries']} entries)")
    return 0
