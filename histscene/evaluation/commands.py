"""CLI verbs ``eval``, ``leaderboard`` and ``convert``."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

from histscene.errors import HistsceneError


def register(sub) -> None:
    p = sub.add_parser(
        "eval",
        help="score a predictions file against a split's ground truth",
        description="Validate and score a histscene-predictions/1 file (cam_from_world, quaternion w,x,y,z, "
        "scene ENU frame, metres). Writes summary.json and per_query.csv to --out (default: the folder "
        "<predictions stem>-eval next to the predictions file).",
    )
    p.add_argument("predictions", help="predictions JSON (format histscene-predictions/1)")
    p.add_argument("--root", default=None, help="parent folder of the scene folders (default: $HISTSCENE_ROOT)")
    p.add_argument("--scene", default=None, help="score this scene only (default: every scene in the file)")
    p.add_argument("--split", default="test", help="ground-truth split (default: test)")
    p.add_argument(
        "--out",
        default=None,
        help="folder for summary.json and per_query.csv (default: <predictions stem>-eval/ "
        "next to the predictions file)",
    )
    p.add_argument(
        "--truth",
        default="auto",
        choices=["auto", "exact", "pipeline"],
        help="which truth scores a scene: auto (default) = the exact truth where the scene has one (the demo: "
        "gt/<split>-exact.json), else the pipeline's ground truth gt/<split>.json; exact; pipeline",
    )
    p.add_argument(
        "--sigma-k",
        type=float,
        default=None,
        help="judge a query at a threshold only where threshold >= k * sigma of its ground truth (default 3)",
    )
    p.add_argument("--json", action="store_true", help="print the summary JSON instead of the table")
    p.set_defaults(func=_eval)

    p = sub.add_parser(
        "leaderboard",
        help="tables (Markdown, LaTeX, CSV, HTML) and cumulative plots from evaluator summaries",
        description="Build leaderboard files from summary.json files only: README.md, table2_mte_mae.tex, "
        "table4_recall.tex, results.csv, index.html, plots/cumulative_<scene>.{png,svg} (and paper_tables.md "
        "with --paper-tables).",
    )
    p.add_argument("summaries", nargs="+", help="summary.json files written by histscene eval")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-plots", action="store_true", help="skip the cumulative error plots")
    p.add_argument(
        "--paper-tables",
        action="store_true",
        help="also write paper_tables.md: the paper's Tables 2 and 4 beside the summaries whose method is a "
        "baseline name (as `histscene baseline publish` does)",
    )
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


def default_out_dir(predictions: str | os.PathLike) -> Path:
    """Where ``histscene eval`` writes without --out: ``<predictions stem>-eval/`` next to the file."""
    p = Path(predictions)
    return p.parent / f"{p.stem}-eval"


def _eval(args) -> int:
    from histscene.evaluation import DEFAULT_THRESHOLDS, evaluate, format_summary
    from histscene.evaluation.text import dumps_strict, terminal

    th = DEFAULT_THRESHOLDS
    if args.sigma_k is not None:
        if not (args.sigma_k >= 0 and args.sigma_k < float("inf")):
            raise HistsceneError(f"--sigma-k {args.sigma_k}: must be a finite number >= 0")
        th = dataclasses.replace(th, sigma_k=args.sigma_k)
    out = Path(args.out) if args.out is not None else default_out_dir(args.predictions)
    summary = evaluate(
        args.predictions, root=args.root, scene=args.scene, split=args.split, out_dir=out, thresholds=th,
        truth=args.truth,
    )  # fmt: skip
    if args.json:  # stdout is the JSON alone; the warnings (also inside it) go to stderr
        for w in summary["convention_warnings"] + summary["warnings"]:
            print(f"warning: {terminal(w)}", file=sys.stderr)
        _print(dumps_strict(summary))
    else:
        _print(f"{format_summary(summary)}\n\nwrote {out / 'summary.json'} and {out / summary['per_query']}")
    return 0


def _print(text: str) -> None:
    """Print to stdout; a reader that closed the pipe early (``| head -1``) ends the output quietly."""
    try:
        print(text)
        sys.stdout.flush()
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # Python's own flush at exit must not fail again


def _leaderboard(args) -> int:
    from histscene.evaluation.leaderboard import build_leaderboard

    res = build_leaderboard(args.summaries, args.out, plots=not args.no_plots, paper_tables=args.paper_tables)
    _print("\n".join(f"wrote {args.out}/{f}" for f in res["files"]))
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
