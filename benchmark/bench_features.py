"""Embedding throughput per backbone on this CPU, and the filter stage on the default demo.

    nice -n 10 python benchmark/bench_features.py [--images 16] [--skip-demo] [--skip-throughput]

CLIP and DINOv2 run with RANDOMLY INITIALISED weights of the real architectures (ViT-B-32 via open_clip,
vit_small_patch14_dinov2 via timm): real weights cannot be downloaded here; the compute is the same.
Writes benchmark/results/features.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results" / "features.json"

BACKBONES = {  # registry key -> constructor options (random-init for the learned ones)
    "clip": {"random_init": True},
    "dinov2": {"random_init": True},
    "classical-global": {},
    "classical-patch": {},
}


def throughput(name: str, options: dict, images: list[np.ndarray]) -> dict:
    import torch

    from histscene.features import load_embedder

    t0 = time.perf_counter()
    loaded = load_embedder(name, options=options, allow_fallback=False)
    load_s = time.perf_counter() - t0
    loaded.embedder.encode(images[:2])  # warm-up
    t0 = time.perf_counter()
    out = loaded.embedder.encode(images)
    dt = time.perf_counter() - t0
    return {
        "images_per_s": len(images) / dt,
        "seconds": dt,
        "images": len(images),
        "load_s": load_s,
        "output_shape": list(out.shape[1:]),
        "weights": loaded.embedder.describe().get("weights"),
        "torch_threads": torch.get_num_threads(),
    }


def demo_filter(root: Path) -> dict:
    try:
        from histscene.sources import demo  # noqa: F401
    except ModuleNotFoundError:
        return {"skipped": "histscene.sources.demo is not available in this checkout"}
    import pandas as pd

    from histscene.build.filter_targets import filter_targets
    from histscene.config import get_scene_config
    from histscene.layout import SceneLayout, write_parquet

    scene = get_scene_config("demo")
    layout = SceneLayout.of(scene.name, root)
    t0 = time.perf_counter()
    rows = demo.ingest(scene=scene, source=scene.sources[0], layout=layout)
    ingest_s = time.perf_counter() - t0
    for role in ("contemporary", "historic"):
        write_parquet(layout.manifest(role), rows[rows["role"] == role].reset_index(drop=True))
    from histscene.features.truth import selection_quality

    results = {"ingest_s": ingest_s, "quality": "histscene.features.truth.selection_quality (demo truth)"}
    for embedder in ("clip", "classical-global", "classical-gradient"):
        for run in ("cold", "cached"):
            t0 = time.perf_counter()
            report = filter_targets(scene=scene, layout=layout, embedder=embedder)
            results[f"{embedder}_{run}_s"] = time.perf_counter() - t0
        results[embedder] = {k: report[k] for k in ("embedder_used", "fallback", "threshold", "counts")}
        results[embedder]["selection_quality"] = selection_quality(layout)
    results["classical-patch"] = patch_quality(layout)
    _ = pd
    return results


def patch_quality(layout) -> dict:
    """classical-patch on the demo: ROC AUC (sees_landmark) of nearest-historic similarity of mean-pooled
    tokens, and of patch matching (mean of the top 10 % of each contemporary token's best cosine to any
    historic token)."""
    from histscene.features import encode_cached, load_embedder
    from histscene.features.base import l2_normalise
    from histscene.features.scene import scene_images
    from histscene.features.truth import roc_auc, truth_labels

    truth = truth_labels(layout)
    enc = load_embedder("classical-patch").embedder
    t0 = time.perf_counter()
    feats = {}
    for role in ("contemporary", "historic"):
        f, _ = encode_cached(enc, scene_images(layout, role), cache_root=layout.feature_cache_dir)
        feats[role] = f
    seconds = time.perf_counter() - t0
    c_ids = sorted(feats["contemporary"])
    tc = np.stack([feats["contemporary"][i] for i in c_ids])
    th = np.stack(list(feats["historic"].values()))
    labels = np.array([truth[i] for i in c_ids], bool)
    mc, mh = l2_normalise(tc.mean((1, 2))), l2_normalise(th.mean((1, 2)))
    flat_h = th.reshape(-1, th.shape[-1])
    match = []
    for x in tc.reshape(len(tc), -1, tc.shape[-1]):
        best = np.sort((x @ flat_h.T).max(1))
        match.append(best[-max(1, len(best) // 10) :].mean())
    return {
        "encode_s": seconds,
        "roc_auc_meanpool_nearest": roc_auc((mc @ mh.T).max(1), labels),
        "roc_auc_patch_match_top10pct": roc_auc(np.array(match), labels),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=int, default=16, help="images per backbone (640x480 RGB)")
    parser.add_argument("--skip-demo", action="store_true")
    parser.add_argument("--skip-throughput", action="store_true", help="keep the throughput of the last results")
    parser.add_argument("--root", help="scene root for the demo run (default: a temporary folder)")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    images = [(rng.random((480, 640, 3)) * 255).astype(np.uint8) for _ in range(args.images)]
    result = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "processor": platform.processor()},
        "note": "clip and dinov2 use random-init weights of the real architectures (no downloads possible)",
        "throughput": {},
    }
    if args.skip_throughput and RESULTS.exists():
        result["throughput"] = json.loads(RESULTS.read_text()).get("throughput", {})
    for name, options in BACKBONES.items():
        if args.skip_throughput:
            break
        result["throughput"][name] = throughput(name, options, images)
        print(name, f"{result['throughput'][name]['images_per_s']:.2f} images/s")
    if not args.skip_demo:
        with tempfile.TemporaryDirectory() as tmp:
            result["demo_filter"] = demo_filter(Path(args.root) if args.root else Path(tmp))
        print(json.dumps(result["demo_filter"], indent=1, default=str))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2, default=str) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
