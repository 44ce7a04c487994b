"""A qualitative figure like the paper's Fig. 3, one row per test query of a built scene:

    python benchmark/fig_pixel.py --scene demo-tiny --root ROOT [--row no_adaptation] [--out FILE.png]

columns: the historic photo; each translation saved by the pixel baselines (``<scene>/adapt/translated/*``);
the TensoRF render at ``--row``'s estimated pose (``<scene>/predictions/<row>.json``) and at its ``+inerf``
pose (``<row>+inerf.json``), both with the intrinsics the +inerf rows assume (baselines.pixel); the render at the
reference pose with the reference intrinsics (``reveal_test_poses``: analysis only). A missing predictions file
or translation leaves its column out (named in the printed summary). Writes
benchmark/results/fig_pixel_<scene>.png by default.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results"


def _render(renderer, pose, K, w, h):
    return renderer.render(pose, K, w, h)["rgb"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", required=True)
    ap.add_argument("--root")
    ap.add_argument("--row", default="no_adaptation", help="the row whose poses before / after iNeRF are rendered")
    ap.add_argument("--width", type=int, default=160, help="render width (px)")
    ap.add_argument("--dpi", type=int, default=110, help="resolution of the written figure (70 keeps 15 rows ~2 MB)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from baselines.pixel import assumed_intrinsics
    from histscene.data import Scene
    from histscene.evaluation import load_predictions

    scene = Scene.open(args.scene, args.root, reveal_test_poses=True)
    renderer = scene.renderer()
    trans_dirs = sorted(p for p in (scene.layout.dir / "adapt" / "translated").glob("*") if p.is_dir())
    preds = {}
    for name in (args.row, f"{args.row}+inerf"):
        path = scene.layout.dir / "predictions" / f"{name}.json"
        if path.exists():
            p = load_predictions(path)
            preds[name] = {q: (r, t) for q, r, t in zip(p.ids, p.rotations, p.translations, strict=True)}
        else:
            print(f"left out: {path} (run `histscene baseline run {name} {args.scene}`)")
    cols = ["historic"] + [d.name for d in trans_dirs] + [f"{n} render" for n in preds] + ["reference render"]
    fig, axes = plt.subplots(len(scene.test), len(cols), figsize=(2.2 * len(cols), 1.9 * len(scene.test)),
                             squeeze=False)  # fmt: skip
    from histscene.geometry import Pose

    for i, q in enumerate(scene.test):
        img = q.load()
        w = args.width
        h = round(img.shape[0] * w / img.shape[1])
        panels = [img]
        for d in trans_dirs:
            f = d / f"{q.image_id}.png"
            panels.append(plt.imread(f) if f.exists() else None)
        K_assumed, _ = assumed_intrinsics(scene, w, h)
        for name in preds:
            r, t = preds[name].get(q.query_id, (None, None))
            ok = r is not None and np.isfinite(r).all() and np.isfinite(t).all()
            panels.append(_render(renderer, Pose(np.asarray(r), np.asarray(t)), K_assumed, w, h) if ok else None)
        K = q.intrinsics.K.copy()
        K[0] *= w / q.intrinsics.width
        K[1] *= h / q.intrinsics.height
        panels.append(_render(renderer, q.cam_from_world, K, w, h))
        for j, (ax, panel) in enumerate(zip(axes[i], panels, strict=True)):
            ax.axis("off")
            if panel is not None:
                ax.imshow(panel)
            if i == 0:
                ax.set_title(cols[j], fontsize=7)
    fig.suptitle(f"{args.scene}: historic query, translations, renders at {args.row} before / after iNeRF "
                 "(assumed intrinsics), reference render", fontsize=8)  # fmt: skip
    out = args.out or RESULTS / f"fig_pixel_{args.scene}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=args.dpi, bbox_inches="tight")
    print(f"wrote {out} ({len(scene.test)} queries, columns: {', '.join(cols)})")


if __name__ == "__main__":
    main()
