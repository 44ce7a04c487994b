"""No adaptation and HistReNeRF as the demo's historic degradation grows: where adaptation starts to pay.

    nice -n 5 python benchmark/bench_degradation.py --scene demo --root ROOT --strengths 0 0.5 1 \\
        --localiser cpu --translator cpu [--work DIR] [--out benchmark/results/degradation_demo_cpu.json]

``ROOT/<scene>`` is a built demo with its neural scene (``histscene neural``). The strength s is how strongly the
old photographic process applies (histscene.demo.photo.historic_look): 1 is the demo as generated (blur, faded
tone curve, lifted blacks, vignetting, grain, specks, scratches, sepia), 0 an ideal monochrome print of the same
view. The historic epoch's own scene (what stood there then) is the same at every strength.

For each s < 1, a copy of the scene folder under ``WORK/strength-<s>/<scene>`` (default WORK: ``ROOT/../
<scene>-degradation``) gets every historic photo re-rendered at s from the scene's own generator record
(``demo_truth/scene.json``): the same views, crops, paper borders and intrinsics, drawn from the same random
numbers; only the defects change. Everything else is the built scene's, as hard links: the splits and test
queries, the SfM model, the neural scene and the localiser checkpoint, which was trained on contemporary frames
only and is reused, not retrained (its record says ``skipped``). The feature cache is copied (its entries carry
each image's SHA-256, so re-rendered photos are encoded again). The token CycleGAN is trained for each strength
on that strength's historic-train photos. At s = 1 the scene folder itself is used, after checking that the
generator reproduces its first historic photos byte for byte.

Rows per strength: ``no_adaptation`` and ``histrenerf``, scored against the exact truth, with HistReNeRF's paired
gain over no adaptation (``bench_pixel_rows.paired_gain``: relative fall of MTE and MAE over the queries both
localised, 95 % bootstrap interval). Writes ``benchmark/results/degradation_<scene>_<localiser>.json``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_pixel_rows import backbone_tag, paired_gain, run_row  # noqa: E402

RESULTS = Path(__file__).parent / "results"
ROWS = ("no_adaptation", "histrenerf")
NOT_SHARED = {"adapt", "predictions", "eval", "features"}  # made per strength (features: copied, not linked)


def _historic_shots(layout):
    """The generator's (scene, preset, seed, historic shots by image id) from the scene's truth record."""
    from histscene.demo.generate import get_preset, plan_shots
    from histscene.demo.world import build_scene
    from histscene.layout import read_json

    gen = read_json(layout.truth_scene)["generator"]
    preset, seed = get_preset(gen["preset"]), int(gen["seed"])
    world = build_scene(seed)
    shots = {s.image_id: s for s in plan_shots(world, preset, seed) if s.role == "historic"}
    return world, preset, seed, shots


def _jpeg(world, shot, preset, seed, strength: float) -> bytes:
    from histscene.demo.generate import encode_shot

    return encode_shot(world, shot, preset, seed, strength=strength)[0]


def _historic_paths(layout) -> dict[str, Path]:
    from histscene.build.ingest import read_manifest

    return {r.image_id: layout.abs(r.path) for r in read_manifest(layout, "historic").itertuples()}


def _check_reproduces(layout, n: int = 2) -> dict:
    """The generator at strength 1 gives the build's own bytes for the first ``n`` historic photos."""
    world, preset, seed, shots = _historic_shots(layout)
    paths = _historic_paths(layout)
    checked = sorted(paths)[:n]
    same = {i: _jpeg(world, shots[i], preset, seed, 1.0) == paths[i].read_bytes() for i in checked}
    if not all(same.values()):
        raise SystemExit(f"{layout.dir}: the generator does not reproduce its historic photos at strength 1: {same}")
    return {"images_checked": checked, "byte_identical": True}


def _strength_copy(src, work: Path, strength: float):
    """A copy of scene folder ``src`` under ``work`` with every historic photo re-rendered at ``strength``."""
    from tqdm import tqdm

    from histscene.layout import SceneLayout, atomic_path

    dst = work / f"strength-{strength:.2f}" / src.name
    if dst.exists():
        shutil.rmtree(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(src.dir, dst, copy_function=os.link, ignore=lambda d, names: (
        [n for n in names if n in NOT_SHARED] if Path(d) == src.dir else []))  # fmt: skip
    if (src.dir / "features").exists():
        shutil.copytree(src.dir / "features", dst / "features")
    layout = SceneLayout.of(src.name, dst.parent)
    world, preset, seed, shots = _historic_shots(layout)
    paths = _historic_paths(layout)
    t0 = time.perf_counter()
    for image_id, path in tqdm(sorted(paths.items()), desc=f"historic photos at strength {strength:g}", unit="img"):
        data = _jpeg(world, shots[image_id], preset, seed, strength)
        with atomic_path(path) as tmp:  # a new file: the build's own image (a hard link) is left as it was
            tmp.write_bytes(data)
    return layout, {"historic_photos": len(paths), "render_seconds": round(time.perf_counter() - t0, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="demo")
    ap.add_argument("--root", required=True, help="parent of the built scene folder (with its neural scene)")
    ap.add_argument("--strengths", type=float, nargs="+", default=[0.0, 0.5, 1.0])
    ap.add_argument("--localiser", default="cpu", help="localiser preset (its checkpoint is reused)")
    ap.add_argument("--translator", default="cpu", help="token CycleGAN preset")
    ap.add_argument("--backbone", default="classical-patch", help="token backbone of both rows (histscene.features)")
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    ap.add_argument("--work", type=Path, help="where the copies go (default ROOT/../<scene>-degradation)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    from histscene.layout import SceneLayout, write_json

    base = SceneLayout.of(args.scene, args.root)
    if not base.truth_scene.exists():
        raise SystemExit(f"{base.dir}: no demo_truth/scene.json: this ablation needs a demo scene (histscene build)")
    for s in args.strengths:
        if not 0 <= s <= 1:
            raise SystemExit(f"--strengths: {s} is outside [0, 1]")
    work = args.work or base.dir.parent.parent / f"{args.scene}-degradation"
    load0 = os.getloadavg()[0]
    tag = backbone_tag(args.backbone)
    out = args.out or RESULTS / f"degradation_{args.scene}_{args.localiser}{tag.replace('@', '_')}.json"
    results = {
        "what": f"no_adaptation and histrenerf on {args.scene} with the historic photos' photographic defects at "
        f"each strength (0: none, 1: as generated); localiser {args.localiser} (trained once, on contemporary "
        f"frames), token CycleGAN {args.translator} (trained per strength); backbone {args.backbone}; MTE metres, "
        "MAE degrees, exact truth",
        "backbone": args.backbone,
        "command": "python benchmark/bench_degradation.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "strengths": {},
    }
    # strength 1 first: the built scene trains (or reuses) the localiser that every copy then links to
    for s in sorted(set(args.strengths), reverse=True):
        if s == 1.0:
            layout, made = base, _check_reproduces(base)
        else:
            layout, made = _strength_copy(base, work, s)
        rows = {}
        for name in args.rows:
            rows[name] = run_row(layout, name, localiser=args.localiser, translator=args.translator,
                                 backbone=args.backbone)  # fmt: skip
            print(f"strength {s:g} {name}: MTE {rows[name]['mte_m']:.2f} m, MAE {rows[name]['mae_deg']:.2f}°",
                  flush=True)  # fmt: skip
        gain = None
        if set(ROWS) <= set(args.rows):
            gain = paired_gain(layout.dir / "eval" / f"no_adaptation{tag}", layout.dir / "eval" / f"histrenerf{tag}")
        results["strengths"][f"{s:g}"] = {"scene_dir": str(layout.dir), "images": made, "rows": rows,
                                          "histrenerf_gain_over_no_adaptation": gain}  # fmt: skip
        results["load_average_1min"] = {"start": round(load0, 2), "end": round(os.getloadavg()[0], 2)}
        write_json(out, results)  # after every strength: an interrupted run keeps what it measured
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
