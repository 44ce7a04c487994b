"""CLI verbs of the neural scene: ``histscene neural`` (train + ray cache) and ``histscene render``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from histscene.errors import HistsceneError
from histscene.neural.config import PRESETS


def _layout(args):
    from histscene.layout import SceneLayout

    return SceneLayout.of(args.scene, args.root)


def _neural(args) -> int:
    from histscene.neural.render import build_neural_scene

    summary = build_neural_scene(_layout(args), args.preset, overwrite=args.overwrite, device=args.device)
    print(json.dumps(summary, indent=2))
    return 0


def _read_pose_file(path: str) -> tuple[list[float], list[float], list[float], list[int]]:
    """A JSON file {qvec_wxyz, tvec, intrinsics: [fx, fy, cx, cy], size: [W, H]}."""
    data = json.loads(Path(path).read_text())
    try:
        return data["qvec_wxyz"], data["tvec"], data["intrinsics"], data["size"]
    except KeyError as err:
        raise HistsceneError(f"{path}: pose file lacks field {err} (need qvec_wxyz, tvec, intrinsics, size)") from None


def _render(args) -> int:
    from histscene.geometry import Pose
    from histscene.neural.render import render_to_file

    if args.pose_file:
        q, t, intr, size = _read_pose_file(args.pose_file)
    else:
        if args.pose is None or args.intrinsics is None or args.size is None:
            raise HistsceneError("give --pose, --intrinsics and --size, or --pose-file")
        q, t, intr, size = args.pose[:4], args.pose[4:], args.intrinsics, args.size
    fx, fy, cx, cy = intr
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    out = render_to_file(
        _layout(args), Pose.from_qt(q, t), K, int(size[0]), int(size[1]), args.output, device=args.device
    )
    print(json.dumps(out, indent=2))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("neural", help="train the scene's TensoRF (resumes) and write its candidate-ray cache")
    p.add_argument("scene", help="scene folder name under --root")
    p.add_argument("--root", help="parent of the scene folders (default $HISTSCENE_ROOT or ./histscene-data)")
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS), help="training preset (default: cpu)")
    p.add_argument("--overwrite", action="store_true", help="discard existing checkpoints and retrain")
    p.add_argument("--device", help="torch device (default: cuda if available, else cpu)")
    p.set_defaults(func=_neural)

    r = subparsers.add_parser(
        "render",
        help="render the trained scene at a pose",
        description="Render RGB (and depth, metres, as <out>.depth.npy) at a cam_from_world pose, ENU frame, "
        "OpenCV axes, quaternion (w, x, y, z); pixel centres at +0.5 (COLMAP convention).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    r.add_argument("scene")
    r.add_argument("--root")
    r.add_argument(
        "--pose",
        type=float,
        nargs=7,
        metavar=("QW", "QX", "QY", "QZ", "TX", "TY", "TZ"),
        help="cam_from_world quaternion (w, x, y, z) and translation (m)",
    )
    r.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"), help="pinhole, px")
    r.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help="image size, px")
    r.add_argument("--pose-file", help="JSON {qvec_wxyz, tvec, intrinsics: [fx, fy, cx, cy], size: [W, H]}")
    r.add_argument("-o", "--output", required=True, help="output image (.png or .jpg)")
    r.add_argument("--device", help="torch device (default: cuda if available)")
    r.set_defaults(func=_render)
