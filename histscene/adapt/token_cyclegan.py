"""The embedding-space CycleGAN of HistReNeRF (paper Sec. 3.3; METHOD.md "Embedding-space CycleGAN").

Unpaired translation between token grids of historic photos (domain h) and of the selected contemporary targets
(domain m), both from one frozen backbone: two U-Net-style convolutional generators on the grid, G_h->m and
G_m->h, two PatchGAN discriminators D_m, D_h, least-squares GAN losses (Mao et al. 2017), cycle-consistency L1
(lambda_cyc = 10) and identity L1 (lambda_id = 5), Adam (Zhu et al. 2017 settings). At inference the historic
tokens pass through G_h->m (:func:`adapt_tokens`) and replace the query tokens of the localiser.

Tokens are standardised per channel (mean / std over both training sets, stored in the checkpoint) before the
networks see them, so one configuration fits backbones whose token scales differ (DINOv2's layer-normed tokens
vs the unit-norm descriptor grids). Each generator predicts a correction added to its input, so the identity
mapping (which the identity loss asks for on in-domain inputs) is the starting point.

A checkpoint records the scene, the backbone (with its description, weights SHA-256 included), the grid
shape (H, W, C), the image ids of both domains and the training seconds; loading it for another scene,
backbone or shape is an error naming both. Training saves it every ``save_every`` steps and resumes from it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from histscene.errors import HistsceneError
from histscene.layout import atomic_path

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "histscene-token-cyclegan/1"


@dataclass(kw_only=True)
class TokenCycleGanConfig:
    """Training settings of the token CycleGAN; presets in ``PRESETS``."""

    name: str = "custom"  # preset name, recorded in the checkpoint
    width: int = 128  # generator channels at full grid resolution (doubled per U-Net level)
    levels: int = 2  # U-Net down/up-sampling levels: 16 x 16 -> 8 x 8 -> 4 x 4 at 2
    disc_width: int = 64  # PatchGAN channels of its first layer (doubled per strided layer)
    disc_layers: int = 2  # strided 4 x 4 conv layers of the PatchGAN: a 16 x 16 grid -> 4 x 4 patch scores at 2
    lambda_cycle: float = 10.0  # weight of the cycle L1 (Zhu et al. 2017; the lambda_cyc)
    lambda_identity: float = 5.0  # weight of the identity L1 (0.5 lambda_cyc, as Zhu et al.; the lambda_id)
    lr: float = 2e-4  # Adam learning rate of generators and discriminators (Zhu et al. 2017)
    betas: tuple[float, float] = (0.5, 0.999)  # Adam betas (Zhu et al. 2017)
    steps: int = 2000  # optimisation steps (one generator and one discriminator update each)
    decay_from: float = 0.5  # fraction of the steps after which the learning rate falls linearly to 0 (Zhu)
    batch_size: int = 8  # token grids per domain per step
    pool_size: int = 50  # history of generated grids shown to the discriminators (Shrivastava et al.); 0: off
    # instance noise (Sonderby et al. 2016): Gaussian noise of this std (standardised token units) added to every
    # grid a discriminator sees, real or generated, falling linearly to 0 at the last step; 0: off. With 25
    # historic grids the discriminators otherwise separate the domains at once (loss ~0.001 on the demo) and the
    # generators stay near the identity (docs/ADAPTATION.md)
    disc_noise: float = 0.0
    # R1 penalty (Mescheder et al. 2018): gamma / 2 x the squared gradient of each discriminator's score on real
    # grids, added to its loss; it keeps the discriminators from becoming too steep to give the generators a
    # direction; 0: off (and left out of the config digest, so earlier checkpoints keep theirs)
    r1_gamma: float = 0.0
    min_historic: int = 8  # fewer historic training images is an error (too little to learn a domain from)
    min_targets: int = 8  # fewer selected contemporary targets is an error
    seed: int = 0  # initialisation, batch sampling and the pool
    device: str = "cpu"  # torch device; "auto": CUDA when available
    cpu_threads: int | None = None  # torch intra-op threads while training on the CPU; None: torch's default
    save_every: int = 250  # steps between checkpoint writes (an interrupted run resumes from the last)
    log_every: int = 50  # steps between loss log lines


PRESETS: dict[str, TokenCycleGanConfig] = {
    # seconds: smoke tests only
    "tiny": TokenCycleGanConfig(
        name="tiny",
        width=16,
        levels=1,
        disc_width=16,
        disc_layers=1,
        steps=20,
        batch_size=4,
        pool_size=0,
        min_historic=2,
        min_targets=2,
        save_every=10,
        log_every=10,
    ),  # fmt: skip
    # minutes on 2 CPU cores: width 128 / batch 8 measured > 9 s per step on the shared CPU (hours for a run);
    # this scale is timed by benchmark/bench_token_cyclegan.py (docs/ADAPTATION.md). One thread: on a shared
    # CPU torch's two threads spent ~8x the CPU time per step of one (waiting on each other), for these small
    # convolutions
    "cpu": TokenCycleGanConfig(
        name="cpu",
        width=32,
        levels=2,
        disc_width=32,
        disc_layers=2,
        steps=1500,
        batch_size=4,
        cpu_threads=1,
    ),  # fmt: skip
    # a GPU: wider, deeper and longer
    "full": TokenCycleGanConfig(
        name="full",
        width=256,
        levels=3,
        disc_width=128,
        disc_layers=2,
        steps=20000,
        batch_size=32,
        min_historic=16,
        min_targets=16,
        device="auto",
        save_every=1000,
        log_every=200,
    ),  # fmt: skip
}


def get_preset(name: str) -> TokenCycleGanConfig:
    """A copy of a named preset (``tiny``, ``cpu``, ``full``)."""
    if name not in PRESETS:
        raise HistsceneError(f"unknown token CycleGAN preset {name!r}; known: {', '.join(PRESETS)}")
    return dataclasses.replace(PRESETS[name])


# the fields the trained weights do not depend on
RUNTIME_FIELDS = frozenset({"name", "device", "cpu_threads", "save_every", "log_every"})
# options added after checkpoints existed, with their "off" value: left out of the digest while off, so those
# checkpoints keep theirs
ADDED_OFF = {"r1_gamma": 0.0}


def trained_fields(cfg: TokenCycleGanConfig) -> dict:
    """The config fields that change the trained weights (all but the name, device, threads and logging)."""
    return {
        k: v for k, v in dataclasses.asdict(cfg).items()
        if k not in RUNTIME_FIELDS and not (k in ADDED_OFF and v == ADDED_OFF[k])
    }  # fmt: skip


def config_digest(cfg: TokenCycleGanConfig) -> str:
    """Hash of the fields that change the trained weights (not the name, device, threads or logging)."""
    return hashlib.sha256(json.dumps(trained_fields(cfg), sort_keys=True, default=list).encode()).hexdigest()[:12]


class AdaptCheckpointMismatch(HistsceneError):
    """A CycleGAN checkpoint made for another scene, backbone or grid shape; the message names both."""


def _torch():
    import torch

    return torch


def _block(c_in: int, c_out: int, *, stride: int = 1, kernel: int | None = None):
    nn = _torch().nn
    k = kernel or (4 if stride == 2 else 3)
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, k, stride=stride, padding=(k - 1) // 2 if stride == 1 else 1),
        nn.InstanceNorm2d(c_out, affine=True),
        nn.LeakyReLU(0.2, inplace=True),
    )


def make_generator(channels: int, *, width: int, levels: int):
    """U-Net on a token grid: (B, C, H, W) -> (B, C, H, W), a correction added to the input.

    A 1 x 1 projection C -> width, then level k works at H / 2^k with width * 2^k channels (3 x 3 blocks, 4 x 4
    stride-2 downsampling, transposed-conv upsampling); skips concatenate encoder features into the decoder.
    """
    nn = _torch().nn

    class UNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.levels = levels
            # token-wise 1 x 1 projection first: a 3 x 3 conv from C = 384 would cost most of the network
            self.inp = _block(channels, width, kernel=1)
            self.down = nn.ModuleList(
                _block(width * 2**k, width * 2 ** (k + 1), stride=2) for k in range(levels)
            )  # fmt: skip
            self.mid = _block(width * 2**levels, width * 2**levels)
            self.up = nn.ModuleList(
                nn.ConvTranspose2d(width * 2 ** (k + 1), width * 2**k, 4, stride=2, padding=1)
                for k in reversed(range(levels))
            )  # fmt: skip
            self.fuse = nn.ModuleList(_block(width * 2 ** (k + 1), width * 2**k) for k in reversed(range(levels)))
            self.out = nn.Conv2d(width, channels, 1)
            nn.init.zeros_(self.out.weight)  # starts as the identity mapping
            nn.init.zeros_(self.out.bias)

        def forward(self, x):
            skips, h = [], self.inp(x)
            for down in self.down:
                skips.append(h)
                h = down(h)
            h = self.mid(h)
            for up, fuse in zip(self.up, self.fuse, strict=True):
                h = fuse(_torch().cat([up(h), skips.pop()], dim=1))
            return x + self.out(h)

    return UNet()


def make_discriminator(channels: int, *, width: int, layers: int):
    """PatchGAN on a token grid: (B, C, H, W) -> (B, 1, H / 2^layers, W / 2^layers) real/fake scores (LSGAN)."""
    nn = _torch().nn
    mods = [nn.Conv2d(channels, width, 4, stride=2, padding=1), nn.LeakyReLU(0.2, inplace=True)]
    c = width
    for _ in range(layers - 1):
        mods.append(_block(c, c * 2, stride=2))
        c *= 2
    mods += [_block(c, c), nn.Conv2d(c, 1, 3, padding=1)]
    return nn.Sequential(*mods)


@dataclass(kw_only=True)
class TokenCycleGan:
    """The four networks with what they were trained for; ``adapt_tokens`` applies G_h->m."""

    g_hm: object  # generator historic -> modern (torch.nn.Module)
    g_mh: object  # generator modern -> historic
    d_m: object  # discriminator of modern grids
    d_h: object  # discriminator of historic grids
    config: TokenCycleGanConfig
    scene: str  # scene name the model was trained on
    backbone: str  # registry key of the backbone of its tokens
    grid_shape: tuple[int, int, int]  # (H, W, C) of one token grid
    token_mean: np.ndarray  # (C,) per-channel mean of the training tokens (both domains)
    token_std: np.ndarray  # (C,) per-channel standard deviation
    backbone_description: dict = field(default_factory=dict)  # the token cache header (weights SHA-256 etc.)
    step: int = 0  # optimisation steps done
    history: list[dict] = field(default_factory=list)  # losses every log_every steps
    image_ids: dict = field(default_factory=dict)  # {"historic": [...], "targets": [...]} it was trained on
    train_seconds: float = 0.0  # wall seconds of optimisation, summed over resumed runs

    def check(self, *, scene: str | None = None, backbone: str | None = None, grid_shape=None, origin="model") -> None:
        """AdaptCheckpointMismatch when the model was made for another scene, backbone or grid shape."""
        for what, want, have in (
            ("scene", scene, self.scene),
            ("backbone", backbone, self.backbone),
            ("grid shape (H, W, C)", None if grid_shape is None else tuple(grid_shape), tuple(self.grid_shape)),
        ):
            if want is not None and want != have:
                raise AdaptCheckpointMismatch(
                    f"{origin}: token CycleGAN trained for {what} {have!r}, not {want!r}; train one for this "
                    f"{what.split(' (')[0]}"
                )


def _networks(cfg: TokenCycleGanConfig, channels: int, grid: tuple[int, int]):
    torch = _torch()
    for side in grid:
        if side % (2**cfg.levels) or side % (2**cfg.disc_layers):
            raise HistsceneError(
                f"token grid {grid[0]}x{grid[1]} is not divisible by 2^levels = {2**cfg.levels} and "
                f"2^disc_layers = {2**cfg.disc_layers} (config {cfg.name})"
            )
    torch.manual_seed(cfg.seed)
    return (
        make_generator(channels, width=cfg.width, levels=cfg.levels),
        make_generator(channels, width=cfg.width, levels=cfg.levels),
        make_discriminator(channels, width=cfg.disc_width, layers=cfg.disc_layers),
        make_discriminator(channels, width=cfg.disc_width, layers=cfg.disc_layers),
    )


def _device(cfg: TokenCycleGanConfig):
    from histscene.neural.train import pick_device

    return pick_device(None if cfg.device == "auto" else cfg.device)


def save_checkpoint(model: TokenCycleGan, path: str | Path, optimisers: dict | None = None) -> Path:
    """Write ``model`` (and optimiser states, for resuming) to ``path`` atomically."""
    torch = _torch()
    blob = {
        "format": CHECKPOINT_FORMAT,
        "scene": model.scene,
        "backbone": model.backbone,
        "grid_shape": list(model.grid_shape),
        "backbone_description": model.backbone_description,
        "config": dataclasses.asdict(model.config),
        "token_mean": torch.from_numpy(np.asarray(model.token_mean, np.float32)),
        "token_std": torch.from_numpy(np.asarray(model.token_std, np.float32)),
        "step": model.step,
        "history": model.history,
        "image_ids": model.image_ids,
        "train_seconds": model.train_seconds,
        "nets": {k: getattr(model, k).state_dict() for k in ("g_hm", "g_mh", "d_m", "d_h")},
        "optimisers": {k: o.state_dict() for k, o in (optimisers or {}).items()},
    }
    with atomic_path(path) as tmp:
        torch.save(blob, tmp)
    return Path(path)


def load_checkpoint(
    path: str | Path, *, scene: str | None = None, backbone: str | None = None, grid_shape=None, device=None
) -> tuple[TokenCycleGan, dict]:
    """A saved model and its optimiser states; checked against ``scene``, ``backbone``, ``grid_shape`` when given.

    FileNotFoundError for a missing file; AdaptCheckpointMismatch for another format, scene, backbone or shape.
    """
    torch = _torch()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no token CycleGAN checkpoint")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated or foreign
        raise AdaptCheckpointMismatch(f"{path}: not a readable token CycleGAN checkpoint ({exc})") from exc
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        found = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise AdaptCheckpointMismatch(f"{path}: format {found!r}, expected {CHECKPOINT_FORMAT!r}")
    data = dict(blob["config"])
    data["betas"] = tuple(data["betas"])
    cfg = TokenCycleGanConfig(**data)
    shape = tuple(int(v) for v in blob["grid_shape"])
    nets = _networks(cfg, shape[2], shape[:2])
    for net, key in zip(nets, ("g_hm", "g_mh", "d_m", "d_h"), strict=True):
        net.load_state_dict(blob["nets"][key])
    model = TokenCycleGan(
        g_hm=nets[0], g_mh=nets[1], d_m=nets[2], d_h=nets[3], config=cfg, scene=blob["scene"],
        backbone=blob["backbone"], grid_shape=shape, token_mean=blob["token_mean"].numpy(),
        token_std=blob["token_std"].numpy(), backbone_description=blob.get("backbone_description", {}),
        step=int(blob["step"]), history=list(blob.get("history", [])), image_ids=dict(blob.get("image_ids", {})),
        train_seconds=float(blob.get("train_seconds", 0.0)),
    )  # fmt: skip
    model.check(scene=scene, backbone=backbone, grid_shape=grid_shape, origin=str(path))
    dev = device or _device(cfg)
    for key in ("g_hm", "g_mh", "d_m", "d_h"):
        getattr(model, key).to(dev)
    return model, blob.get("optimisers", {})


def _as_tensor(tokens: np.ndarray, mean: np.ndarray, std: np.ndarray, device):
    """(N, H, W, C) numpy -> standardised (N, C, H, W) tensor."""
    torch = _torch()
    x = (np.asarray(tokens, np.float32) - mean) / std
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2))).to(device)


def adapt_tokens(model: TokenCycleGan, tokens: np.ndarray, *, backbone: str | None = None, batch_size: int = 64):
    """Historic token grids (N, H, W, C) -> their G_h->m translation (N, H, W, C) float32.

    ``backbone``, when given, must be the model's (AdaptCheckpointMismatch otherwise); the grid shape is checked.
    """
    torch = _torch()
    tokens = np.asarray(tokens, np.float32)
    model.check(backbone=backbone, grid_shape=tokens.shape[1:])
    g = model.g_hm.eval()
    dev = next(g.parameters()).device
    out = []
    with torch.inference_mode():
        for i in range(0, len(tokens), batch_size):
            y = g(_as_tensor(tokens[i : i + batch_size], model.token_mean, model.token_std, dev))
            out.append(y.permute(0, 2, 3, 1).cpu().numpy() * model.token_std + model.token_mean)
    return np.concatenate(out).astype(np.float32) if out else tokens.copy()


class _Pool:
    """The last ``size`` generated grids; half of each batch is swapped for old ones (seeded)."""

    def __init__(self, size: int, rng: np.random.Generator) -> None:
        self.size, self.rng, self.items = size, rng, []

    def query(self, batch):
        if self.size == 0:
            return batch
        torch = _torch()
        out = []
        for x in batch.detach():
            if len(self.items) < self.size:
                self.items.append(x.clone())
                out.append(x)
            elif self.rng.random() < 0.5:
                k = int(self.rng.integers(len(self.items)))
                out.append(self.items[k].clone())
                self.items[k] = x.clone()
            else:
                out.append(x)
        return torch.stack(out)


def train_token_cyclegan(
    historic: np.ndarray,
    targets: np.ndarray,
    *,
    scene: str,
    backbone: str,
    config: TokenCycleGanConfig,
    checkpoint: str | Path | None = None,
    backbone_description: dict | None = None,
    image_ids: dict | None = None,
    until: int | None = None,
) -> TokenCycleGan:
    """Train G_h->m / G_m->h on historic-train token grids vs selected-target token grids.

    historic: (N_h, H, W, C) float32; targets: (N_m, H, W, C) float32, the same backbone's grids.
    ``checkpoint``: written every ``config.save_every`` steps and at the end; when it already holds a run of the
    same scene, backbone, shape and config, training resumes from it (a finished one is returned as is).
    ``image_ids`` ({"historic": [...], "targets": [...]}) is recorded in the model and its checkpoint.
    ``until``: stop after this many steps in all (a run in slices; the next call resumes from ``checkpoint``).
    ValueError when there are fewer than ``config.min_historic`` historic or ``config.min_targets`` target grids,
    or the two sets' grid shapes differ.
    """
    torch = _torch()
    historic, targets = np.asarray(historic, np.float32), np.asarray(targets, np.float32)
    if historic.ndim != 4 or targets.ndim != 4 or historic.shape[1:] != targets.shape[1:]:
        raise HistsceneError(
            f"token grids must be (N, H, W, C) of one shape: historic {historic.shape}, targets {targets.shape}"
        )
    if len(historic) < config.min_historic:
        raise HistsceneError(
            f"the token CycleGAN needs at least {config.min_historic} historic training images (preset "
            f"{config.name!r}), got {len(historic)} for scene {scene!r}; add historic photos or use a smaller preset"
        )
    if len(targets) < config.min_targets:
        raise HistsceneError(
            f"the token CycleGAN needs at least {config.min_targets} selected contemporary targets (preset "
            f"{config.name!r}), got {len(targets)} for scene {scene!r}"
        )
    shape = tuple(int(v) for v in historic.shape[1:])
    dev = _device(config)
    both = np.concatenate([historic, targets]).reshape(-1, shape[2])
    mean, std = both.mean(0), np.maximum(both.std(0), 1e-6)
    if checkpoint is not None and Path(checkpoint).is_file():
        model, states = load_checkpoint(checkpoint, scene=scene, backbone=backbone, grid_shape=shape, device=dev)
        if trained_fields(model.config) != trained_fields(config):
            raise AdaptCheckpointMismatch(f"{checkpoint}: saved with another config; delete it or pass its config")
        model.config = config  # the same training; this run's device, threads and logging
        log.info(f"token CycleGAN: resuming {checkpoint} at step {model.step}/{config.steps}")
    else:
        nets = _networks(config, shape[2], shape[:2])
        model = TokenCycleGan(
            g_hm=nets[0], g_mh=nets[1], d_m=nets[2], d_h=nets[3], config=config, scene=scene, backbone=backbone,
            grid_shape=shape, token_mean=mean, token_std=std, backbone_description=backbone_description or {},
            image_ids=image_ids or {},
        )  # fmt: skip
        states = {}
    for key in ("g_hm", "g_mh", "d_m", "d_h"):
        getattr(model, key).to(dev).train()
    opt = {
        "g": torch.optim.Adam([*model.g_hm.parameters(), *model.g_mh.parameters()], lr=config.lr, betas=config.betas),
        "d": torch.optim.Adam([*model.d_m.parameters(), *model.d_h.parameters()], lr=config.lr, betas=config.betas),
    }
    for k, o in opt.items():
        if k in states:
            o.load_state_dict(states[k])

    # batches depend only on the seed and the step, so a resumed run draws the same ones (its pool restarts empty)
    h_all = _as_tensor(historic, model.token_mean, model.token_std, dev)
    m_all = _as_tensor(targets, model.token_mean, model.token_std, dev)
    threads = torch.get_num_threads()
    if config.cpu_threads and dev.type == "cpu":
        torch.set_num_threads(config.cpu_threads)
    # denormal floats (tiny Adam moments and activations) made CPU steps several times slower (measured 8.8 vs
    # 1.9 CPU s per cpu-preset step); flushing them to zero changes results far below the losses' precision
    flushed = dev.type == "cpu" and torch.set_flush_denormal(True)
    try:
        _loop(model, opt, config, h_all, m_all, checkpoint, min(config.steps, until or config.steps))
    finally:
        torch.set_num_threads(threads)
        if flushed:
            torch.set_flush_denormal(False)
    for key in ("g_hm", "g_mh", "d_m", "d_h"):
        getattr(model, key).eval()
    return model


def _instance_noise(config: TokenCycleGanConfig, step: int):
    """x -> x + sigma N(0, 1), sigma = ``disc_noise`` falling linearly to 0 over the steps, seeded by (seed, step)."""
    sigma = config.disc_noise * max(0.0, 1.0 - step / max(1, config.steps))
    if sigma <= 0:
        return lambda x: x
    torch = _torch()
    gen = torch.Generator().manual_seed(int(config.seed) * 1_000_003 + 11 * step + 5)

    def noisy(x):
        return x + sigma * torch.randn(x.shape, generator=gen).to(x.device)

    return noisy


def _loop(model: TokenCycleGan, opt: dict, config: TokenCycleGanConfig, h_all, m_all, checkpoint, stop: int) -> None:
    """Optimisation steps from ``model.step`` up to ``stop`` (one G and one D update each), saving and logging."""
    torch = _torch()

    def lr_factor(step: int) -> float:
        start = config.decay_from * config.steps
        return 1.0 if step < start else max(0.0, 1.0 - (step - start) / max(1.0, config.steps - start))

    pools = {k: _Pool(config.pool_size, np.random.default_rng([config.seed, i])) for i, k in enumerate("mh")}
    mse, l1 = torch.nn.functional.mse_loss, torch.nn.functional.l1_loss
    t0 = last = time.perf_counter()
    while model.step < stop:
        step = model.step
        rng = np.random.default_rng([config.seed, 7, step])
        h = h_all[torch.from_numpy(rng.integers(0, len(h_all), config.batch_size))]
        m = m_all[torch.from_numpy(rng.integers(0, len(m_all), config.batch_size))]
        for o in opt.values():
            for group in o.param_groups:
                group["lr"] = config.lr * lr_factor(step)
        noisy = _instance_noise(config, step)
        # generators
        fake_m, fake_h = model.g_hm(h), model.g_mh(m)
        pred_m, pred_h = model.d_m(noisy(fake_m)), model.d_h(noisy(fake_h))
        gan = mse(pred_m, torch.ones_like(pred_m)) + mse(pred_h, torch.ones_like(pred_h))
        cycle = l1(model.g_mh(fake_m), h) + l1(model.g_hm(fake_h), m)
        identity = l1(model.g_hm(m), m) + l1(model.g_mh(h), h)
        loss_g = gan + config.lambda_cycle * cycle + config.lambda_identity * identity
        opt["g"].zero_grad(set_to_none=True)
        loss_g.backward()
        opt["g"].step()
        # discriminators (LSGAN: real -> 1, generated -> 0; halved as in Zhu et al.)
        loss_d = 0.0
        for d, real, fake in ((model.d_m, m, pools["m"].query(fake_m)), (model.d_h, h, pools["h"].query(fake_h))):
            seen = noisy(real)
            if config.r1_gamma > 0:
                seen = seen.detach().requires_grad_(True)
            pr, pf = d(seen), d(noisy(fake.detach()))
            loss_d = loss_d + 0.5 * (mse(pr, torch.ones_like(pr)) + mse(pf, torch.zeros_like(pf)))
            if config.r1_gamma > 0:
                (grad,) = torch.autograd.grad(pr.sum(), seen, create_graph=True)
                loss_d = loss_d + 0.5 * config.r1_gamma * grad.pow(2).flatten(1).sum(1).mean()
        opt["d"].zero_grad(set_to_none=True)
        loss_d.backward()
        opt["d"].step()
        model.step += 1
        now = time.perf_counter()
        model.train_seconds, last = model.train_seconds + now - last, now
        if model.step % config.log_every == 0 or model.step == config.steps:
            losses = {"loss_g": loss_g, "gan_g": gan, "cycle_l1": cycle, "identity_l1": identity, "loss_d": loss_d}
            rec = {"step": model.step, **{k: float(v.detach()) for k, v in losses.items()}}
            rec["elapsed_s"] = round(time.perf_counter() - t0, 2)
            model.history.append(rec)
            log.info(
                f"token CycleGAN {model.step}/{config.steps}: G {rec['loss_g']:.4f} (cycle L1 {rec['cycle_l1']:.4f}, "
                f"identity L1 {rec['identity_l1']:.4f}; standardised token units), D {rec['loss_d']:.4f}"
            )
        if checkpoint is not None and (model.step % config.save_every == 0 or model.step in (stop, config.steps)):
            save_checkpoint(model, checkpoint, opt)
