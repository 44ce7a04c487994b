"""Training time per step of a pixel-space translation preset on this machine, extrapolated to its steps;
optionally iNeRF seconds per query on a built scene.

    nice -n 10 python benchmark/bench_pixel.py [--model cyclegan] [--preset cpu] [--steps 20] [--threads N]
    nice -n 10 python benchmark/bench_pixel.py --inerf demo-tiny --root ROOT [--inerf-preset cpu]

Translation: ``--steps`` steps of the preset on SYNTHETIC images (12 per domain, 240 x 320 px, seeded noise:
the compute of a step does not depend on the values); seconds per step (wall and process CPU) and the
extrapolated minutes of the preset's full run. iNeRF: refines a 0.3 m / 2 deg perturbation of the first posed
contemporary frame of the scene (target: the render at its SfM pose) and reports the seconds. Timing only, no
quality figure; the load average is recorded at start and end (on a shared machine the wall time is not a
speed figure). Writes benchmark/results/pixel_<model>_<preset>.json or inerf_<scene>_<preset>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results"


def _machine(threads: int, load0: float) -> dict:
    import torch

    return {
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": threads,
        "load_average_1min_at_start": round(load0, 2),
        "load_average_1min_at_end": round(os.getloadavg()[0], 2),
    }


def bench_translation(args) -> tuple[dict, Path]:
    import torch

    from histscene.adapt.pixel import get_preset, train_translator

    full = get_preset(args.model, args.preset)
    cfg = dataclasses.replace(full, steps=args.steps, decay_from=1.0, min_images=1)
    if args.threads:
        cfg = dataclasses.replace(cfg, cpu_threads=args.threads)
    rng = np.random.default_rng(0)
    hist = [rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in range(12)]
    targ = [rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in range(12)]
    load0 = os.getloadavg()[0]
    c0 = time.process_time()
    tr = train_translator(hist, targ, scene="synthetic", config=cfg)
    cpu = time.process_time() - c0
    per_step = tr.train_seconds / args.steps
    results = {
        "what": f"{args.model} training wall time per step on synthetic images (seconds), preset {args.preset}",
        "model": args.model,
        "preset": args.preset,
        "size_px": full.size,
        "timed_steps": args.steps,
        "seconds_per_step": round(per_step, 4),
        "cpu_seconds_per_step": round(cpu / args.steps, 4),  # all threads of this process (includes set-up)
        "preset_steps": full.steps,
        "extrapolated_preset_minutes": round(per_step * full.steps / 60, 1),
        "extrapolated_preset_cpu_minutes": round(cpu / args.steps * full.steps / 60, 1),
        "target_minutes": 15,
        "parameters": sum(p.numel() for p in tr.model.parameters()),
        "machine": _machine(cfg.cpu_threads or torch.get_num_threads(), load0),
    }
    return results, RESULTS / f"pixel_{args.model}_{args.preset}.json"


def bench_inerf(args) -> tuple[dict, Path]:
    import torch

    from histscene.data import Scene
    from histscene.geometry import rotation_angle_deg
    from histscene.localise.inerf import apply_twist, get_preset, refine

    if args.threads:
        torch.set_num_threads(args.threads)
    scene = Scene.open(args.inerf, args.root)
    renderer = scene.renderer()
    frame = next(f for f in scene.contemporary if f.cam_from_world is not None)
    cfg = get_preset(args.inerf_preset)
    w = min(cfg.max_side, frame.width)
    h = round(frame.height * w / frame.width)
    K = frame.intrinsics.K.copy()
    K[0] *= w / frame.width
    K[1] *= h / frame.height
    truth = frame.cam_from_world
    target = renderer.render(truth, K, w, h)["rgb"]
    xi = np.concatenate([[0.3, 0.0, 0.0], np.radians(2.0) * np.array([0.0, 0.0, 1.0])])
    start = apply_twist(truth, xi)
    load0 = os.getloadavg()[0]
    res = refine(renderer, target, K, start, cfg)
    rec = {k: v for k, v in res.record.items() if k != "history"}
    results = {
        "what": f"iNeRF seconds per query (preset {cfg.name}) on {args.inerf}'s neural scene",
        "scene": args.inerf,
        "seconds_per_query": round(rec["seconds"], 2),
        "target_seconds": 10,
        "start_error": {"m": 0.3, "deg": 2.0},
        "final_error": {
            "m": round(float(np.linalg.norm(res.pose.centre - truth.centre)), 3),
            "deg": round(float(rotation_angle_deg(res.pose.rotation, truth.rotation)), 3),
        },
        "record": rec,
        "machine": _machine(torch.get_num_threads(), load0),
    }
    return results, RESULTS / f"inerf_{args.inerf}_{cfg.name}.json"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="cyclegan", help="cyclegan / cut / unit / munit")
    ap.add_argument("--preset", default="cpu", help="translation preset (tiny / cpu / full)")
    ap.add_argument("--steps", type=int, default=20, help="steps to time")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: the preset's cpu_threads)")
    ap.add_argument("--inerf", metavar="SCENE", help="time iNeRF on this built scene instead")
    ap.add_argument("--root", help="parent folder of scene folders (with --inerf)")
    ap.add_argument("--inerf-preset", default="cpu")
    ap.add_argument("--out", type=Path, help="results file")
    args = ap.parse_args()
    from histscene.layout import write_json

    results, out = bench_inerf(args) if args.inerf else bench_translation(args)
    out = args.out or out
    write_json(out, results)
    print(results)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
