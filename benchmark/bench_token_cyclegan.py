"""Training time per step of the token CycleGAN presets on this machine, extrapolated to the preset's steps.

    nice -n 10 python benchmark/bench_token_cyclegan.py [--preset cpu] [--steps 40] [--shape 16 16 384]

Trains ``--steps`` steps of the preset on SYNTHETIC token grids of the given shape (40 historic, 80 target grids,
seeded Gaussian: the compute of a step does not depend on the values) and reports seconds per step and the
extrapolated wall time of the preset's full run, and the process CPU time per step (what an unshared
machine would need: on the shared CPU the wall time is dominated by other jobs). Timing only, no quality figure. Writes
benchmark/results/token_cyclegan_<preset>_<H>x<W>x<C>.json.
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu", help="token CycleGAN preset (tiny / cpu / full)")
    ap.add_argument("--steps", type=int, default=40, help="steps to time")
    ap.add_argument("--shape", type=int, nargs=3, default=[16, 16, 384], metavar=("H", "W", "C"))
    ap.add_argument("--out", type=Path, help="results file")
    args = ap.parse_args()
    import torch

    from histscene.adapt import get_preset, train_token_cyclegan
    from histscene.layout import write_json

    full = get_preset(args.preset)
    cfg = dataclasses.replace(full, steps=args.steps, log_every=max(1, args.steps // 4), decay_from=1.0)
    rng = np.random.default_rng(0)
    hist = rng.standard_normal((40, *args.shape)).astype(np.float32)
    targ = rng.standard_normal((80, *args.shape)).astype(np.float32)
    load0 = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    model = train_token_cyclegan(hist, targ, scene="synthetic", backbone="synthetic", config=cfg)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    per_step = wall / args.steps
    shape = "x".join(str(v) for v in args.shape)
    results = {
        "what": "token CycleGAN training wall time per step on synthetic token grids (seconds)",
        "preset": args.preset,
        "grid_shape_HWC": args.shape,
        "timed_steps": args.steps,
        "seconds_per_step": round(per_step, 4),
        # CPU time of this process (all its threads): what an unshared machine would need, roughly
        "cpu_seconds_per_step": round(cpu / args.steps, 4),
        "preset_steps": full.steps,
        "extrapolated_preset_minutes": round(per_step * full.steps / 60, 1),
        "extrapolated_preset_cpu_minutes": round(cpu / args.steps * full.steps / 60, 1),
        "device": str(next(model.g_hm.parameters()).device),
        "parameters": {k: sum(p.numel() for p in getattr(model, k).parameters()) for k in ("g_hm", "d_m")},
        "machine": {
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
            "torch_threads": cfg.cpu_threads or torch.get_num_threads(),
            "load_average_1min_at_start": round(load0, 2),
            "load_average_1min_at_end": round(os.getloadavg()[0], 2),
        },
    }
    out = args.out or RESULTS / f"token_cyclegan_{args.preset}_{shape}.json"
    write_json(out, results)
    print(results)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
