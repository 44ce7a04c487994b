"""iNeRF pose refinement against the scene's TensoRF (Yen-Chen et al. 2021; METHOD.md "iNeRF refinement").

Start: any cam_from_world estimate (e.g. a baseline's answer). The camera-to-world pose is updated as
``T = exp(xi^) T0`` with a closed-form SE(3) exponential (:func:`se3_exp`: Rodrigues for the rotation, the
left Jacobian V for the translation, Taylor series below ``SMALL_ANGLE_SQ``), the six twist coordinates
``xi = (rho, omega)`` (rho metres, omega radians, ``|omega|`` is the rotation angle) optimised by Adam with
step decay. The update is taken in a world-aligned frame centred at the start camera centre, so a rotation
turns the camera about itself (not about the ENU origin): new world_from_cam rotation ``R(omega) R0^T``, new
centre ``c0 + V(omega) rho``.

Pixels: SIFT keypoints of the query image (resized to ``max_side``), their regions dilated by ``dilate_px``,
a seeded draw of ``rays_per_step`` pixels from that mask per step (the whole image where the mask holds fewer
than ``min_mask_pixels``). Loss: mean squared difference in **grey** (luma 0.299 R + 0.587 G + 0.114 B, both
sides in [0, 1]) between the query and the TensoRF render, because historic photos are grey. The loss before
and after is measured on one fixed evaluation draw of the mask (``eval_pixels``), so the two are comparable.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import torch

from histscene.errors import HistsceneError
from histscene.geometry import Pose, rotation_angle_deg

SMALL_ANGLE_SQ = 1e-8  # theta^2 (rad^2) below which the exponential's coefficients use their Taylor series
GREY = (0.299, 0.587, 0.114)  # luma weights (ITU-R BT.601) of the grey comparison
COMPARE = "grey: luma 0.299 R + 0.587 G + 0.114 B of query and render, both in [0, 1]; mean squared error"


@dataclass(kw_only=True)
class InerfConfig:
    """One iNeRF preset (``PRESETS``)."""

    name: str = "custom"  # preset name, recorded with every result
    steps: int = 300  # Adam steps (METHOD.md: ~300)
    lr: float = 0.01  # Adam learning rate of the twist (m and rad per unit step)
    decay: float = 0.8  # learning-rate factor every ``decay_every`` steps (METHOD.md: x0.8 per 100)
    decay_every: int = 100  # steps between decays
    rays_per_step: int = 1024  # pixels rendered per step
    samples_per_ray: int | None = None  # volume samples per rendered pixel; None: the neural scene's own number
    eval_pixels: int = 4096  # pixels of the fixed draw that measures the loss before and after
    max_side: int = 320  # the query is resized so its longer side has this many px (K scaled with it)
    sift_features: int = 500  # SIFT keypoints detected on the resized grey query
    dilate_px: int = 5  # half-width (px, resized image) of the square that dilates each keypoint
    min_mask_pixels: int = 64  # fewer masked pixels: sample the whole image instead
    # a start centre may lie this many times the TensoRF box's largest side away from the box, no more (the box
    # holds the landmark, the cameras stand around it: on the default demo ~35-60 m from a 31 m box)
    box_margin: float = 3.0
    seed: int = 0  # seeds the pixel draws
    cpu_threads: int | None = 1  # torch intra-op threads while refining on the CPU (two were far slower on a
    # loaded 2-core machine, benchmark/bench_pixel.py); None: torch's default

    def __post_init__(self):
        for f in ("steps", "rays_per_step", "eval_pixels", "max_side", "decay_every"):
            if getattr(self, f) < 1:
                raise HistsceneError(f"iNeRF config {self.name!r}: {f} must be >= 1, got {getattr(self, f)}")


PRESETS: dict[str, InerfConfig] = {
    "tiny": InerfConfig(name="tiny", steps=100, decay_every=40, rays_per_step=256, eval_pixels=1024, max_side=96,
                        sift_features=200, dilate_px=3),  # tests: seconds on one core
    # <= 10 s per query on one core of this CPU (benchmark/bench_pixel.py --inerf SCENE): 300 steps x 512 pixels
    # x the demo TensoRF's 128 samples took 0.3 CPU s per step (86 s per query on the demo)
    "cpu": InerfConfig(name="cpu", steps=100, decay_every=34, rays_per_step=256, samples_per_ray=64,
                       eval_pixels=2048, max_side=160),
    "full": InerfConfig(name="full", steps=300, rays_per_step=2048, eval_pixels=8192, max_side=400),
}  # fmt: skip


def get_preset(name: str) -> InerfConfig:
    """A copy of a named preset (``tiny``, ``cpu``, ``full``)."""
    if name not in PRESETS:
        raise HistsceneError(f"unknown iNeRF preset {name!r}; known: {', '.join(PRESETS)}")
    return dataclasses.replace(PRESETS[name])


# --------------------------------------------------------------------------- SE(3)


def hat(w: torch.Tensor) -> torch.Tensor:
    """(3,) -> (3, 3) skew-symmetric matrix, ``hat(w) @ v == cross(w, v)``."""
    z = torch.zeros((), dtype=w.dtype, device=w.device)
    return torch.stack([torch.stack([z, -w[2], w[1]]), torch.stack([w[2], z, -w[0]]), torch.stack([-w[1], w[0], z])])


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """The SE(3) exponential of twist ``xi = (rho, omega)`` (6,): a (4, 4) rigid transform.

    ``R = I + A W + B W^2``, ``t = (I + B W + C W^2) rho`` with ``W = hat(omega)``, ``theta = |omega|``,
    ``A = sin(theta)/theta``, ``B = (1 - cos(theta))/theta^2``, ``C = (theta - sin(theta))/theta^3``; below
    ``theta^2 = SMALL_ANGLE_SQ`` the coefficients come from their Taylor series (no division by theta; finite
    gradients at zero). Differentiable in ``xi``.
    """
    rho, omega = xi[:3], xi[3:]
    th2 = (omega * omega).sum()
    small = th2 < SMALL_ANGLE_SQ
    th = torch.sqrt(torch.where(small, torch.ones_like(th2), th2))  # safe: the branch is not used when small
    a = torch.where(small, 1 - th2 / 6 + th2 * th2 / 120, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24 + th2 * th2 / 720, (1 - torch.cos(th)) / (th * th))
    c = torch.where(small, 1.0 / 6 - th2 / 120 + th2 * th2 / 5040, (th - torch.sin(th)) / (th * th * th))
    w = hat(omega)
    w2 = w @ w
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    r = eye + a * w + b * w2
    t = (eye + b * w + c * w2) @ rho
    top = torch.cat([r, t[:, None]], 1)
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=xi.dtype, device=xi.device)
    return torch.cat([top, bottom], 0)


def apply_twist(pose: Pose, xi: np.ndarray | torch.Tensor) -> Pose:
    """cam_from_world after the update ``exp(xi^)`` of the camera-to-world pose in the frame centred at the
    camera (module docstring)."""
    t = se3_exp(torch.as_tensor(np.asarray(xi, float) if not torch.is_tensor(xi) else xi, dtype=torch.float64))
    t = t.detach().cpu().numpy()
    r_wc = t[:3, :3] @ pose.rotation.T
    return Pose.from_centre(r_wc.T, pose.centre + t[:3, 3])


# --------------------------------------------------------------------------- pixels


def grey(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) RGB -> (...) luma with ``GREY`` weights."""
    return np.asarray(rgb, np.float32) @ np.asarray(GREY, np.float32)


def keypoint_mask(grey_u8: np.ndarray, cfg: InerfConfig) -> np.ndarray:
    """(H, W) bool: SIFT keypoints of a uint8 grey image, each dilated to a (2 dilate_px + 1)^2 square."""
    import cv2

    kps = cv2.SIFT_create(nfeatures=cfg.sift_features).detect(grey_u8, None)
    mask = np.zeros(grey_u8.shape, np.uint8)
    for kp in kps:
        x, y = int(kp.pt[0]), int(kp.pt[1])
        mask[min(max(y, 0), mask.shape[0] - 1), min(max(x, 0), mask.shape[1] - 1)] = 1
    if cfg.dilate_px > 0:
        mask = cv2.dilate(mask, np.ones((2 * cfg.dilate_px + 1,) * 2, np.uint8))
    return mask.astype(bool)


def _resize(image: np.ndarray, K: np.ndarray, max_side: int) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    h, w = image.shape[:2]
    s = min(1.0, max_side / max(h, w))
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    small = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA) if (nw, nh) != (w, h) else image
    k = np.asarray(K, float).copy()
    k[0] *= nw / w
    k[1] *= nh / h
    return small, k


# --------------------------------------------------------------------------- refinement


@dataclass(frozen=True, kw_only=True)
class InerfResult:
    """A refined pose and what the refinement did."""

    pose: Pose  # refined cam_from_world (scene ENU metres, OpenCV axes)
    record: dict  # JSON-able: losses, whether the loss fell, how far the pose moved (m, deg), timing


def check_start(pose: Pose, box_min: np.ndarray, box_max: np.ndarray, margin: float) -> None:
    """HistsceneError when the start centre lies farther from the scene box than ``margin`` x its largest side.

    The distance is the Euclidean one from the centre to the box (0 inside); the bound is isotropic because the
    box is the landmark's, not the cameras' (a box thin along one axis must not refuse cameras standing off it)."""
    lo, hi = np.asarray(box_min, float), np.asarray(box_max, float)
    side = float(np.max(hi - lo))
    c = np.asarray(pose.centre, float)
    gap = float(np.linalg.norm(np.maximum(np.maximum(lo - c, c - hi), 0.0))) if np.all(np.isfinite(c)) else np.inf
    if gap > margin * side:
        raise HistsceneError(
            f"iNeRF start pose: camera centre {np.round(c, 2).tolist()} (ENU m) lies {gap:.1f} m outside the scene box "
            f"{np.round(lo, 2).tolist()} .. {np.round(hi, 2).tolist()}, more than {margin} x its largest side "
            f"({margin * side:.1f} m); refine only an estimate near the scene"
        )


def refine(
    renderer,
    image: np.ndarray,
    K: np.ndarray,
    start: Pose,
    config: str | InerfConfig = "cpu",
) -> InerfResult:
    """Refine ``start`` (cam_from_world) so the TensoRF render matches ``image`` (H, W, 3 RGB uint8 or float in
    [0, 1]; a grey photo replicated in three channels is fine) seen with pinhole ``K`` (3, 3 px, of ``image``).

    ``renderer``: a :class:`histscene.neural.Renderer` (``Scene.renderer()``). See the module docstring.
    """
    cfg = get_preset(config) if isinstance(config, str) else config
    model, device = renderer.model, renderer.device
    check_start(start, model.box_min.cpu().numpy(), model.box_max.cpu().numpy(), cfg.box_margin)
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise HistsceneError(f"iNeRF: the query image must be (H, W, 3), got {img.shape}")
    img = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
    small, k = _resize(img, K, cfg.max_side)
    g = grey(small)
    mask = keypoint_mask((g * 255).clip(0, 255).astype(np.uint8), cfg)
    pix = np.flatnonzero(mask.ravel())
    whole = len(pix) < cfg.min_mask_pixels
    if whole:
        pix = np.arange(g.size)
    h, w = g.shape
    u, v = pix % w + 0.5, pix // w + 0.5
    dirs_cam = np.stack([u, v, np.ones_like(u)], 1) @ np.linalg.inv(k).T
    dirs_cam /= np.linalg.norm(dirs_cam, axis=1, keepdims=True)
    d_cam = torch.as_tensor(dirs_cam, dtype=torch.float32, device=device)
    target = torch.as_tensor(g.ravel()[pix], dtype=torch.float32, device=device)
    weights = torch.as_tensor(GREY, dtype=torch.float32, device=device)
    r0 = torch.as_tensor(start.rotation.T, dtype=torch.float32, device=device)  # world_from_cam
    c0 = torch.as_tensor(start.centre, dtype=torch.float32, device=device)
    rng = np.random.default_rng(cfg.seed)
    eval_idx = torch.as_tensor(rng.choice(len(pix), min(cfg.eval_pixels, len(pix)), replace=False), device=device)

    def loss_at(xi: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        t = se3_exp(xi)
        r = t[:3, :3] @ r0
        dirs = d_cam[idx] @ r.T
        origins = (c0 + t[:3, 3]).expand_as(dirs)
        out = model.render_rays(origins, dirs, n_samples=cfg.samples_per_ray)
        return ((out["rgb"] @ weights - target[idx]) ** 2).mean()

    flags = [p.requires_grad for p in model.parameters()]
    for p in model.parameters():
        p.requires_grad_(False)
    threads = torch.get_num_threads()
    if cfg.cpu_threads and torch.device(device).type == "cpu":
        torch.set_num_threads(cfg.cpu_threads)
    try:
        return _optimise(cfg, start, loss_at, eval_idx, len(pix), rng, device, whole, (w, h))
    finally:
        torch.set_num_threads(threads)
        for p, f in zip(model.parameters(), flags, strict=True):
            p.requires_grad_(f)


def _optimise(cfg, start, loss_at, eval_idx, n_pix, rng, device, whole, size) -> InerfResult:
    xi = torch.zeros(6, dtype=torch.float32, device=device, requires_grad=True)
    opt = torch.optim.Adam([xi], lr=cfg.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.decay_every, gamma=cfg.decay)
    t0 = time.perf_counter()
    with torch.no_grad():
        initial = float(loss_at(xi, eval_idx))
    history = []
    for step in range(cfg.steps):
        idx = torch.as_tensor(rng.choice(n_pix, min(cfg.rays_per_step, n_pix), replace=False), device=device)
        opt.zero_grad()
        loss = loss_at(xi, idx)
        loss.backward()
        opt.step()
        sched.step()
        if step % max(1, cfg.steps // 10) == 0:
            history.append({"step": step, "loss": float(loss.detach())})
    with torch.no_grad():
        final = float(loss_at(xi, eval_idx))
    seconds = time.perf_counter() - t0
    refined = apply_twist(start, xi.detach().double())
    record = {
        "preset": cfg.name,
        "compare": COMPARE,
        "pixels": "whole image (too few keypoint pixels)" if whole else "dilated SIFT keypoint regions",
        "mask_pixels": int(n_pix),
        "image_px": list(size),
        "steps": cfg.steps,
        "samples_per_ray": cfg.samples_per_ray,  # None: the neural scene's own
        "initial_loss": initial,
        "final_loss": final,
        "loss_fell": bool(final < initial),
        "moved_m": float(np.linalg.norm(refined.centre - start.centre)),
        "moved_deg": float(rotation_angle_deg(refined.rotation, start.rotation)),
        "twist": [float(x) for x in xi.detach().cpu()],  # rho (m), omega (rad), frame centred at the start
        "seconds": seconds,
        "history": history,
    }
    return InerfResult(pose=refined, record=record)


__all__ = [
    "COMPARE",
    "PRESETS",
    "InerfConfig",
    "InerfResult",
    "apply_twist",
    "check_start",
    "get_preset",
    "grey",
    "keypoint_mask",
    "refine",
    "se3_exp",
]
