"""Per-image token-grid extraction time of every registered backbone on the demo's historic photos.

    nice -n 10 python benchmark/bench_backbones.py [--preset default] [--images 40] [--root DIR] [--threads N]

Renders the demo's historic photos only (histscene.demo.generate, the scene's preset and seed; cached under
--root), then per backbone: construction time, one warm-up image, and the wall time of encoding the images one
at a time (per-image median and mean, seconds) and in one batch (images per second). Backbones whose weights are
not installed are listed with the reason and skipped; nothing is downloaded. DINOv2 runs with its published
weights where `histscene weights dinov2` installed them, otherwise with RANDOMLY INITIALISED weights of the real
architecture (same compute), and the results file says which. Timing only: which backbone localises best is
measured with the localiser, not here. Writes benchmark/results/backbones_<preset>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results"


def demo_historic(preset: str, root: Path) -> list[tuple[str, np.ndarray]]:
    """(image id, RGB uint8) of the demo's historic photos, rendered once into ``root``."""
    from histscene.config import get_scene_config
    from histscene.demo.generate import generate
    from histscene.features import load_image
    from histscene.layout import SceneLayout

    scene = get_scene_config("demo")
    layout = SceneLayout.of(f"bench-backbones-{preset}", root)
    rows = generate(
        layout=layout, origin=(scene.origin.lat, scene.origin.lon, scene.origin.alt), preset_name=preset,
        roles=("historic",),
    )  # fmt: skip
    rows = rows[rows["role"] == "historic"].sort_values("image_id")
    return [(r.image_id, load_image(layout.abs(r.path))) for r in rows.itertuples()]


def time_backbone(name: str, images: list[np.ndarray]) -> dict:
    """Construction, per-image and batched encoding times of backbone ``name`` (seconds, wall clock)."""
    from histscene.features import WeightsUnavailable, load_embedder

    options, note = {}, None
    t0 = time.perf_counter()
    try:
        loaded = load_embedder(name, allow_fallback=False, kind="patch")
    except WeightsUnavailable as err:
        if name != "dinov2":
            return {"skipped": str(err)}
        options, note = {"random_init": True}, f"RANDOM-INIT weights of the real architecture ({err})"
        t0 = time.perf_counter()
        loaded = load_embedder(name, options=options, allow_fallback=False, kind="patch")
    load_s = time.perf_counter() - t0
    enc = loaded.embedder
    enc.encode(images[:1])  # warm-up (lazy kernels, allocator)
    per_image, singles = [], []
    for im in images:
        t = time.perf_counter()
        singles.append(enc.encode([im])[0])
        per_image.append(time.perf_counter() - t)
    t = time.perf_counter()
    batch = enc.encode(images)
    batch_s = time.perf_counter() - t
    return {
        "backbone_used": loaded.name,
        "note": note,
        "weights": enc.describe().get("weights"),
        "description": enc.describe(),
        "grid_shape_HWC": list(batch.shape[1:]),
        # batching must not change a token grid (max |difference|, token units)
        "batch_vs_single_max_abs_diff": float(np.abs(batch - np.stack(singles)).max()),
        "load_s": round(load_s, 3),
        "per_image_s_median": round(float(np.median(per_image)), 4),
        "per_image_s_mean": round(float(np.mean(per_image)), 4),
        "per_image_s_max": round(float(np.max(per_image)), 4),
        "batch_images_per_s": round(len(images) / batch_s, 2),
        "batch_size": getattr(enc, "batch_size", None),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="default", help="demo preset (default: the default demo, 40 historic)")
    ap.add_argument("--images", type=int, default=40, help="at most this many historic photos")
    ap.add_argument("--root", type=Path, default=Path("histscene-data"), help="where the demo photos are rendered")
    ap.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--backbones", nargs="+", help="registry keys (default: every token backbone)")
    ap.add_argument("--out", type=Path, help="results file (default: benchmark/results/backbones_<preset>.json)")
    args = ap.parse_args()
    import torch

    from histscene.features import backbones

    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    photos = demo_historic(args.preset, args.root)[: args.images]
    render_s = time.perf_counter() - t0
    images = [im for _, im in photos]
    sizes = sorted({f"{im.shape[1]}x{im.shape[0]}" for im in images})
    results = {
        "what": "token-grid extraction time per backbone on the demo's historic photos (wall clock, seconds)",
        "demo_preset": args.preset,
        "images": len(images),
        "image_sizes_px": sizes,
        "render_s": round(render_s, 2),
        "machine": {
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "load_average_1min_at_start": round(os.getloadavg()[0], 2),
        },
        "choice": "none: the backbone is chosen later by localisation error with the localiser",
        "backbones": {},
    }
    for name in args.backbones or backbones():
        print(f"{name} ...", flush=True)
        results["backbones"][name] = r = time_backbone(name, images)
        print(f"  {json.dumps({k: v for k, v in r.items() if k != 'description'}, default=str)}", flush=True)
    results["machine"]["load_average_1min_at_end"] = round(os.getloadavg()[0], 2)
    out = args.out or RESULTS / f"backbones_{args.preset}.json"
    from histscene.layout import write_json

    write_json(out, results)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
