"""The candidate-ray cache (paper Sec. 3.1): surface points, outward normals, isocell rays and their colours.

Direction convention (one, everywhere): a ray ``j`` is ``(o_j, u_j, c_j)`` with origin ``o_j`` a surface point
(ENU metres) and unit direction ``u_j`` pointing **from the surface point towards where a camera could be**
(``u_j . n > 0`` for the point's outward normal ``n``). Its colour ``c_j`` is rendered by marching along
``-u_j`` into the point, i.e. as a camera at ``o_j + s u_j`` looking back at the point sees it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import torch

from histscene.errors import HistsceneError
from histscene.layout import SceneLayout, atomic_path
from histscene.neural.config import RayCacheConfig
from histscene.neural.model import TensoRF

CACHE_FORMAT = "histscene-ray-cache/1"
CONVENTION = (
    "u points from the surface point towards where a camera could be (u . n > 0, n outward normal); "
    "colour rendered marching along -u into the point; ENU metres"
)
ISOCELL_RINGS = (3, 9, 15)  # cells per ring: 27 directions (IFFNeRF / paper Sec. 3.1)


def isocell_directions(rings: tuple[int, ...] = ISOCELL_RINGS) -> np.ndarray:
    """The isocell hemisphere pattern around +z, (V, 3) unit vectors (V = 27 by default).

    Ring ``i`` (1-based) of ``k`` rings has cell centres at disc radius ``(i - 1/2)/k`` and angles
    ``(j + 1/2) 2 pi / n_i``, lifted to the hemisphere ``(R cos t, R sin t, sqrt(1 - R^2))``.
    """
    out = []
    k = len(rings)
    for i, n in enumerate(rings, start=1):
        r = (i - 0.5) / k
        for j in range(n):
            t = (j + 0.5) * 2 * math.pi / n
            out.append((r * math.cos(t), r * math.sin(t), math.sqrt(1 - r * r)))
    return np.array(out)


def rotate_to_normals(pattern: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Rotate a +z-centred pattern (V, 3) onto each unit normal (G, 3): (G, V, 3).

    Uses the right-handed frame ``[t1, t2, n]`` with ``t1`` orthogonal to ``n``: a proper rotation taking +z to
    ``n``, defined for every ``n`` (no antipodal special case needed).
    """
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(helper, n)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    frame = np.stack([t1, t2, n], axis=-1)  # (G, 3, 3), columns t1 t2 n
    return np.einsum("gij,vj->gvi", frame, pattern)


@dataclass(frozen=True)
class RayCache:
    """The cached candidate rays of a scene (arrays float32 unless said)."""

    points: np.ndarray  # (G, 3) surface points, ENU m
    normals: np.ndarray  # (G, 3) outward unit normals
    point_opacity: np.ndarray  # (G,) one-step opacity at the point
    origins: np.ndarray  # (N, 3) ray origins = their surface point, N = G * V
    directions: np.ndarray  # (N, 3) unit u (see CONVENTION)
    colours: np.ndarray  # (N, 3) RGB in [0, 1], rendered along -u
    ray_opacity: np.ndarray  # (N,) opacity accumulated by that colour render
    point_index: np.ndarray  # (N,) int: which surface point a ray starts at
    params: dict  # the RayCacheConfig, the threshold history, the checkpoint it came from, the convention


def _opacity(model: TensoRF, x: torch.Tensor, chunk: int = 65536) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([model.opacity(x[i : i + chunk]) for i in range(0, len(x), chunk)])


def _initial_points(model: TensoRF, n: int, g: torch.Generator) -> torch.Tensor:
    """Uniform in the occupied voxels of the alpha mask (uniform in the box when there is none)."""
    lo, size = model.box_min.cpu(), model.size_m.cpu()
    mask = model.alpha_mask.cpu()
    if mask.numel() > 1 and mask.sum() > 0:
        dims = torch.tensor(mask.shape[2:][::-1], dtype=torch.float32)  # X, Y, Z sample counts
        zyx = mask[0, 0].nonzero().float()  # (M, 3) voxel indices (z, y, x)
        xn = zyx.flip(1) / (dims - 1) * 2 - 1  # grid coordinates in [-1, 1]
        inside = ((xn * model.span).abs() <= 1).all(-1)  # contracted space: the box's voxels only
        if inside.any():
            zyx = zyx[inside]
            pick = zyx[torch.randint(0, len(zyx), (n,), generator=g)]
            xyz_idx = pick.flip(1) + torch.rand(n, 3, generator=g) - 0.5
            xn = (xyz_idx / (dims - 1) * 2 - 1).clamp(-1 / model.span, 1 / model.span)
            return model.inner_to_enu(xn)
    return lo + torch.rand(n, 3, generator=g) * size


def _normals(model: TensoRF, x: torch.Tensor, rc: RayCacheConfig, g: torch.Generator, *, with_agreement: bool = False):
    """n = -grad sigma / |grad sigma|, the gradient averaged over 8 jittered positions (G, 3).

    With ``with_agreement`` also returns the agreement (G,) of the 8 gradients: the length of their sum over
    the sum of their lengths (1: all point the same way; low at an edge or a corner, where the jittered
    positions see different faces, and in fog).
    """
    grad = torch.zeros_like(x)
    lengths = torch.zeros(len(x), device=x.device)
    for _ in range(8):
        jit = (torch.rand(x.shape, generator=g) - 0.5) * 2 * rc.normal_jitter_voxels * model.voxel_m
        xj = (x + jit.to(x.device)).detach().requires_grad_(True)
        (gj,) = torch.autograd.grad(model.density(xj).sum(), xj)
        grad += gj
        lengths += gj.norm(dim=1)
    n = -grad
    norm = n.norm(dim=1, keepdim=True)
    fallback = torch.tensor([0.0, 0.0, 1.0], device=x.device).expand_as(n)  # flat density: up (documented)
    normals = torch.where(norm > 1e-12, n / norm.clamp_min(1e-12), fallback)
    if not with_agreement:
        return normals
    return normals, (norm[:, 0] / lengths.clamp_min(1e-12)).clamp(0, 1).detach()


@torch.no_grad()
def _march(model: TensoRF, start: torch.Tensor, dirs: torch.Tensor, length: float, n: int, chunk: int = 16384):
    far = torch.full((len(start),), float(length), device=start.device)
    outs = []
    for i in range(0, len(start), chunk):
        s = slice(i, i + chunk)
        outs.append(
            model.render_rays(
                start[s], dirs[s], t_range=(torch.zeros_like(far[s]), far[s]), n_samples=n, background=False
            )
        )
    return {k: torch.cat([o[k] for o in outs]) for k in outs[0]}


def _snap_along_normal(model, xd, normals, rc, g, views):
    """Move points (G, 3) to the surface met marching back along -n from ``snap_lift_voxels`` outside."""
    lift = rc.snap_lift_voxels * model.voxel_m
    share = None
    for _ in range(rc.snap_rounds):
        out = _march(model, xd + lift * normals, -normals, 2 * lift, max(8, int(4 * rc.snap_lift_voxels)))
        ok = out["opacity"] >= rc.snap_min_opacity
        depth = out["depth"] / out["opacity"].clamp_min(1e-6)
        xs = xd + lift * normals - depth[:, None] * normals
        share = float(ok.float().mean())
        if not ok.any():
            break
        xd = _refill(xs, ok, g)
        normals = _normals(model, xd, rc, g)
    return xd, normals, share


def _pick_cameras(xd: torch.Tensor, centres: torch.Tensor, axes, cone_deg: float, g: torch.Generator):
    """Per point (G, 3) the index (G,) of a seeded random camera, among those that see it within
    ``cone_deg`` of their optical axis (``axes`` (M, 3) unit, or None: any camera); any camera where none."""
    m = len(centres)
    r = torch.rand(len(xd), m, generator=g).to(xd.device)
    if axes is None:
        return r.argmax(1)
    v = torch.nn.functional.normalize(xd[:, None, :] - centres[None], dim=-1)  # (G, M, 3)
    sees = (v * axes[None]).sum(-1) >= math.cos(math.radians(cone_deg))
    return torch.where(sees.any(1), (r + sees.float()).argmax(1), r.argmax(1))


def _snap_from_viewpoints(model, xd, normals, rc, g, views):
    """Move each point to the first surface seen from a random viewpoint (M, 3) towards it; orient n to it.

    A point the walk leaves inside a solid (where the density of never-seen interiors may fall inwards, so
    that -grad sigma points in) becomes the visible surface in front of it, and the normal is flipped where
    it faces away from the viewpoint that sees the surface.
    """
    dev = xd.device
    viewpoints, view_axes = views
    vp = torch.as_tensor(np.asarray(viewpoints), dtype=torch.float32, device=dev)
    if view_axes is None or rc.snap_view_cone_deg is None:
        cam = vp[torch.randint(0, len(vp), (len(xd),), generator=g).to(dev)]
    else:  # a camera that photographed the point: its ray through the point was fitted in training
        axes = torch.as_tensor(np.asarray(view_axes), dtype=torch.float32, device=dev)
        cam = vp[_pick_cameras(xd, vp, axes, rc.snap_view_cone_deg, g)]
    dirs = torch.nn.functional.normalize(xd - cam, dim=-1)
    depth, acc = _median_depth(model, cam, dirs)
    ok = acc >= rc.snap_min_opacity
    share = float(ok.float().mean())
    if not ok.any():
        return xd, normals, share
    xs = cam + depth[:, None] * dirs
    pick = _refill(torch.arange(len(xd), device=dev), ok, g)
    xd, cam, dirs = xs[pick], cam[pick], dirs[pick]
    if rc.normal_mode not in NORMAL_MODES:
        raise HistsceneError(f"unknown ray_cache.normal_mode {rc.normal_mode!r}; known: {', '.join(NORMAL_MODES)}")
    normals = NORMAL_MODES[rc.normal_mode](model, xd, cam, dirs, rc, g)
    flip = ((cam - xd) * normals).sum(-1, keepdim=True) < 0
    return xd, torch.where(flip, -normals, normals), share


@torch.no_grad()
def _median_depth(model: TensoRF, cam: torch.Tensor, dirs: torch.Tensor, chunk: int = 8192):
    """Median termination distance (N,) metres and opacity (N,) of rays from ``cam`` along unit ``dirs`` (N, 3).

    The median (where the accumulated opacity crosses half its total) is robust to thin fog in front of the
    surface, which biases the expected depth towards the camera.
    """
    depth, acc = [], []
    for i in range(0, len(cam), chunk):
        s = slice(i, i + chunk)
        o = model.render_rays(cam[s], dirs[s], background=False, with_alpha=True)
        cum = o["weights"].cumsum(-1)
        k = (cum < 0.5 * o["opacity"][:, None]).sum(-1).clamp_max(cum.shape[1] - 1)
        depth.append(o["t"].gather(1, k[:, None])[:, 0])
        acc.append(o["opacity"])
    return torch.cat(depth), torch.cat(acc)


def _gradient_normals_in_front(model, xd, cam, dirs, rc, g):
    """``gradient``: -grad sigma, measured ``normal_offset_voxels`` in front of the surface (rising flank)."""
    return _normals(model, xd - rc.normal_offset_voxels * model.voxel_m * dirs, rc, g)


def _depth_normals(model, xd, cam, dirs, rc, g):
    """``depth``: the normal of the rendered surface around each point, from the same camera.

    Four rays through points ``normal_stencil_voxels`` beside the surface point (along two directions
    orthogonal to the ray) hit the surface at ``p1+, p1-, p2+, p2-``; ``n = (p1+ - p1-) x (p2+ - p2-)``.
    Uses the geometry the photos constrain (the median termination) instead of the density gradient, which is
    noisy in the fog of a short CPU run. Where a stencil ray stays below ``snap_min_opacity`` the gradient
    normal is kept.
    """
    helper = torch.where(
        dirs[:, :1].abs() < 0.9, torch.tensor([[1.0, 0, 0]], device=dirs.device), torch.tensor([[0, 1.0, 0]])
    )
    t1 = torch.nn.functional.normalize(torch.cross(helper, dirs, dim=-1), dim=-1)
    t2 = torch.cross(dirs, t1, dim=-1)
    h = rc.normal_stencil_voxels * model.voxel_m
    targets = torch.cat([xd + h * t1, xd - h * t1, xd + h * t2, xd - h * t2])
    c4 = cam.repeat(4, 1)
    d4 = torch.nn.functional.normalize(targets - c4, dim=-1)
    depth, acc = _median_depth(model, c4, d4)
    hits = (c4 + depth[:, None] * d4).view(4, len(xd), 3)
    n = torch.cross(hits[0] - hits[1], hits[2] - hits[3], dim=-1)
    good = (acc.view(4, -1) >= rc.snap_min_opacity).all(0) & (n.norm(dim=-1) > 1e-9)
    fallback = _gradient_normals_in_front(model, xd, cam, dirs, rc, g)
    return torch.where(good[:, None], torch.nn.functional.normalize(n, dim=-1), fallback)


NORMAL_MODES = {"gradient": _gradient_normals_in_front, "depth": _depth_normals}


def _refill(values: torch.Tensor, ok: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """``values`` with the entries where ``ok`` is False replaced by seeded copies of good ones."""
    good = ok.nonzero().view(-1).cpu()
    refill = good[torch.randint(0, len(good), (int((~ok).sum()),), generator=g)]
    values = values.clone()
    values[~ok] = values[refill.to(values.device)]
    return values


SNAP_MODES = {"normal": _snap_along_normal, "view": _snap_from_viewpoints}


def build_ray_cache(
    model: TensoRF,
    rc: RayCacheConfig,
    *,
    progress: bool = True,
    viewpoints: np.ndarray | None = None,
    view_axes: np.ndarray | None = None,
) -> RayCache:
    """Sample G surface points by the thresholded random walk, then 27 isocell rays each (deterministic).

    ``viewpoints`` (M, 3) ENU metres: the training camera centres, for the ``view`` snap mode, and
    ``view_axes`` (M, 3) their unit optical axes (ENU; optional: cameras are then drawn among those that see
    the point within ``snap_view_cone_deg`` of their axis, else among all); without viewpoints
    the ``normal`` snap is used (recorded in ``params["snap_mode"]``).
    """
    from tqdm import tqdm

    model.eval()
    dev = model.box_min.device
    g = torch.Generator().manual_seed(rc.seed)
    lo, hi = model.box_min.cpu(), model.box_max.cpu()
    largest = float((hi - lo).max())
    x = _initial_points(model, rc.num_points, g)
    taus, acceptance = [], []
    bar = tqdm(total=rc.epochs * rc.rounds, disable=not progress, desc="surface walk")
    for _ in range(rc.epochs):
        tau = float(torch.quantile(_opacity(model, x.to(dev)).cpu(), rc.percentile / 100))
        taus.append(tau)
        accepted = 0
        for _ in range(rc.rounds):
            u = torch.nn.functional.normalize(
                torch.randn(rc.num_points, rc.proposals_per_point, 3, generator=g), dim=-1
            )
            r = torch.randn(rc.num_points, rc.proposals_per_point, 1, generator=g).abs() * rc.walk_sigma_frac * largest
            prop = torch.minimum(torch.maximum(x[:, None] + r * u, lo), hi)
            a = _opacity(model, prop.reshape(-1, 3).to(dev)).cpu().view(rc.num_points, -1)
            ok = a >= tau
            has = ok.any(1)
            first = ok.float().argmax(1)
            x = torch.where(has[:, None], prop[torch.arange(rc.num_points), first], x)
            accepted += int(has.sum())
            bar.update()
        acceptance.append(accepted / (rc.rounds * rc.num_points))
    bar.close()

    xd = x.to(dev)
    normals = _normals(model, xd, rc, g)
    snapped_share, mode = None, None
    if rc.snap_to_surface:
        if rc.snap_mode not in SNAP_MODES:
            raise HistsceneError(f"unknown ray_cache.snap_mode {rc.snap_mode!r}; known: {', '.join(SNAP_MODES)}")
        mode = rc.snap_mode if viewpoints is not None and len(viewpoints) else "normal"
        xd, normals, snapped_share = SNAP_MODES[mode](model, xd, normals, rc, g, (viewpoints, view_axes))

    agreement, replaced_share = None, None
    if rc.normal_min_agreement is not None:
        front = xd + rc.normal_offset_voxels * model.voxel_m * normals
        _, agreement = _normals(model, front, rc, g, with_agreement=True)
        ok = agreement >= rc.normal_min_agreement
        replaced_share = float(1 - ok.float().mean())
        if ok.any():
            pick = _refill(torch.arange(len(xd), device=dev), ok, g)
            xd, normals, agreement = xd[pick], normals[pick], agreement[pick]

    pattern = isocell_directions()
    n_np = normals.detach().cpu().numpy().astype(np.float64)
    dirs = rotate_to_normals(pattern, n_np)  # (G, V, 3)
    g_count, v_count = dirs.shape[:2]
    origins = np.repeat(xd.detach().cpu().numpy(), v_count, axis=0)
    u = dirs.reshape(-1, 3)
    seg = rc.segment_voxels * model.voxel_m
    ut = torch.as_tensor(u, dtype=torch.float32, device=dev)
    ot = torch.as_tensor(origins, dtype=torch.float32, device=dev)
    out = _march(model, ot + ut * seg / 2, -ut, seg, rc.samples_per_ray)
    colours = (out["rgb"] / out["opacity"].clamp_min(1e-3)[:, None]).clamp(0, 1)
    params = {
        "format": CACHE_FORMAT,
        "convention": CONVENTION,
        "config": {k: getattr(rc, k) for k in rc.__dataclass_fields__},
        "num_points": g_count,
        "rays_per_point": v_count,
        "tau_per_epoch": taus,
        "acceptance_per_epoch": acceptance,
        "snapped_share": snapped_share,
        "snap_mode": mode,
        # points replaced because their normal was ill-defined (``normal_min_agreement``), and the agreement
        # of the cached points' gradients (median), both None when the check is off
        "normal_replaced_share": replaced_share,
        "normal_agreement_median": None if agreement is None else float(agreement.median()),
        "segment_m": seg,
        "opacity": "one render step: 1 - exp(-sigma * step * distance_scale)",
    }
    return RayCache(
        points=xd.detach().cpu().numpy().astype(np.float32),
        normals=n_np.astype(np.float32),
        point_opacity=_opacity(model, xd).cpu().numpy().astype(np.float32),
        origins=origins.astype(np.float32),
        directions=u.astype(np.float32),
        colours=colours.cpu().numpy().astype(np.float32),
        ray_opacity=out["opacity"].cpu().numpy().astype(np.float32),
        point_index=np.repeat(np.arange(g_count), v_count),
        params=params,
    )


def save_ray_cache(path, cache: RayCache) -> None:
    """Write the cache as one .npz atomically (arrays + ``params`` as a JSON string)."""
    arrays = {k: getattr(cache, k) for k in RayCache.__dataclass_fields__ if k != "params"}
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, params=np.array(json.dumps(cache.params, default=float)), **arrays)


def load_ray_cache(layout: SceneLayout) -> RayCache:
    """The scene's candidate-ray cache (``layout.ray_cache``), checked for format."""
    path = layout.ray_cache
    if not path.exists():
        raise FileNotFoundError(f"{path}: no candidate-ray cache for scene {layout.name!r} (run `histscene neural`)")
    with np.load(path) as z:
        params = json.loads(str(z["params"]))
        if params.get("format") != CACHE_FORMAT:
            raise HistsceneError(f"{path}: format {params.get('format')!r} is not {CACHE_FORMAT!r}")
        arrays = {k: z[k] for k in RayCache.__dataclass_fields__ if k != "params"}
    return RayCache(params=params, **arrays)
