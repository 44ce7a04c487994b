"""TensoRF with the VM decomposition (Chen et al., ECCV 2022), re-implemented for histscene.

Frames and units: the model lives in the scene's ENU frame (metres). Inside it normalises points to the scene
box, ``[-1, 1]`` per axis (``align_corners=True`` grid sampling). Density ``sigma`` is per *box unit*, where
one box unit is half the largest side of the box; a sample of length ``delta`` metres has
``alpha = 1 - exp(-sigma * delta / unit_m * distance_scale)`` (TensoRF's distance_scale = 25).

Space (``cfg.space``). ``box``: the grid fills the box; rays leaving it see the background. ``contracted``:
the grid also covers everything around the box, as mip-NeRF 360 does for unbounded scenes, but with a
*per-axis* contraction so that axis-aligned planes (the ground, a square's facades) stay axis-aligned planes,
which the plane/line factors represent exactly: with ``x`` the box coordinate in ``[-1, 1]`` per axis,
``u = x`` inside and ``u = sign(x) * (1 + b * (1 - 1/q))``, ``q = 1 + (|x| - 1) / L``, outside
(``b = contract_outer``; ``L`` one box unit, half the largest box side, on every axis), so
``u`` spans ``(-(1 + b), 1 + b)`` and infinity maps to the grid's faces. Rays are marched one step per
``step_ratio`` contracted voxels (the step in metres grows with ``q**2`` outside the box), and ``sigma`` is
a density per contracted length there (each outside step counts as the metres it would cross inside),
a reparametrisation that leaves the compositing weights unchanged.

Rays leaving the box (or, contracted, the far faces of the grid) see a background model (``BACKGROUNDS``):
street-level photographs are not object-centric, most pixels of a street view show sky and far facades that
no box of reasonable size contains. The default is a learned equirectangular environment map indexed by the
ray direction: it costs one bilinear lookup per ray, cannot hide scene geometry (it does not depend on the
ray origin, so it cannot fit parallax), and gives the sky a smooth, well-posed model.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from histscene.errors import HistsceneError
from histscene.neural.config import TensorfConfig

MAT_IDS = ((0, 1), (0, 2), (1, 2))  # plane axes: XY, XZ, YZ
VEC_IDS = (2, 1, 0)  # line axes paired with them: Z, Y, X
WEIGHT_THRESHOLD = 1e-4  # TensoRF rayMarch_weight_thres: samples below it skip the shading MLP


SPACES = ("box", "contracted")  # TensorfConfig.space: what the grid covers (module docstring)


def grid_span(cfg: TensorfConfig) -> float:
    """Half-width of the grid in contracted units: 1 for ``box``, ``1 + contract_outer`` for ``contracted``."""
    if cfg.space not in SPACES:
        raise HistsceneError(f"unknown neural space {cfg.space!r}; known: {', '.join(SPACES)}")
    return 1.0 + cfg.contract_outer if cfg.space == "contracted" else 1.0


def grid_resolution(box_min: np.ndarray, box_max: np.ndarray, n_per_side: int, span: float = 1.0) -> list[int]:
    """Voxels per axis for ``n_per_side**3`` cubic voxels filling the box (TensoRF N_to_reso).

    ``span`` > 1 (contracted space): the grid reaches ``span`` box half-widths per side, with the box itself
    keeping the voxels of ``n_per_side``.
    """
    size = np.asarray(box_max, float) - np.asarray(box_min, float)
    voxel = (np.prod(size) / n_per_side**3) ** (1 / 3)
    return [max(2, int(round(span * s / voxel))) for s in size]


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

    def forward(self, dirs: torch.Tensor, origins: torch.Tensor | None = None) -> torch.Tensor:
        """Unit directions (N, 3), ENU -> colours (N, 3) in [0, 1] (``origins`` ignored: no parallax)."""
        lon = torch.atan2(dirs[:, 1], dirs[:, 0]) / math.pi  # [-1, 1]
        lat = -torch.asin(dirs[:, 2].clamp(-1, 1)) / (math.pi / 2)  # zenith at the top row
        grid = torch.stack([lon, lat], dim=-1)[None, :, None, :]
        out = F.grid_sample(self.map, grid, mode="bilinear", padding_mode="border", align_corners=True)
        return torch.sigmoid(out[0, :, :, 0].T)


class GroundEnvMap(nn.Module):
    """The env map above the horizon and a flat textured ground plane below it (street scenes).

    A ray going down (``d_z < 0``) meets the plane ``z = ground_z`` (ENU metres); where that hit lies in the
    ground rectangle ``[ground_lo, ground_hi]`` (x, y metres) its colour is a bilinear lookup in an RGB
    texture of ``ground_cells`` cells on the longer side, else the env map's. Unlike the env map the ground
    depends on the ray origin: the pavement seen beside and in front of the cameras, outside a box fitted to
    the landmark, has parallax that no direction-only model can fit. The plane comes from the sparse points
    (``set_ground``, stored as buffers in the checkpoint).
    """

    extent = "ground"  # set_ground gets the box of all sparse points (data.SceneData.ground_lo / _hi)

    def __init__(self, cfg: TensorfConfig):
        super().__init__()
        self.env = EnvMap(cfg)
        n = cfg.ground_cells
        self.texture = nn.Parameter(torch.zeros(1, 3, n, n))
        self.register_buffer("ground_z", torch.tensor(0.0))
        self.register_buffer("ground_lo", torch.tensor([-1.0, -1.0]))
        self.register_buffer("ground_hi", torch.tensor([1.0, 1.0]))

    @torch.no_grad()
    def set_ground(self, z: float, lo, hi, top: float | None = None) -> None:
        """The plane height ``z`` and its (x, y) rectangle ``lo``, ``hi`` (2,), ENU metres (``top`` unused)."""
        self.ground_z.fill_(float(z))
        self.ground_lo.copy_(torch.as_tensor(np.asarray(lo, np.float32)[:2]))
        self.ground_hi.copy_(torch.as_tensor(np.asarray(hi, np.float32)[:2]))

    def forward(self, dirs: torch.Tensor, origins: torch.Tensor | None = None) -> torch.Tensor:
        """Unit directions (N, 3) and origins (N, 3), ENU -> colours (N, 3) in [0, 1]."""
        sky = self.env(dirs)
        if origins is None:
            return sky
        down = dirs[:, 2] < -1e-3
        t = (self.ground_z - origins[:, 2]) / torch.where(down, dirs[:, 2], -torch.ones_like(dirs[:, 2]))
        hit = origins[:, :2] + t[:, None] * dirs[:, :2]
        uv = (hit - self.ground_lo) / (self.ground_hi - self.ground_lo) * 2 - 1
        on = down & (t > 0) & (uv.abs() <= 1).all(-1)
        if not bool(on.any()):
            return sky
        grid = uv[on][None, :, None, :]
        out = F.grid_sample(self.texture, grid, mode="bilinear", padding_mode="border", align_corners=True)
        ground = torch.sigmoid(out[0, :, :, 0].T)
        return sky.index_put((on.nonzero(as_tuple=True)[0],), ground)


class RoomBackground(nn.Module):
    """A textured "room" around the scene: ground, four walls, and the env map as its ceiling (street scenes).

    The room is the ``room_percentiles`` box of all sparse points (``set_ground``: floor at ``ground_z``,
    walls at the (x, y) rectangle ``[lo, hi]``, up to ``top``, ENU metres). A ray ends where it leaves the room:
    through the floor it takes the ground texture (``ground_cells`` cells on the longer side), through a wall
    that wall's texture (``ground_cells`` along it, ``wall_cells`` up it), through the ceiling (or missing
    the room) the env map. Facades around a square and the pavement seen outside a landmark box then have
    roughly the right distance, hence parallax between the cameras, which a direction-only env map cannot fit.
    """

    extent = "room"  # set_ground gets the room_percentiles box (data.SceneData.room_lo / _hi)

    def __init__(self, cfg: TensorfConfig):
        super().__init__()
        self.env = EnvMap(cfg)
        n, m = cfg.ground_cells, cfg.wall_cells
        self.texture = nn.Parameter(torch.zeros(1, 3, n, n))  # floor: rows y, columns x
        self.walls = nn.Parameter(torch.zeros(4, 3, m, n))  # x-min, x-max (columns y), y-min, y-max (columns x)
        self.register_buffer("room_lo", torch.tensor([-1.0, -1.0, 0.0]))
        self.register_buffer("room_hi", torch.tensor([1.0, 1.0, 1.0]))

    @torch.no_grad()
    def set_ground(self, z: float, lo, hi, top: float | None = None) -> None:
        """Floor height ``z``, wall rectangle ``lo``, ``hi`` ((x, y) metres) and ceiling ``top`` (ENU m)."""
        lo, hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
        top = float(z) + float(max(hi[:2] - lo[:2])) / 4 if top is None else float(top)
        self.room_lo.copy_(torch.tensor([lo[0], lo[1], float(z)]))
        self.room_hi.copy_(torch.tensor([hi[0], hi[1], max(top, float(z) + 1.0)]))

    @staticmethod
    def _lookup(tex: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        out = F.grid_sample(tex[None], uv.clamp(-1, 1)[None, :, None, :], mode="bilinear", align_corners=True)
        return torch.sigmoid(out[0, :, :, 0].T)

    def forward(self, dirs: torch.Tensor, origins: torch.Tensor | None = None) -> torch.Tensor:
        """Unit directions (N, 3) and origins (N, 3), ENU -> colours (N, 3) in [0, 1]."""
        sky = self.env(dirs)
        if origins is None:
            return sky
        safe = torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
        t0, t1 = (self.room_lo - origins) / safe, (self.room_hi - origins) / safe
        t_exit, axis = torch.maximum(t0, t1).min(-1)
        t_entry = torch.minimum(t0, t1).amax(-1)
        hit_room = (t_exit > 0) & (t_exit >= t_entry)
        hit = origins + t_exit[:, None] * dirs
        rel = (hit - self.room_lo) / (self.room_hi - self.room_lo) * 2 - 1  # [-1, 1] per axis on the room
        positive = torch.gather(dirs, 1, axis[:, None])[:, 0] > 0
        out = sky.clone()
        faces = (
            (hit_room & (axis == 2) & ~positive, self.texture[0], rel[:, [0, 1]]),  # floor
            (hit_room & (axis == 0) & ~positive, self.walls[0], rel[:, [1, 2]]),
            (hit_room & (axis == 0) & positive, self.walls[1], rel[:, [1, 2]]),
            (hit_room & (axis == 1) & ~positive, self.walls[2], rel[:, [0, 2]]),
            (hit_room & (axis == 1) & positive, self.walls[3], rel[:, [0, 2]]),
        )
        for sel, tex, uv in faces:
            if bool(sel.any()):
                idx = sel.nonzero(as_tuple=True)[0]
                # texture rows run up the wall from the floor (v = -1 at the floor)
                out = out.index_put((idx,), self._lookup(tex, uv[idx]))
        return out


class BlackBackground(nn.Module):
    """No background: rays leaving the box are black (object-centric captures on black)."""

    def __init__(self, cfg: TensorfConfig):
        super().__init__()

    def forward(self, dirs: torch.Tensor, origins: torch.Tensor | None = None) -> torch.Tensor:
        return torch.zeros_like(dirs)


BACKGROUNDS: dict[str, type[nn.Module]] = {
    "envmap": EnvMap,
    "envmap_ground": GroundEnvMap,
    "room": RoomBackground,
    "none": BlackBackground,
}


class TensoRF(nn.Module):
    """The VM-decomposed radiance field over an ENU box, with a background model for rays that leave it."""

    def __init__(self, cfg: TensorfConfig, box_min, box_max, resolution: list[int], num_images: int):
        super().__init__()
        if cfg.background not in BACKGROUNDS:
            raise HistsceneError(f"unknown background {cfg.background!r}; known: {', '.join(BACKGROUNDS)}")
        self.cfg = cfg
        self.register_buffer("box_min", torch.as_tensor(np.asarray(box_min), dtype=torch.float32))
        self.register_buffer("box_max", torch.as_tensor(np.asarray(box_max), dtype=torch.float32))
        self.register_buffer("alpha_mask", torch.ones(1, 1, 1, 1, 1))  # (1, 1, Z, Y, X) occupancy, 1 = keep
        self.resolution = list(resolution)
        self.span = grid_span(cfg)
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
        # per-image colour gain (log, per channel), multiplying the whole rendered pixel: auto exposure and
        # white balance differ between phone shots; unseen views (image_idx None) get gain 1
        self.log_gain = nn.Parameter(torch.zeros(max(1, num_images), 3)) if cfg.colour_gain else None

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

    def gain_parameters(self) -> list[nn.Parameter]:
        return [self.log_gain] if self.log_gain is not None else []

    @property
    def size_m(self) -> torch.Tensor:
        return self.box_max - self.box_min

    @property
    def unit_m(self) -> float:
        """Metres per box unit (half the largest box side)."""
        return float(self.size_m.max()) / 2

    @property
    def voxel_m(self) -> float:
        """Mean voxel side inside the box at the current resolution, metres."""
        res = torch.tensor(self.resolution, dtype=torch.float32, device=self.size_m.device)
        return float((self.size_m * self.span / res).mean())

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
        """ENU metres (N, 3) -> grid coordinates in [-1, 1] (N, 3): the box's, or contracted (``space``)."""
        x = (xyz - self.box_min) / self.size_m * 2 - 1
        if self.span == 1:
            return x
        q = 1 + (x.abs() - 1).clamp_min(0) / self.contract_length
        u = torch.where(x.abs() <= 1, x, torch.sign(x) * (1 + (self.span - 1) * (1 - 1 / q)))
        return u / self.span

    @property
    def contract_length(self) -> torch.Tensor:
        """Per axis (3,), in box coordinates: the length outside the box that takes half the outer grid.

        One box unit (half the largest side) on every axis: the contraction is isotropic in metres, so a
        thin box (the demo gate's 17 m depth) does not crush the pavement in front of it.
        """
        return self.size_m.max() / self.size_m

    def inner_to_enu(self, xn: torch.Tensor) -> torch.Tensor:
        """Grid coordinates (N, 3) of points inside the box -> ENU metres (N, 3) (inverse of ``normalise``)."""
        lo, size = self.box_min.to(xn.device), self.size_m.to(xn.device)
        return lo + (xn * self.span + 1) / 2 * size

    def _contracted_samples(self, origins, dirs, n, shift):
        """Sample distances (B, n) metres and per-ray sample length (B,) in inner metres, contracted space.

        Each step advances ``step_ratio`` voxels of the contracted grid along the ray's dominant axis; the
        sample length used for alpha is what that step would cross inside the box (constant per ray).
        """
        res = torch.tensor(self.resolution, dtype=torch.float32, device=origins.device)
        per_m = (res - 1) / (self.size_m * self.span)  # contracted voxels per metre, inside the box
        g0 = (dirs.abs() * per_m).amax(-1)  # (B,) voxels per metre along the ray, inside
        b, length = self.span - 1, self.contract_length
        t = torch.full((len(origins),), self.step_m, device=origins.device)
        ts, dts = [], []
        for _ in range(n):
            x = ((origins + t[:, None] * dirs) - self.box_min) / self.size_m * 2 - 1
            q = 1 + (x.abs() - 1).clamp_min(0) / length
            c = torch.where(x.abs() <= 1, torch.ones_like(x), b / (length * q.square()))  # du/dx
            g = (dirs.abs() * c * per_m).amax(-1).clamp_min(1e-9)
            dt = (self.cfg.step_ratio / g).clamp_max(1e5)
            ts.append(t + shift * dt)
            dts.append(dt)
            t = (t + dt).clamp_max(1e7)
        return torch.stack(ts, -1), torch.stack(dts, -1), self.cfg.step_ratio / g0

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
        if self.span > 1:  # keep the points at infinity (the grid's faces) empty: the env map is the sky
            self.alpha_mask[..., [0, -1], :, :] = 0
            self.alpha_mask[..., :, [0, -1], :] = 0
            self.alpha_mask[..., :, :, [0, -1]] = 0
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
        shift = torch.rand(b, 1, generator=jitter).to(origins.device) if jitter is not None else 0.5
        if t_range is None and self.span > 1:
            n = n_samples or self.cfg.max_samples
            t, _, inner_len = self._contracted_samples(origins, dirs, n, shift[:, 0] if jitter is not None else 0.5)
            far = t[:, -1]
            steps = inner_len
        elif t_range is None:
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
        if t_range is not None or self.span == 1:
            offs = torch.arange(n, device=origins.device, dtype=torch.float32)[None, :]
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
        tau = sigma * delta  # optical depth of each sample
        alpha = 1 - torch.exp(-tau)
        # transmittance before each sample, exp(-sum of the earlier optical depths): the product of the
        # earlier (1 - alpha) without a concatenated column of ones (a dense copy of the (B, n) samples)
        cum = torch.cumsum(tau, -1)
        weights = alpha * torch.exp(-(cum - tau))
        shade_idx = (weights > WEIGHT_THRESHOLD).nonzero(as_tuple=True)
        acc = weights.sum(-1)
        rgb_map = torch.zeros(b, 3, device=origins.device)
        if len(shade_idx[0]):  # shaded samples only, summed per ray (no dense (B, n, 3) colour tensor)
            img = image_idx[shade_idx[0]] if image_idx is not None else None
            col = self.shade(xn[shade_idx], dirs[shade_idx[0]], img)
            rgb_map = rgb_map.index_add(0, shade_idx[0], weights[shade_idx][:, None] * col)
        if background:
            rgb_map = rgb_map + (1 - acc)[:, None] * self.background(dirs, origins)
        if self.log_gain is not None and image_idx is not None:
            # zero-mean log gains: the scene keeps the mean exposure, which is what an unseen view renders at
            rgb_map = rgb_map * torch.exp(self.log_gain[image_idx] - self.log_gain.mean(0))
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
    def distortion(weights: torch.Tensor) -> torch.Tensor:
        """mip-NeRF 360's distortion loss on compositing ``weights`` (B, n) of equally spaced samples.

        Mean over rays of ``sum_ij w_i w_j |s_i - s_j| + 1/3 sum_i w_i^2 ds``, ``s_i = (i + 1/2) / n``: it
        pulls each ray's weight into one compact interval (floaters in front of a training camera spread
        it). In O(n) with prefix sums. The samples are equally spaced in box voxels (``box``) or contracted
        voxels (``contracted``), which is the parametrisation mip-NeRF 360 regularises in.
        """
        n = weights.shape[-1]
        s = (torch.arange(n, device=weights.device, dtype=weights.dtype) + 0.5) / n
        ws = weights * s
        w_before = torch.cumsum(weights, -1) - weights
        ws_before = torch.cumsum(ws, -1) - ws
        inter = 2 * (weights * (s * w_before - ws_before)).sum(-1)
        intra = (weights.square()).sum(-1) / (3 * n)
        return (inter + intra).mean()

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
