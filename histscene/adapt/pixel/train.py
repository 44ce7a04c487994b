"""The training loop shared by the four translation models, their checkpoints and image translation.

Every model has the same interface: ``g_loss(h, m, noise) -> (loss, parts)`` (generators, plus CUT's MLP
heads; parts: the named loss terms as tensors), ``d_loss(h, m) -> (loss, parts)`` (discriminators, on the
generated batch of the last ``g_loss``), ``translate(h)`` and ``finish(targets)`` (after training; MUNIT stores
the targets' mean style). One step: a generator update (discriminator weights frozen), then a discriminator
update; Adam (``lr``, ``betas``) for both, constant for the first ``decay_from`` of the steps, then linearly
to 0 (CycleGAN's schedule).

Images (domain h: historic-train photos, grey ones replicated in three channels; domain m: the selected
contemporary targets) are resized so their shorter side is ``size`` px and scaled to [-1, 1]; each step draws
``batch_size`` images per domain and a ``size`` x ``size`` crop of each from ``(seed, step)``. Initialisation
from ``seed``; the same inputs give the same model.

A checkpoint records the format, model, scene, size, preset and config, the image ids, the loss history and
the weights; :func:`load_translator` refuses one made for another model, scene or resolution
(:class:`PixelCheckpointMismatch`, naming both).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from histscene.adapt.pixel.config import PixelConfig, get_preset
from histscene.errors import HistsceneError
from histscene.layout import atomic_path

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "histscene-pixel-translation/1"


class PixelCheckpointMismatch(HistsceneError):
    """A translation checkpoint made for another model, scene or resolution; the message names both."""


def build_model(cfg: PixelConfig) -> torch.nn.Module:
    """The (untrained, seeded) network of ``cfg.model``."""
    from histscene.adapt.pixel.cut import CUT
    from histscene.adapt.pixel.cyclegan import CycleGAN
    from histscene.adapt.pixel.munit import MUNIT
    from histscene.adapt.pixel.unit import UNIT

    torch.manual_seed(cfg.seed)
    return {"cyclegan": CycleGAN, "cut": CUT, "unit": UNIT, "munit": MUNIT}[cfg.model](cfg)


def config_digest(cfg: PixelConfig) -> str:
    """Hash of the fields that change the trained weights."""
    d = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("name", "device", "cpu_threads")}
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=list).encode()).hexdigest()[:12]


def _device(cfg: PixelConfig) -> torch.device:
    if cfg.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(cfg.device)


def prepare(image: np.ndarray, size: int, multiple: int = 1) -> torch.Tensor:
    """RGB uint8 (H, W, 3) -> (3, H', W') float32 in [-1, 1], the shorter side ``size`` px and both sides
    rounded to a multiple of ``multiple``."""
    import cv2

    h, w = image.shape[:2]
    s = size / min(h, w)
    nw = max(multiple, int(round(w * s / multiple)) * multiple)
    nh = max(multiple, int(round(h * s / multiple)) * multiple)
    small = cv2.resize(np.ascontiguousarray(image), (nw, nh), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(small.astype(np.float32) / 127.5 - 1).permute(2, 0, 1).contiguous()


def to_uint8(image: torch.Tensor) -> np.ndarray:
    """(3, H, W) float in [-1, 1] (what ``prepare`` makes, or a translation) -> RGB uint8 (H, W, 3)."""
    y = image.detach().permute(1, 2, 0).cpu().numpy()
    return ((y + 1) * 127.5).clip(0, 255).round().astype(np.uint8)


def _crops(images: list[torch.Tensor], n: int, size: int, rng: np.random.Generator) -> torch.Tensor:
    out = []
    for i in rng.choice(len(images), n, replace=len(images) < n):
        im = images[i]
        y = rng.integers(0, im.shape[1] - size + 1)
        x = rng.integers(0, im.shape[2] - size + 1)
        out.append(im[:, y : y + size, x : x + size])
    return torch.stack(out)


def _centre(im: torch.Tensor, size: int) -> torch.Tensor:
    y, x = (im.shape[1] - size) // 2, (im.shape[2] - size) // 2
    return im[:, y : y + size, x : x + size]


class Translator:
    """A trained translation model and what it was trained for."""

    def __init__(self, model: torch.nn.Module, cfg: PixelConfig, *, scene: str, history: list, device):
        self.model, self.cfg, self.scene, self.history, self.device = model.eval(), cfg, scene, history, device

    def translate(self, image: np.ndarray) -> np.ndarray:
        """RGB uint8 (H, W, 3) historic photo -> RGB uint8 contemporary-looking image at the training scale
        (shorter side ``size`` px, sides a multiple of 2^downsamplings)."""
        x = prepare(image, self.cfg.size, 2**self.cfg.downsamplings)[None].to(self.device)
        return to_uint8(self.model.translate(x)[0])


def train_translator(
    historic: list[np.ndarray],
    targets: list[np.ndarray],
    *,
    scene: str,
    config: PixelConfig,
    checkpoint: str | Path | None = None,
    image_ids: dict | None = None,
) -> Translator:
    """Train ``config.model`` on RGB uint8 images of the two domains; write ``checkpoint`` (atomically) at the
    end. ``image_ids`` ({"historic": [...], "targets": [...]}) is recorded in the checkpoint."""
    cfg = config
    for what, ims in (("historic-train", historic), ("target", targets)):
        if len(ims) < cfg.min_images:
            raise HistsceneError(f"the {cfg.model} translator needs at least {cfg.min_images} {what} images "
                                 f"(preset {cfg.name!r}), got {len(ims)} for scene {scene!r}")  # fmt: skip
    dev = _device(cfg)
    threads = torch.get_num_threads()
    if cfg.cpu_threads and dev.type == "cpu":
        torch.set_num_threads(cfg.cpu_threads)
    denormal = dev.type == "cpu" and torch.set_flush_denormal(True)  # denormal floats are slow on x86 CPUs
    try:
        h_ims = [prepare(im, cfg.size) for im in historic]
        m_ims = [prepare(im, cfg.size) for im in targets]
        model = build_model(cfg).to(dev)
        gen = [p for mod in model.generator_modules() for p in mod.parameters()]
        gen = list({id(p): p for p in gen}.values())  # UNIT's shared blocks once
        disc = [p for mod in model.discriminator_modules() for p in mod.parameters()]
        opt_g = torch.optim.Adam(gen, lr=cfg.lr, betas=cfg.betas)
        opt_d = torch.optim.Adam(disc, lr=cfg.lr, betas=cfg.betas)
        start_decay = int(cfg.decay_from * cfg.steps)

        def rate(step: int) -> float:
            return 1.0 if step < start_decay else max(0.0, 1 - (step - start_decay) / max(1, cfg.steps - start_decay))

        sched = [torch.optim.lr_scheduler.LambdaLR(o, rate) for o in (opt_g, opt_d)]
        history = []
        t0 = time.perf_counter()
        model.train()
        for step in range(cfg.steps):
            rng = np.random.default_rng([cfg.seed, step])
            noise = torch.Generator().manual_seed(int(rng.integers(2**62)))
            h = _crops(h_ims, cfg.batch_size, cfg.size, rng).to(dev)
            m = _crops(m_ims, cfg.batch_size, cfg.size, rng).to(dev)
            for p in disc:
                p.requires_grad_(False)
            opt_g.zero_grad()
            lg, parts = model.g_loss(h, m, noise)
            lg.backward()
            opt_g.step()
            for p in disc:
                p.requires_grad_(True)
            opt_d.zero_grad()
            ld, dparts = model.d_loss(h, m)
            ld.backward()
            opt_d.step()
            for s in sched:
                s.step()
            terms = {k: float(v.detach()) for k, v in {**parts, **dparts}.items()}
            history.append({"step": step, "g": float(lg.detach()), "d": float(ld.detach()), **terms})
        model.eval()
        model.finish(torch.stack([_centre(im, cfg.size) for im in m_ims]).to(dev))
        seconds = time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads)
        if denormal:
            torch.set_flush_denormal(False)
    log.info("%s (%s) trained %d steps in %.1f s", cfg.model, cfg.name, cfg.steps, seconds)
    tr = Translator(model, cfg, scene=scene, history=history, device=dev)
    tr.train_seconds = seconds
    if checkpoint is not None:
        save_translator(checkpoint, tr, image_ids=image_ids or {})
    return tr


def save_translator(path: str | Path, tr: Translator, *, image_ids: dict) -> Path:
    blob = {
        "format": CHECKPOINT_FORMAT,
        "model": tr.cfg.model,
        "scene": tr.scene,
        "size_px": tr.cfg.size,
        "preset": tr.cfg.name,
        "config": dataclasses.asdict(tr.cfg),
        "config_digest": config_digest(tr.cfg),
        "image_ids": image_ids,
        "history": tr.history,
        "train_seconds": getattr(tr, "train_seconds", None),
        "state": {k: v.cpu() for k, v in tr.model.state_dict().items()},
    }
    with atomic_path(path) as tmp:
        torch.save(blob, tmp)
    return Path(path)


def load_translator(
    path: str | Path, *, scene: str, size: int, model: str | None = None, device: str | None = None
) -> tuple[Translator, dict]:
    """A saved translator and its checkpoint metadata; an error when it was made for another model, scene or
    resolution (``size``: the training crop side in px)."""
    path = Path(path)
    try:
        blob = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        raise HistsceneError(f"{path}: not a readable translation checkpoint ({e})") from None
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise HistsceneError(f"{path}: not a histscene translation checkpoint (format {CHECKPOINT_FORMAT})")
    asked = {"model": model, "scene": scene, "size_px": size}
    for key, want in asked.items():
        if want is not None and blob[key] != want:
            raise PixelCheckpointMismatch(
                f"{path}: translation checkpoint trained for {key} {blob[key]!r} "
                f"(model {blob['model']}, scene {blob['scene']!r}, {blob['size_px']} px), asked for {want!r}"
            )
    cfg_d = dict(blob["config"])
    cfg_d["betas"] = tuple(cfg_d["betas"])
    cfg_d["nce_layers"] = tuple(cfg_d["nce_layers"])
    if device is not None:
        cfg_d["device"] = device
    cfg = PixelConfig(**cfg_d)
    dev = _device(cfg)
    net = build_model(cfg)
    net.load_state_dict(blob["state"])
    meta = {k: v for k, v in blob.items() if k != "state"}
    return Translator(net.to(dev), cfg, scene=blob["scene"], history=blob["history"], device=dev), meta


def scene_translator(scene, model: str, preset: str | PixelConfig = "cpu", *, overwrite: bool = False):
    """Train (or reuse) translation model ``model`` on a :class:`histscene.data.Scene`'s historic-train images
    against its selected targets; checkpoint ``<scene>/adapt/<model>-<preset>.pt``. Returns (Translator,
    summary)."""
    cfg = get_preset(model, preset) if isinstance(preset, str) else preset
    path = scene.layout.dir / "adapt" / f"{cfg.model}-{cfg.name}.pt"
    ids = {"historic": [im.image_id for im in scene.historic_train], "targets": [im.image_id for im in scene.targets]}
    if path.exists() and not overwrite:
        tr, meta = load_translator(path, scene=scene.name, size=cfg.size, model=cfg.model, device=cfg.device)
        if meta["config_digest"] == config_digest(cfg) and meta["image_ids"] == ids:
            return tr, {"status": "skipped", "checkpoint": str(path), "train_seconds": meta["train_seconds"]}
        log.info("%s was trained with other settings or images: retraining", path)
    tr = train_translator([im.load() for im in scene.historic_train], [im.load() for im in scene.targets],
                          scene=scene.name, config=cfg, checkpoint=path, image_ids=ids)  # fmt: skip
    return tr, {"status": "trained", "checkpoint": str(path), "train_seconds": tr.train_seconds}
