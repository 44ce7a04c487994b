"""Training a TensoRF from a scene's contemporary images, with resume checkpoints and held-out metrics."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from histscene.errors import HistsceneError
from histscene.layout import SceneLayout, atomic_path, write_json
from histscene.neural.config import TensorfConfig, get_preset
from histscene.neural.data import SceneData, View, load_scene
from histscene.neural.model import TensoRF, grid_resolution, grid_span, upsample_schedule

log = logging.getLogger(__name__)
CHECKPOINT_FORMAT = "histscene-tensorf/1"


def pick_device(device: str | None = None) -> torch.device:
    """``device`` if given, else CUDA when available, else the CPU."""
    return torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))


def seed_everything(seed: int) -> None:
    import random

    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 - seeds third-party code that draws from the legacy global state
    torch.manual_seed(seed)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB between images in [0, 1] of the same shape."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else float(-10 * np.log10(mse))


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """SSIM (scikit-image, Gaussian window as in Wang et al. 2004) between (H, W, 3) images in [0, 1]."""
    from skimage.metrics import structural_similarity

    side = min(a.shape[:2])
    win = min(7, side if side % 2 else side - 1)
    return float(structural_similarity(a, b, channel_axis=-1, data_range=1.0, win_size=win, gaussian_weights=win >= 7))


def fit_gain(rendered: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``rendered`` (H, W, 3) times the per-channel gain that best fits ``target`` (least squares), in [0, 1].

    Three numbers per image: the exposure and white balance of a held-out photo, which no model of the
    scene can know (NeRF-W evaluates its appearance codes the same way, fitted on the test image).
    """
    r = rendered.reshape(-1, 3).astype(np.float64)
    t = target.reshape(-1, 3).astype(np.float64)
    gain = (r * t).sum(0) / np.maximum((r * r).sum(0), 1e-12)
    return np.clip(rendered * gain.astype(np.float32), 0, 1)


# --------------------------------------------------------------------------- checkpoints


def check_compatible(ckpt: dict, *, fingerprint: str, cfg: TensorfConfig, path, scene: str) -> None:
    """Raise a clear ValueError when a checkpoint belongs to another scene or another preset."""
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise HistsceneError(f"{path}: not a histscene TensoRF checkpoint (format {ckpt.get('format')!r})")
    if ckpt["scene_fingerprint"] != fingerprint:
        raise HistsceneError(
            f"{path}: checkpoint was trained on another scene ({ckpt.get('scene')!r}, images/poses "
            f"fingerprint {ckpt['scene_fingerprint']}) than {scene!r} ({fingerprint}); remove it or rerun "
            "with overwrite"
        )
    if ckpt["config_digest"] != cfg.digest():
        raise HistsceneError(
            f"{path}: checkpoint was trained with preset {ckpt['config']['name']!r} (digest "
            f"{ckpt['config_digest']}), not {cfg.name!r} ({cfg.digest()}); remove it or rerun with overwrite"
        )


def model_from_checkpoint(ckpt: dict, device: torch.device) -> TensoRF:
    cfg = TensorfConfig.from_dict(ckpt["config"])
    model = TensoRF(cfg, ckpt["box_min"], ckpt["box_max"], ckpt["resolution"], ckpt["num_images"])
    model.alpha_mask = torch.zeros(ckpt["model"]["alpha_mask"].shape)
    model.load_state_dict(ckpt["model"])
    return model.to(device)


def _save(path, payload: dict) -> None:
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(payload, tmp)


# --------------------------------------------------------------------------- rendering helpers


@torch.no_grad()
def render_view(model: TensoRF, view: View, device: torch.device, chunk: int = 8192) -> dict[str, np.ndarray]:
    """Render one dataset view: rgb (H, W, 3), depth (H, W) z-depth metres (NaN: opacity < 0.01), opacity."""
    h, w = view.shape
    o = torch.from_numpy(view.origins).to(device)
    d = torch.from_numpy(view.directions).to(device)
    outs = [model.render_rays(o[i : i + chunk], d[i : i + chunk]) for i in range(0, len(o), chunk)]
    rgb = torch.cat([x["rgb"] for x in outs]).cpu().numpy().reshape(h, w, 3)
    acc = torch.cat([x["opacity"] for x in outs]).cpu().numpy().reshape(h, w)
    ray_depth = torch.cat([x["depth"] for x in outs]).cpu().numpy().reshape(h, w)
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = np.where(acc >= 0.01, ray_depth / acc * view.z_scale.reshape(h, w), np.nan)
    return {"rgb": rgb, "depth": depth.astype(np.float32), "opacity": acc}


def evaluate_views(model: TensoRF, views: list[View], device: torch.device, *, with_ssim: bool = True) -> dict:
    """Held-out metrics: mean PSNR (dB) and SSIM over ``views``, per image too."""
    per = []
    for v in views:
        out = render_view(model, v, device)
        row = {"image": v.name, "psnr_db": psnr(out["rgb"], v.rgb)}
        if with_ssim:
            row["ssim"] = ssim(out["rgb"], v.rgb)
            row["psnr_gain_fitted_db"] = psnr(fit_gain(out["rgb"], v.rgb), v.rgb)
        per.append(row)
    summary = {"num_images": len(per), "psnr_db": float(np.mean([r["psnr_db"] for r in per])) if per else None}
    if with_ssim:  # an unseen photo's exposure / white balance is unknown: the PSNR after fitting them too
        summary["psnr_gain_fitted_db"] = float(np.mean([r["psnr_gain_fitted_db"] for r in per])) if per else None
    if with_ssim:
        summary["ssim"] = float(np.mean([r["ssim"] for r in per])) if per else None
    summary["per_image"] = per
    return summary


# --------------------------------------------------------------------------- training


@dataclass
class _Batches:
    origins: torch.Tensor
    dirs: torch.Tensor
    rgb: torch.Tensor
    image: torch.Tensor

    @classmethod
    def of(cls, views: list[View]) -> _Batches:
        return cls(
            torch.from_numpy(np.concatenate([v.origins for v in views])),
            torch.from_numpy(np.concatenate([v.directions for v in views])),
            torch.from_numpy(np.concatenate([v.rgb.reshape(-1, 3) for v in views])),
            torch.from_numpy(np.concatenate([np.full(v.origins.shape[0], v.index) for v in views])).long(),
        )


def _optimiser(model: TensoRF, cfg: TensorfConfig, lr_scale: float) -> torch.optim.Adam:
    return torch.optim.Adam(
        [
            {"params": model.grid_parameters(), "lr": cfg.lr_grid * lr_scale},
            {"params": model.network_parameters(), "lr": cfg.lr_mlp * lr_scale},
            {"params": model.background_parameters(), "lr": cfg.lr_background * lr_scale},
            {"params": model.gain_parameters(), "lr": cfg.lr_gain * lr_scale},
        ],
        betas=(0.9, 0.99),  # TensoRF
    )


def train(
    layout: SceneLayout,
    cfg: TensorfConfig | str = "cpu",
    *,
    overwrite: bool = False,
    device: str | None = None,
    stop_after: int | None = None,
    progress: bool = True,
    data: SceneData | None = None,
) -> dict:
    """Train (or resume) the scene's TensoRF; write ``layout.neural_checkpoint`` and ``layout.neural_report``.

    An interrupted run (Ctrl-C, a crash, or ``stop_after`` steps in this call) resumes from
    ``layout.neural_partial_checkpoint``; training is seeded and, on the CPU, deterministic, so a resumed run
    ends where an uninterrupted one would. Returns the report (JSON-able), with ``status`` ``done``,
    ``skipped`` (a finished checkpoint of this scene and preset exists) or ``interrupted``.
    """
    cfg = get_preset(cfg) if isinstance(cfg, str) else cfg
    dev = pick_device(device)
    data = data or load_scene(layout, cfg)
    final, partial = layout.neural_checkpoint, layout.neural_partial_checkpoint
    if overwrite:
        for p in (final, partial):
            p.unlink(missing_ok=True)
    if final.exists():
        ckpt = torch.load(final, map_location="cpu", weights_only=False)
        check_compatible(ckpt, fingerprint=data.fingerprint, cfg=cfg, path=final, scene=layout.name)
        report = ckpt["report"] | {"status": "skipped"}
        return report

    seed_everything(cfg.seed)
    schedule = upsample_schedule(cfg)
    model = TensoRF(
        cfg,
        data.box_min,
        data.box_max,
        grid_resolution(data.box_min, data.box_max, cfg.grid_init, grid_span(cfg)),
        data.num_images,
    )
    extent = getattr(model.background, "extent", None)  # the flat-ground backgrounds: their plane / room
    if extent == "ground":
        model.background.set_ground(data.ground_z, data.ground_lo, data.ground_hi)
    elif extent == "room":
        model.background.set_ground(data.ground_z, data.room_lo, data.room_hi, data.room_top)
    model = model.to(dev)
    gen = torch.Generator().manual_seed(cfg.seed)
    decay = cfg.lr_decay_ratio ** (1 / max(1, cfg.steps))
    start, elapsed, curve = 0, 0.0, []
    opt = _optimiser(model, cfg, 1.0)
    if partial.exists():
        ckpt = torch.load(partial, map_location="cpu", weights_only=False)
        check_compatible(ckpt, fingerprint=data.fingerprint, cfg=cfg, path=partial, scene=layout.name)
        model = model_from_checkpoint(ckpt, dev)
        opt = _optimiser(model, cfg, decay ** ckpt["step"])
        opt.load_state_dict(ckpt["optimiser"])
        gen.set_state(ckpt["generator"])
        torch.set_rng_state(ckpt["torch_rng"])
        start, elapsed, curve = ckpt["step"], ckpt["elapsed_s"], ckpt["curve"]
        log.info("resuming %s from step %d (%s)", layout.name, start, partial)

    batches = _Batches.of(data.train)
    eval_views = data.test[: cfg.eval_max_images]

    def payload(step: int, with_opt: bool) -> dict:
        out = {
            "format": CHECKPOINT_FORMAT,
            "scene": layout.name,
            "scene_fingerprint": data.fingerprint,
            "config": cfg.to_dict(),
            "config_digest": cfg.digest(),
            "box_min": data.box_min.tolist(),
            "box_max": data.box_max.tolist(),
            "resolution": model.resolution,
            "num_images": data.num_images,
            "model": {k: v.cpu() for k, v in model.state_dict().items()},
            "step": step,
            "elapsed_s": elapsed,
            "curve": curve,
        }
        if with_opt:
            out |= {"optimiser": opt.state_dict(), "generator": gen.get_state(), "torch_rng": torch.get_rng_state()}
        return out

    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, disable=not progress, desc="tensorf")
    completed = start
    try:
        for step in bar:
            t0 = time.perf_counter()
            if step in cfg.upsample_steps:
                n = schedule[cfg.upsample_steps.index(step)]
                model.upsample(grid_resolution(data.box_min, data.box_max, n, grid_span(cfg)))
                opt = _optimiser(model, cfg, decay**step)  # new tensors: Adam restarts at the decayed rate
            if step in cfg.alpha_mask_steps:
                kept = model.update_alpha_mask()
                log.debug("alpha mask at step %d keeps %.1f %% of voxels", step, 100 * kept)
            idx = torch.randint(0, len(batches.rgb), (cfg.batch_rays,), generator=gen)
            out = model.render_rays(
                batches.origins[idx].to(dev),
                batches.dirs[idx].to(dev),
                image_idx=batches.image[idx].to(dev),
                jitter=gen,
                with_alpha=True,
            )
            mse = torch.mean((out["rgb"] - batches.rgb[idx].to(dev)) ** 2)
            l1w = cfg.l1_weight_initial if step < min(cfg.alpha_mask_steps, default=0) else cfg.l1_weight_rest
            loss = mse + l1w * model.density_l1()
            if step >= cfg.reg_start and cfg.alpha_l1_weight:
                loss = loss + cfg.alpha_l1_weight * model.alpha_l1(out["alpha"])
            if step >= cfg.reg_start and cfg.alpha_entropy_weight:
                loss = loss + cfg.alpha_entropy_weight * model.alpha_entropy(out["alpha"])
            if step >= cfg.reg_start and cfg.distortion_weight:
                loss = loss + cfg.distortion_weight * model.distortion(out["weights"])
            if cfg.tv_weight_density:
                loss = loss + cfg.tv_weight_density * model.tv_density()
            if cfg.tv_weight_app:
                loss = loss + cfg.tv_weight_app * model.tv_app()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            for group in opt.param_groups:
                group["lr"] *= decay
            elapsed += time.perf_counter() - t0
            done = completed = step + 1
            train_psnr = float(-10 * torch.log10(mse.detach()))
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}", psnr=f"{train_psnr:.2f}dB")
            if eval_views and (done % cfg.eval_every == 0 or done == cfg.steps):
                ev = evaluate_views(model, eval_views, dev, with_ssim=False)
                curve.append(
                    {
                        "step": done,
                        "train_minutes": elapsed / 60,
                        "train_psnr_db": train_psnr,
                        "heldout_psnr_db": ev["psnr_db"],
                    }
                )
                bar.write(f"step {done}: held-out PSNR {ev['psnr_db']:.2f} dB after {elapsed / 60:.2f} min")
            if done % cfg.checkpoint_every == 0 and done < cfg.steps:
                _save(partial, payload(done, True))
            if stop_after is not None and done - start >= stop_after and done < cfg.steps:
                _save(partial, payload(done, True))
                return {"status": "interrupted", "step": done, "steps": cfg.steps}
    except KeyboardInterrupt:
        if completed > start:  # keep the finished steps; a step cut short is redone on resume
            _save(partial, payload(completed, True))
        raise
    finally:
        bar.close()

    model.eval()
    heldout = evaluate_views(model, data.test, dev)
    report = {
        "format": "histscene-neural-report/1",
        "scene": layout.name,
        "preset": cfg.name,
        "config": cfg.to_dict(),
        "device": str(dev),
        "steps": cfg.steps,
        "train_minutes": elapsed / 60,
        "resolution_voxels": model.resolution,
        "box_enu_m": {"min": data.box_min.tolist(), "max": data.box_max.tolist()},
        "num_train_images": len(data.train),
        "num_heldout_images": len(data.test),
        "image_size_px": list(data.train[0].shape[::-1]),
        "heldout": heldout,
        "curve": curve,
        "status": "done",
    }
    final_payload = payload(cfg.steps, False) | {"report": report}
    _save(final, final_payload)
    write_json(layout.neural_report, report)
    partial.unlink(missing_ok=True)
    return report
