"""Rendering a trained scene at any pose and intrinsics, and the scene-level entry points."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from histscene.errors import HistsceneError
from histscene.geometry import Pose
from histscene.layout import SceneLayout, write_json
from histscene.neural.config import TensorfConfig, get_preset
from histscene.neural.data import pinhole_dirs, pixel_rays
from histscene.neural.model import TensoRF
from histscene.neural.rays import build_ray_cache, save_ray_cache
from histscene.neural.train import model_from_checkpoint, pick_device, train


class Renderer:
    """A trained TensoRF, ready to render pinhole views."""

    def __init__(self, model: TensoRF, device: torch.device, meta: dict | None = None):
        self.model = model.eval()
        self.device = device
        self.meta = meta or {}

    @torch.no_grad()
    def render(self, pose: Pose, K: np.ndarray, width: int, height: int, chunk: int = 8192) -> dict:
        """Render at ``pose`` (cam_from_world, ENU, OpenCV axes) with pinhole ``K`` (3x3, pixel centres at +0.5).

        Returns ``rgb`` (H, W, 3) float32 in [0, 1], ``depth`` (H, W) float32 z-depth in metres along the
        optical axis (opacity-normalised expected depth of the box content; NaN where opacity < 0.01) and
        ``opacity`` (H, W) float32 in [0, 1] (the share of the pixel explained by the box; the rest is sky /
        far background).
        """
        origins, dirs, z_scale = pixel_rays(pose, pinhole_dirs(K, width, height))
        o = torch.from_numpy(np.ascontiguousarray(origins)).to(self.device)
        d = torch.from_numpy(dirs).to(self.device)
        outs = [self.model.render_rays(o[i : i + chunk], d[i : i + chunk]) for i in range(0, len(o), chunk)]
        rgb = torch.cat([x["rgb"] for x in outs]).cpu().numpy().reshape(height, width, 3)
        acc = torch.cat([x["opacity"] for x in outs]).cpu().numpy().reshape(height, width)
        ray_depth = torch.cat([x["depth"] for x in outs]).cpu().numpy().reshape(height, width)
        with np.errstate(invalid="ignore", divide="ignore"):
            depth = np.where(acc >= 0.01, ray_depth / acc * z_scale.reshape(height, width), np.nan)
        return {"rgb": rgb.astype(np.float32), "depth": depth.astype(np.float32), "opacity": acc.astype(np.float32)}


def load_model(layout: SceneLayout, device: str | None = None) -> tuple[TensoRF, dict]:
    """The scene's trained TensoRF (from ``layout.neural_checkpoint``) and the checkpoint's metadata."""
    path = layout.neural_checkpoint
    if not path.exists():
        raise FileNotFoundError(f"{path}: no trained TensoRF for scene {layout.name!r} (run `histscene neural`)")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if ckpt.get("format") != "histscene-tensorf/1":
        raise HistsceneError(f"{path}: not a histscene TensoRF checkpoint")
    dev = pick_device(device)
    meta = {k: ckpt[k] for k in ("scene", "scene_fingerprint", "config_digest", "step")}
    return model_from_checkpoint(ckpt, dev), meta


def load_renderer(layout: SceneLayout, device: str | None = None) -> Renderer:
    """A :class:`Renderer` of the scene's trained TensoRF (device: CUDA if available)."""
    model, meta = load_model(layout, device)
    return Renderer(model, model.box_min.device, meta)


def build_neural_scene(
    layout: SceneLayout,
    preset: str | TensorfConfig = "cpu",
    *,
    overwrite: bool = False,
    progress: bool = True,
    device: str | None = None,
) -> dict:
    """Train (or resume) the scene's TensoRF, then write its candidate-ray cache. Returns a JSON-able summary.

    ``preset``: a preset name (``histscene.neural.config.PRESETS``) or a :class:`TensorfConfig`.
    """
    cfg = get_preset(preset) if isinstance(preset, str) else preset
    threads = torch.get_num_threads()
    if cfg.cpu_threads and pick_device(device).type == "cpu":
        torch.set_num_threads(cfg.cpu_threads)
    try:
        return _build(layout, cfg, overwrite=overwrite, progress=progress, device=device)
    finally:
        torch.set_num_threads(threads)


def _build(layout: SceneLayout, cfg: TensorfConfig, *, overwrite: bool, progress: bool, device: str | None) -> dict:
    report = train(layout, cfg, overwrite=overwrite, progress=progress, device=device)
    if report["status"] == "interrupted":
        return report
    model, meta = load_model(layout, device)
    cache_ok = layout.ray_cache.exists() and not overwrite and report["status"] == "skipped"
    if cache_ok:
        from histscene.neural.rays import load_ray_cache

        cached = load_ray_cache(layout).params
        cache_ok = cached.get("checkpoint") == meta and cached.get("config") == dataclasses.asdict(cfg.ray_cache)
    if not cache_ok:
        from histscene.io import load_model as load_sfm_model
        from histscene.neural.data import camera_axes

        centres, axes = camera_axes(im for im in load_sfm_model(layout).images.values() if im.has_pose)
        cache = build_ray_cache(model, cfg.ray_cache, progress=progress, viewpoints=centres, view_axes=axes)
        cache.params["checkpoint"] = meta
        save_ray_cache(layout.ray_cache, cache)
    summary = {
        "status": report["status"],
        "preset": cfg.name,
        "heldout_psnr_db": report["heldout"]["psnr_db"],
        "heldout_ssim": report["heldout"]["ssim"],
        "train_minutes": report["train_minutes"],
        "checkpoint": layout.rel(layout.neural_checkpoint),
        "ray_cache": layout.rel(layout.ray_cache),
        "ray_cache_rebuilt": not cache_ok,
    }
    return summary


def render_to_file(
    layout: SceneLayout,
    pose: Pose,
    K: np.ndarray,
    width: int,
    height: int,
    out: str | Path,
    device: str | None = None,
) -> dict:
    """Render one view to an image file (PNG/JPEG by suffix) plus ``<out>.depth.npy`` (z-depth, metres)."""
    import cv2

    res = load_renderer(layout, device).render(pose, K, width, height)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    bgr = cv2.cvtColor((res["rgb"] * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(out), bgr):
        raise HistsceneError(f"{out}: cannot write an image with this suffix (use .png or .jpg)")
    np.save(out.with_suffix(".depth.npy"), res["depth"])
    return {
        "image": str(out),
        "depth": str(out.with_suffix(".depth.npy")),
        "mean_opacity": float(res["opacity"].mean()),
    }


__all__ = ["Renderer", "build_neural_scene", "load_model", "load_renderer", "render_to_file", "write_json"]
