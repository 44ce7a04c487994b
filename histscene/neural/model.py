"""TensoRF with the VM decomposition (Chen et al., ECCV 2022), re-implemented for histscene.

Frames and units: the model lives in the scene's ENU frame (metres). Inside it normalises points to the scene
box, ``[-1, 1]`` per axis (``align_corners=True`` grid sampling). Density ``sigma`` is per *box unit*, where
one box unit is half the largest side of the box; a sample of length ``delta`` metres has
``alpha = 1 - exp(-sigma * delta / unit_m * distance_scale)`` (TensoRF's distance_scale = 25).

Rays leaving the box see a background model (``BACKGROUNDS``): street-level photographs are not
object-centric, most pixels of a street view show sky and far facades that no box of reasonable size
contains. The default is a learned equirectangular environment map indexed by the ray direction: it costs one
bilinear lookup per ray, cannot hide scene geometry (it does not depend on the ray origin, so it cannot fit
parallax), and gives the sky a smooth, well-posed model.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from histscene.neural.config import TensorfConfig

MAT_IDS = ((0, 1), (0, 2), (1, 2))  # plane axes: XY, XZ, YZ
VEC_IDS = (2, 1, 0)  # line axes paired with them: Z, Y, X
WEIGHT_THRESHOLD = 1e-4  # TensoRF rayMarch_weight_thres: samples below it skip the shading MLP


def grid_resolution(box_min: np.ndarray, box_max: np.ndarray, n_per_side: int) -> list[int]:
    """Voxels per axis for ``n_per_side**3`` cubic voxels filling the box (TensoRF N_to_reso)."""
    size = np.asarray(box_max, float) - np.asarray(box_min, float)
    voxel = (np.prod(size) / n_per_side**3) ** (1 / 3)
    return [max(2, int(round(s / voxel))) for s in size]


def upsample_schedule(cfg: TensorfConfig) -> list[int]:
    """Voxels per side after each upsampling step: log-linear in voxel count (TensoRF N_voxel_list)."""
    n = len(cfg.upsample_steps)
    counts = np.exp(np.linspace(np.log(cfg.grid_init**3), np.log(cfg.grid_final**3), n + 1))[1:]
    return [int(round(c ** (1 / 3))) for c in counts]


def positional_encoding(x: torch.Tensor, freqs: int) -> torch.Tensor:
    """(N, D) -> (N, 2*freqs*D): sin and cos of x * 2^k, k < freqs."""
    bands = 2.0 ** torch.arange(freqs, dtype=x.dtype, device=x.device)
    xb = (x[..., None] * bands).reshape(x.shape[0], -1)
    return torch.cat([torch.sin(xb), torch.cos(xb)], dim=-1)


class EnvMap(nn.Module):
    """RGB by ray direction: an equirectangular map (H x 2H), sigmoid-activated, bilinear lookup."""

    def __init__(self, cfg: TensorfConfig):
        super().__init__()
        h = cfg.envmap_height
        self.map = nn.Parameter(torch.zeros(1, 3, h, 2 * h))

    def forward(self, dirs: torch.Tensor) -> torch.Tensor:
        """Unit directions (N, 3), ENU -> colours (N, 3) in [0, 1]."""
        lon = torch.atan2(dirs[:, 1], dirs[:, 0]) / math.pi  # [-1, 1]
        lat = -torch.asin(dirs[:, 2].clamp(-1, 1)) / (math.pi / 2)  # zenith at the top row
        grid = torch.stack([lon, lat], dim=-1)[None, :, None, :]
        out = F.grid_sample(self.map, grid, mode="bilinear", padding_mode="border", align_corners=True)
        return torch.sigmoid(out[0, :, :, 0].T)


class BlackBackground(nn.Module):
    """No background: rays leaving the box are black (object-centric captures on black)."""

    def __init__(self, cfg: TensorfConfig):
        super().__init__()

    def forward(self, dirs: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(dirs)


BACKGROUNDS: dict[str, type[nn.Module]] = {"envmap": EnvMap, "none": BlackBackground}


class TensoRF(nn.Module):
    """The VM-decomposed radiance field over an ENU box, with a background model for rays that leave it."""

    def __init__(self, cfg: TensorfConfig, box_min, box_max, resolution: list[int], num_images: int):
        super().__init__()
        if cfg.background not in BACKGROUNDS:
            raise ValueError(f"unknown background {cfg.background!r}; known: {', '.join(BACKGROUNDS)}")
        self.cfg = cfg
        self.register_buffer("box_min", torch.as_tensor(np.asarray(box_min), dtype=torch.float32))
        self.register_buffer("box_max", torch.as_tensor(np.asarray(box_max), dtype=torch.float32))
        self.register_buffer("alpha_mask", torch.ones(1, 1, 1, 1, 1))  # (1, 1, Z, Y, X) occupancy, 1 = keep
        self.resolution = list(resolution)
        shift = cfg.density_shift
        if shift is None:  # softplus^-1 of the density giving one step the opacity init_alpha
            sigma0 = -math.log(1 - cfg.init_alpha) / (self.step_m / self.unit_m * cfg.distance_scale)
            shift = math.log(math.expm1(sigma0))
        self.register_buffer("density_shift", torch.tensor(float(shift)))
        g = torch.Generator().manual_seed(cfg.seed)
        self.density_plane, self.density_line = self._factors(cfg.density_components, g)
        self.app_plane, self.app_line = self._factors(cfg.app_components, g)
        self.basis = nn.Linear(3 * cfg.app_components, cfg.app_dim, bias=False)
        in_dim = cfg.app_dim * (1 + 2 * cfg.feature_pe) + 3 * (1 + 2 * cfg.view_pe) + cfg.appearance_dim
        self.mlp = nn.Sequential(
            nn.Linear(in_dim, cfg.mlp_width),
            nn.ReLU(inplace=True),
            nn.Linear(cfg.mlp_width, cfg.mlp_width),
            nn.ReLU(inplace=True),
            nn.Linear(cfg.mlp_width, 3),
        )
        nn.init.constant_(self.mlp[-1].bias, 0)
        self.codes = nn.Embedding(max(1, num_images), cfg.appearance_dim) if cfg.appearance_dim else None
        if self.codes is not None:
            nn.init.zeros_(self.codes.weight)
        self.background = BACKGROUNDS[cfg.background](cfg)

    # ------------------------------------------------------------------ parameters
    def _factors(self, comps: int, g: torch.Generator):
        planes, lines = nn.ParameterList(), nn.ParameterList()
        for (a, b), c in zip(MAT_IDS, VEC_IDS, strict=True):
            res = self.resolution
            planes.append(nn.Parameter(0.1 * torch.randn(1, comps, res[b], res[a], generator=g)))
            lines.append(nn.Parameter(0.1 * torch.randn(1, comps, res[c], 1, generator=g)))
        return planes, lines

    def grid_parameters(self) -> list[nn.Parameter]:
        return [*self.density_plane, *self.density_line, *self.app_plane, *self.app_line]

    def network_parameters(self) -> list[nn.Parameter]:
        params = [*self.basis.parameters(), *self.mlp.parameters()]
        return params + ([self.codes.weight] if self.codes is not None else [])

    def background_parameters(self) -> list[nn.Parameter]:
        return list(self.background.parameters())

    @property
    def size_m(self) -> torch.Tensor:
        return self.box_max - self.box_min

    @property
    def unit_m(self) -> float:
        """Metres per box unit (half the largest box side)."""
        return float(self.size_m.max()) / 2

    @property
    def voxel_m(self) -> float:
        """Mean voxel side at the current resolution, metres."""
        return float((self.size_m / torch.tensor(self.resolution, dtype=torch.float32)).mean())

    @property
    def step_m(self) -> float:
        return self.voxel_m * self.cfg.step_ratio

    @torch.no_grad()
    def upsample(self, resolution: list[int]) -> None:
        """Resample every plane and line to a finer grid (bilinear / linear, TensoRF upsample_volume_grid)."""
        for planes, lines in ((self.density_plane, self.density_line), (self.app_plane, self.app_line)):
            for i, ((a, b), c) in enumerate(zip(MAT_IDS, VEC_IDS, strict=True)):
                planes[i] = nn.Parameter(
                    F.interpolate(
                        planes[i].data, size=(resolution[b], resolution[a]), mode="bilinear", align_corners=True
                    )
                )
                lines[i] = nn.Parameter(
                    F.interpolate(lines[i].data, size=(resolution[c], 1), mode="bilinear", align_corners=True)
                )
        self.resolution = list(resolution)

    # ------------------------------------------------------------------ fields
    def normalise(self, xyz: torch.Tensor) -> torch.Tensor:
        """ENU metres (N, 3) -> box coordinates in [-1, 1] (N, 3)."""
        return (xyz - self.box_min) / self.size_m * 2 - 1

    def _features(self, xn: torch.Tensor, planes, lines) -> list[torch.Tensor]:
        out = []
        for (a, b), c, plane, line in zip(MAT_IDS, VEC_IDS, planes, lines, strict=True):
            pg = xn[:, [a, b]][None, :, None, :]
            lg = torch.stack([torch.zeros_like(xn[:, c]), xn[:, c]], dim=-1)[None, :, None, :]
            p = F.grid_sample(plane, pg, mode="bilinear", align_corners=True)[0, :, :, 0]
            line_f = F.grid_sample(line, lg, mode="bilinear", align_corners=True)[0, :, :, 0]
            out.append(p * line_f)  # (comps, N)
        return out

    def density_n(self, xn: torch.Tensor) -> torch.Tensor:
        """Density (N,) per box unit at normalised points (N, 3)."""
        feat = sum(f.sum(0) for f in self._features(xn, self.density_plane, self.density_line))
        return F.softplus(feat + self.density_shift)

    def density(self, xyz: torch.Tensor) -> torch.Tensor:
        """Density (N,) per box unit at ENU points (N, 3) in metres; zero outside the box."""
        xn = self.normalise(xyz)
        inside = (xn.abs() <= 1).all(-1)
        return torch.where(inside, self.density_n(xn.clamp(-1, 1)), torch.zeros_like(xn[:, 0]))

    def opacity(self, xyz: torch.Tensor) -> torch.Tensor:
        """Opacity (N,) of one render step at ENU points (N, 3): 1 - exp(-sigma * step * distance_scale)."""
        return 1 - torch.exp(-self.density(xyz) * self.step_m / self.unit_m * self.cfg.distance_scale)

    def shade(self, xn: torch.Tensor, dirs: torch.Tensor, image_idx: torch.Tensor | None) -> torch.Tensor:
        """Colours (N, 3) in [0, 1] at normalised points (N, 3) seen along unit directions (N, 3)."""
        feat = self.basis(torch.cat(self._features(xn, self.app_plane, self.app_line), 0).T)
        parts = [
            feat,
            dirs,
            positional_encoding(feat, self.cfg.feature_pe),
            positional_encoding(dirs, self.cfg.view_pe),
        ]
        if self.codes is not None:
            if image_idx is None:  # unseen view: the mean appearance of the training images
                code = self.codes.weight.mean(0, keepdim=True).expand(len(xn), -1)
            else:
                code = self.codes(image_idx)
            parts.append(code)
        return torch.sigmoid(self.mlp(torch.cat(parts, -1)))

    def mask_keep(self, xn: torch.Tensor) -> torch.Tensor:
        """Whether normalised points (N, 3) lie in occupied voxels of the alpha mask (N,) bool."""
        if self.alpha_mask.numel() == 1:
            return torch.ones(len(xn), dtype=torch.bool, device=xn.device)
        g = xn[None, :, None, None, :]
        v = F.grid_sample(self.alpha_mask, g, mode="nearest", align_corners=True)
        return v.view(-1) > 0.5

    @torch.no_grad()
    def update_alpha_mask(self, chunk: int = 65536) -> float:
        """Recompute the occupancy mask at the current resolution (TensoRF updateAlphaMask); share kept."""
        res = self.resolution
        axes = [torch.linspace(-1, 1, r, device=self.box_min.device) for r in res]
        zz, yy, xx = torch.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        pts = torch.stack([xx, yy, zz], -1).reshape(-1, 3)
        sig = torch.cat([self.density_n(pts[i : i + chunk]) for i in range(0, len(pts), chunk)])
        alpha = 1 - torch.exp(-sig * self.step_m / self.unit_m * self.cfg.distance_scale)
        alpha = alpha.view(1, 1, res[2], res[1], res[0])
        alpha = F.max_pool3d(alpha, kernel_size=3, padding=1, stride=1)
        self.alpha_mask = (alpha > self.cfg.alpha_mask_threshold).float()
        return float(self.alpha_mask.mean())

    # ------------------------------------------------------------------ rendering
    def num_samples(self) -> int:
        diag = float(torch.linalg.norm(self.size_m))
        return int(min(self.cfg.max_samples, math.ceil(diag / self.step_m)))

    def render_rays(
        self,
        origins: torch.Tensor,
        dirs: torch.Tensor,
        *,
        image_idx: torch.Tensor | None = None,
        jitter: torch.Generator | None = None,
        t_range: tuple[torch.Tensor, torch.Tensor] | None = None,
        n_samples: int | None = None,
        background: bool = True,
        with_alpha: bool = False,
    ) -> dict[str, torch.Tensor]:
        """Volume-render rays (origins (B, 3) ENU metres, unit dirs (B, 3)).

        Returns ``rgb`` (B, 3) in [0, 1], ``depth`` (B,) expected ray distance in metres of the box content
        (not normalised by opacity), ``opacity`` (B,). ``jitter`` (a generator) randomises sample offsets
        (training); ``t_range`` replaces the box intersection by explicit (near, far) (B,) metres.
        ``with_alpha`` adds ``alpha`` (B, n), the sample opacities (for the opacity regularisers), their
        compositing ``weights`` (B, n) and the sample distances ``t`` (B, n) metres.
        """
        b = len(origins)
        if t_range is None:
            safe = torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
            t0 = (self.box_min - origins) / safe
            t1 = (self.box_max - origins) / safe
            near = torch.minimum(t0, t1).amax(-1).clamp_min(1e-3 * float(torch.linalg.norm(self.size_m)))
            far = torch.maximum(t0, t1).amin(-1)
            n = n_samples or self.num_samples()
            step = max(self.step_m, float(torch.linalg.norm(self.size_m)) / n)
            steps = torch.full((b,), step, device=origins.device)
        else:
            near, far = t_range
            n = n_samples or self.cfg.ray_cache.samples_per_ray
            steps = (far - near) / n
        offs = torch.arange(n, device=origins.device, dtype=torch.float32)[None, :]
        shift = torch.rand(b, 1, generator=jitter).to(origins.device) if jitter is not None else 0.5
        offs = offs + shift  # stratified in training, mid-point otherwise
        t = near[:, None] + offs * steps[:, None]  # (B, n)
        valid = t <= far[:, None]
        xyz = origins[:, None, :] + t[..., None] * dirs[:, None, :]
        xn = self.normalise(xyz)
        valid &= (xn.abs() <= 1).all(-1)
        idx = valid.nonzero(as_tuple=True)
        if len(idx[0]):
            keep = self.mask_keep(xn[idx])
            idx = (idx[0][keep], idx[1][keep])
        sigma = torch.zeros(b, n, device=origins.device)
        if len(idx[0]):
            sigma = sigma.index_put(idx, self.density_n(xn[idx]))
        delta = steps[:, None] / self.unit_m * self.cfg.distance_scale
        alpha = 1 - torch.exp(-sigma * delta)
        trans = torch.cumprod(torch.cat([torch.ones(b, 1, device=origins.device), 1 - alpha + 1e-10], -1), -1)
        weights = alpha * trans[:, :-1]
        shade_idx = (weights > WEIGHT_THRESHOLD).nonzero(as_tuple=True)
        rgb = torch.zeros(b, n, 3, device=origins.device)
        if len(shade_idx[0]):
            img = image_idx[shade_idx[0]] if image_idx is not None else None
            rgb = rgb.index_put(shade_idx, self.shade(xn[shade_idx], dirs[shade_idx[0]], img))
        acc = weights.sum(-1)
        rgb_map = (weights[..., None] * rgb).sum(1)
        if background:
            rgb_map = rgb_map + (1 - acc)[:, None] * self.background(dirs)
        depth = (weights * t).sum(-1)
        out = {"rgb": rgb_map.clamp(0, 1), "depth": depth, "opacity": acc}
        if with_alpha:
            out["alpha"], out["weights"], out["t"] = alpha, weights, t
        return out

    # ------------------------------------------------------------------ regularisers
    def density_l1(self) -> torch.Tensor:
        """TensoRF L1: mean absolute value of the density planes and lines."""
        return sum(
            p.abs().mean() + line.abs().mean() for p, line in zip(self.density_plane, self.density_line, strict=True)
        )

    @staticmethod
    def alpha_l1(alpha: torch.Tensor) -> torch.Tensor:
        """Mean over rays of the summed sample opacities ``alpha`` (B, n): pushes empty space to zero."""
        return alpha.sum(-1).mean()

    @staticmethod
    def alpha_entropy(alpha: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
        """Mean over rays of the summed binary entropy (nats) of sample opacities (B, n): each toward 0 or 1.

        Only samples with some opacity count (masked or empty samples have alpha = 0 and no gradient).
        """
        a = alpha.clamp(eps, 1 - eps)
        h = -(a * torch.log(a) + (1 - a) * torch.log(1 - a))
        return torch.where(alpha > eps, h, torch.zeros_like(h)).sum(-1).mean()

    @staticmethod
    def _tv(planes) -> torch.Tensor:
        total = 0.0
        for p in planes:
            total = (
                total
                + ((p[:, :, 1:, :] - p[:, :, :-1, :]) ** 2).mean()
                + ((p[:, :, :, 1:] - p[:, :, :, :-1]) ** 2).mean()
            )
        return total

    def tv_density(self) -> torch.Tensor:
        return self._tv(self.density_plane)

    def tv_app(self) -> torch.Tensor:
        return self._tv(self.app_plane)
