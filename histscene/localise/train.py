"""Training the localiser on posed contemporary frames, saving / loading it, and localising a token grid.

Training data: token grids (H, W, C) of contemporary frames (any backbone, cached by histscene.features) with
their camera centres (scene ENU metres), and the scene's candidate-ray cache. Per step: ``images_per_step``
frames drawn with a seeded generator, the ray features computed once for the step's ray set (a seeded
subset of ``rays_per_step`` rays, redrawn every ``resample_every`` steps, or all rays), scores against the
targets ``s~_j = 1 - tanh(delta_j / lambda)`` normalised to sum K (paper Eq. 5-6), MSE.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

import numpy as np
import torch

from histscene.errors import HistsceneError
from histscene.layout import atomic_path
from histscene.localise.config import LocaliserConfig
from histscene.localise.model import Localiser
from histscene.localise.pose import RayPose, pose_from_rays

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "histscene-localiser/1"


def ray_target(centres: torch.Tensor, origins: torch.Tensor, directions: torch.Tensor, lam: float, k: int):
    """Target scores (B, N) for camera centres (B, 3): ``1 - tanh(delta / lam)`` normalised to sum ``k``.

    ``delta_j`` is the distance from the centre to ray j's forward half-line ``o_j + s u_j, s >= 0`` (u towards
    the camera); origins, unit directions (N, 3); ``lam`` in metres."""
    v = centres[:, None, :] - origins[None]  # (B, N, 3)
    along = (v * directions[None]).sum(-1).clamp(min=0)  # (B, N)
    delta = torch.linalg.norm(v - along[..., None] * directions[None], dim=-1)
    s = 1 - torch.tanh(delta / lam)
    return k * s / s.sum(dim=1, keepdim=True).clamp(min=1e-12)


def scene_lambda(cfg: LocaliserConfig, points: np.ndarray) -> float:
    """lambda (m): ``cfg.lambda_m``, else ``cfg.lambda_fraction`` x the largest side of the points' (G, 3) box."""
    if cfg.lambda_m is not None:
        return float(cfg.lambda_m)
    return float(cfg.lambda_fraction * (points.max(0) - points.min(0)).max())


@dataclass(frozen=True, kw_only=True)
class TrainedLocaliser:
    """A trained localiser and what it was trained with."""

    model: Localiser
    cfg: LocaliserConfig
    lambda_m: float  # the target's lambda, metres
    down: np.ndarray  # (3,) the training cameras' mean image-down direction (ENU)
    backbone: dict  # the token backbone's description (histscene.features LoadedEmbedder.info())
    history: list[dict]  # per logged step: step, loss, seconds
    train_seconds: float


def _pick_device(cfg: LocaliserConfig) -> torch.device:
    return torch.device(cfg.device or ("cuda" if torch.cuda.is_available() else "cpu"))


def train_localiser(
    tokens: np.ndarray,
    centres: np.ndarray,
    cache,
    cfg: LocaliserConfig,
    *,
    down: np.ndarray,
    backbone: dict | None = None,
    log_every: int = 10,
) -> TrainedLocaliser:
    """Train on M frames: ``tokens`` (M, H, W, C) float32, camera ``centres`` (M, 3) ENU m, the candidate-ray
    ``cache`` (histscene.neural.rays.RayCache). ``down`` (3,): the frames' mean image-down direction. On the CPU
    with ``cfg.cpu_threads`` set, torch uses that many threads while training (restored afterwards)."""
    threads = torch.get_num_threads()
    if cfg.cpu_threads and _pick_device(cfg).type == "cpu":
        torch.set_num_threads(cfg.cpu_threads)
    try:
        return _train(tokens, centres, cache, cfg, down=down, backbone=backbone, log_every=log_every)
    finally:
        torch.set_num_threads(threads)


def _train(tokens, centres, cache, cfg: LocaliserConfig, *, down, backbone, log_every) -> TrainedLocaliser:
    tokens = np.asarray(tokens, np.float32)
    if tokens.ndim != 4 or len(tokens) != len(centres) or len(tokens) == 0:
        raise HistsceneError(f"tokens {tokens.shape} and centres {np.shape(centres)}: need (M, H, W, C) and (M, 3)")
    dev = _pick_device(cfg)
    torch.manual_seed(cfg.seed)
    g = torch.Generator().manual_seed(cfg.seed)
    lo, hi = cache.points.min(0), cache.points.max(0)
    centre, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, 1e-3)
    model = Localiser(cfg, token_dim=tokens.shape[-1], centre=torch.as_tensor(centre), half=torch.as_tensor(half))
    if cfg.standardise_tokens:
        flat = tokens.reshape(-1, tokens.shape[-1]).astype(np.float64)
        model.token_mean.copy_(torch.as_tensor(flat.mean(0), dtype=torch.float32))
        model.token_std.copy_(torch.as_tensor(np.maximum(flat.std(0), 1e-6), dtype=torch.float32))
    model.to(dev)
    lam = scene_lambda(cfg, cache.points)
    o_all = torch.as_tensor(cache.origins, dtype=torch.float32)
    u_all = torch.as_tensor(cache.directions, dtype=torch.float32)
    c_all = torch.as_tensor(cache.colours, dtype=torch.float32)
    tok = torch.as_tensor(tokens)
    cen = torch.as_tensor(np.asarray(centres, np.float32))
    k = tokens.shape[1] * tokens.shape[2]
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    gamma = cfg.lr_final_ratio ** (1 / max(1, cfg.steps))
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma)
    n = len(o_all)
    history, t0, rays = [], time.perf_counter(), None
    for step in range(cfg.steps):
        if rays is None or (cfg.rays_per_step and step % cfg.resample_every == 0):
            sel = torch.randperm(n, generator=g)[: cfg.rays_per_step] if cfg.rays_per_step else torch.arange(n)
            rays = [x[sel].to(dev) for x in (o_all, u_all, c_all)]
        pick = torch.randperm(len(tok), generator=g)[: cfg.images_per_step]  # distinct frames
        target = ray_target(cen[pick].to(dev), rays[0], rays[1], lam, k)
        pred = model.scores(tok[pick].to(dev), model.ray_keys(*rays))
        loss = torch.mean((pred - target) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % log_every == 0 or step == cfg.steps - 1:
            # the MSE of a scorer that learnt nothing (every ray K / N) on the same batch: a loss near it means the
            # scores do not depend on the image
            uniform = float(torch.mean((target - k / target.shape[1]) ** 2))
            history.append({"step": step, "loss": float(loss.detach()), "uniform_loss": uniform,
                            "seconds": time.perf_counter() - t0})  # fmt: skip
    model.eval()
    return TrainedLocaliser(model=model, cfg=cfg, lambda_m=lam, down=np.asarray(down, float), backbone=backbone or {},
                            history=history, train_seconds=time.perf_counter() - t0)  # fmt: skip


def save_localiser(path, trained: TrainedLocaliser, extra: dict | None = None) -> None:
    """Write a checkpoint atomically: format, config, token width, lambda, down, backbone, weights, history."""
    blob = {
        "format": CHECKPOINT_FORMAT,
        "config": dataclasses.asdict(trained.cfg),
        "config_digest": trained.cfg.digest(),
        "token_dim": trained.model.token_dim,
        "lambda_m": trained.lambda_m,
        "down_enu": trained.down.tolist(),
        "backbone": trained.backbone,
        "history": trained.history,
        "train_seconds": trained.train_seconds,
        "state_dict": trained.model.state_dict(),
        **(extra or {}),
    }
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(blob, tmp)


def load_localiser(path, device: str | None = None) -> tuple[TrainedLocaliser, dict]:
    """A checkpoint written by :func:`save_localiser`: (the localiser on ``device``, the raw metadata)."""
    blob = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise HistsceneError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    cfg = LocaliserConfig(**{**blob["config"], "device": device})
    sd = dict(blob["state_dict"])
    # checkpoints from before token standardisation: identity statistics (what they were trained with)
    sd.setdefault("token_mean", torch.zeros(int(blob["token_dim"])))
    sd.setdefault("token_std", torch.ones(int(blob["token_dim"])))
    model = Localiser(cfg, token_dim=blob["token_dim"], centre=sd["rays.box_centre"], half=sd["rays.box_half"])
    model.load_state_dict(sd)
    model.to(_pick_device(cfg)).eval()
    trained = TrainedLocaliser(model=model, cfg=cfg, lambda_m=blob["lambda_m"], down=np.array(blob["down_enu"]),
                               backbone=blob["backbone"], history=blob["history"],
                               train_seconds=blob["train_seconds"])  # fmt: skip
    return trained, {k: v for k, v in blob.items() if k != "state_dict"}


class RayScorer:
    """Scores a fixed ray set for token grids: the ray keys are computed once (inference)."""

    def __init__(self, trained: TrainedLocaliser, cache):
        cfg = trained.cfg
        n = len(cache.origins)
        sel = np.arange(n)
        if cfg.inference_rays and cfg.inference_rays < n:
            sel = np.sort(np.random.default_rng(cfg.seed).choice(n, cfg.inference_rays, replace=False))
        self.trained = trained
        self.origins = np.asarray(cache.origins[sel], float)
        self.directions = np.asarray(cache.directions[sel], float)
        dev = next(trained.model.parameters()).device
        with torch.no_grad():
            self.keys = trained.model.ray_keys(
                *(torch.as_tensor(np.asarray(x[sel]), dtype=torch.float32, device=dev)
                  for x in (cache.origins, cache.directions, cache.colours))
            )  # fmt: skip

    def scores(self, tokens: np.ndarray) -> np.ndarray:
        """Ray scores (N,) of one token grid (H, W, C)."""
        with torch.no_grad():
            t = torch.as_tensor(np.asarray(tokens, np.float32)[None], device=self.keys.device)
            return self.trained.model.scores(t, self.keys)[0].cpu().numpy()

    def localise(self, tokens: np.ndarray) -> RayPose:
        """Pose (cam_from_world, scene ENU m; no roll) of the camera that saw a token grid (H, W, C)."""
        return pose_from_rays(self.origins, self.directions, self.scores(tokens), self.trained.down,
                              k=self.trained.cfg.top_k)  # fmt: skip
