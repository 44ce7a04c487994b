"""TensoRF training presets: kw-only dataclasses in a plain-dict registry.

``tiny`` is for tests (seconds), ``cpu`` is the default on a laptop-class CPU (minutes), ``full`` holds the
TensoRF paper-scale defaults (Chen et al. 2022, VM-192 / ``configs/*.txt``) and the IFFNeRF candidate-ray
sizes, meant for a GPU.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field

from histscene.errors import HistsceneError


@dataclass(kw_only=True)
class RayCacheConfig:
    """The candidate-ray cache (paper Sec. 3.1, IFFNeRF's surface sampling)."""

    num_points: int = 20_000  # G, IFFNeRF default
    epochs: int = 4  # IFFNeRF: 4 epochs of the thresholded walk, tau recomputed each epoch
    rounds: int = 200  # IFFNeRF: up to 200 proposal rounds per epoch
    proposals_per_point: int = 5  # IFFNeRF: ~5 G proposals per round
    walk_sigma_frac: float = 0.10  # half-normal step scale, share of the largest box side (METHOD.md)
    percentile: float = 60.0  # paper Sec. 3.1: tau = 60th percentile of the current points' opacity
    snap_to_surface: bool = True  # extra: move each walked point to the visible surface along its normal
    snap_min_opacity: float = 0.5  # a snap ray must reach this opacity, else the point is resampled
    # the snap ray starts this many voxels (final grid) out along the normal; it was 5 % of the largest box
    # side (~1 m on the synthetic scene), which with noisy normals inside solids moved points off the surface
    snap_lift_voxels: float = 4.0
    snap_rounds: int = 2  # "normal" mode: snap, re-estimate the normal at the new point, snap again
    # "view": the first surface seen from a training camera towards the walked point, normal oriented to that
    # camera (walked points inside solids had inward normals: measured 80 deg median error); "normal": along n
    snap_mode: str = "view"
    # "view" mode: normals this far in front of the surface. Measured on four demo checkpoints (docs/NEURAL.md):
    # 1.5 voxels beat 2 on each (run 19: 20.3 vs 24.0 deg; 1: 21.2, 3: 44.8); the synthetic scene: 36 deg vs 50 at 0
    normal_offset_voxels: float = 1.5
    # "view" snap: the camera of each point is drawn among those that see it within this angle of their
    # optical axis (~the image half-diagonal of a phone); None: among all cameras, the earlier behaviour (a
    # camera that never looked there sees floaters the training never had to clear)
    snap_view_cone_deg: float | None = 30.0
    # "view" snap: how normals are measured (histscene.neural.rays.NORMAL_MODES): "gradient" -grad sigma
    # in front of the surface; "depth" the cross product of 4 neighbouring surface hits from the same camera
    normal_mode: str = "gradient"
    normal_stencil_voxels: float = 3.0  # "depth": the 4 neighbouring rays pass this far beside the point
    normal_jitter_voxels: float = 0.5  # normals: gradient averaged over 8 jittered positions this far apart
    # a point whose 8 jittered gradients disagree (length of their sum / sum of their lengths below this, i.e.
    # a spread of more than ~18 deg) has no well-defined normal: it is replaced by a seeded copy of a point that
    # has one. Measured on five demo checkpoints (docs/NEURAL.md): 20.3 -> 17.1 deg on the preset's; None keeps all
    normal_min_agreement: float | None = 0.95
    samples_per_ray: int = 20  # IFFNeRF: 20 samples centred on the point when rendering a ray's colour
    segment_voxels: float = 4.0  # length of that marched segment, in voxels of the final grid
    seed: int = 0  # the cache is a deterministic function of (checkpoint, this config)


@dataclass(kw_only=True)
class TensorfConfig:
    """One TensoRF (VM decomposition) training preset. Lengths in voxels unless a unit is given."""

    name: str
    # --- data
    max_image_size: int = 800  # px, long side the training images are downscaled to (TensoRF Blender: 800)
    holdout_every: int = 8  # every 8th contemporary image (by name) is held out: the LLFF/mip-NeRF convention
    # which sparse points bound the box (histscene.neural.data.BOX_MODES): "landmark" those near the cameras'
    # optical axes (street photos frame the landmark; all points gave a 133 m box, ~1 m voxels, on the demo),
    # "points" all of them (the earlier behaviour, for object-centric captures)
    box_mode: str = "landmark"
    # "landmark": points within this many times the cameras' median distance to where their axes converge
    landmark_radius: float = 1.0
    landmark_cone_deg: float = 20.0  # "landmark": a point counts for a camera within this angle of its axis
    landmark_score_percentile: float = 50.0  # "landmark": keep points scoring at least this percentile
    # "landmark": margin per side; the looked-at points thin out at the landmark's top and base (demo: the
    # 98th z percentile is 15.8 m on a 21.5 m gate), so it is wider than box_margin
    landmark_margin: float = 0.25
    # "landmark": margin above it: cameras on the street see the top at grazing angles and few points land
    # there (demo: 98th z percentile 14.5 m; the attic ends at 18 m, its sculpture at 21.5 m; at 0.25 the box
    # cut the attic, whose remaining slab was fitted as fog, with 17 % of the cache normals flipped)
    landmark_margin_top: float = 0.5
    # what the grid covers (histscene.neural.model.SPACES): "box" the box only, rays leaving it see the
    # background; "contracted" also everything around it, per-axis contracted (mip-NeRF 360 style): the
    # square's pavement and facades get geometry and parallax instead of a direction-only background
    space: str = "box"
    contract_outer: float = 1.0  # "contracted": grid half-widths given to the outside (1: half the grid)
    box_percentiles: tuple[float, float] = (2.0, 98.0)  # robust scene box from the sparse points, per axis
    box_margin: float = 0.10  # box grown by this share of its size on each side (SfM points are sparse)
    min_points: int = 20  # fewer sparse points than this cannot define a box: a clear error
    # --- grids (TensoRF defaults: 128^3 -> 300^3, upsampled at 2000/3000/4000/5500/7000)
    grid_init: int = 128  # voxels per side (cube root of the voxel count) at the start
    grid_final: int = 300  # voxels per side after the last upsampling
    upsample_steps: tuple[int, ...] = (2000, 3000, 4000, 5500, 7000)
    alpha_mask_steps: tuple[int, ...] = (2000, 4000)  # TensoRF: alpha-mask pruning at these steps
    alpha_mask_threshold: float = 1e-4  # TensoRF alpha_mask_thres (alpha of one step)
    density_components: int = 16  # TensoRF n_lamb_sigma
    app_components: int = 48  # TensoRF n_lamb_sh
    app_dim: int = 27  # TensoRF data_dim_color
    mlp_width: int = 128  # TensoRF featureC
    feature_pe: int = 2  # TensoRF fea_pe
    view_pe: int = 2  # TensoRF view_pe
    # sigma = softplus(feature + shift). TensoRF's -10 relies on a white background to pull density up; with a
    # learned background nothing does, and samples below the weight threshold get no colour gradient. None:
    # derive the shift so that one sample step starts at opacity ``init_alpha`` (a thin fog filling the box).
    density_shift: float | None = None
    init_alpha: float = 0.01  # ~100 steps through the box keep every sample's weight above 1e-4
    distance_scale: float = 25.0  # TensoRF: alpha = 1 - exp(-sigma * delta * 25), delta in box units
    step_ratio: float = 0.5  # TensoRF: sample step = half a voxel
    max_samples: int = 1024  # cap on samples per ray (TensoRF nSamples default 1e6 -> effectively box/step)
    # --- background for rays leaving the box (street scenes are not object-centric)
    background: str = "envmap"  # a key of histscene.neural.model.BACKGROUNDS
    envmap_height: int = 64  # equirectangular env map rows (width = 2x); the sky / far facades
    # "envmap_ground" / "room": the ground plane's texture cells on its longer side (~0.3 m on the demo's ~150 m)
    ground_cells: int = 512
    wall_cells: int = 128  # "room": wall texture cells up each wall (~0.15 m on the demo's ~19 m walls)
    # "envmap_ground" / "room": the ground's (x, y) extent and the room's walls: per-axis percentiles of all
    # sparse points, no margin; the walls stand where the facade points are (the 2-98 box grown by 10 %
    # put them ~20 m behind the demo square's facades, the street points pull the extreme percentiles out)
    room_percentiles: tuple[float, float] = (5.0, 95.0)
    room_margin: float = 0.0
    ground_percentile: float = 5.0  # "envmap_ground": plane height = this percentile of the sparse points' z
    appearance_dim: int = 0  # per-image appearance code fed to the shading MLP (0: off)
    # per-image RGB gain on the rendered pixel (3 numbers per image): phone shots differ in auto exposure
    # and white balance (the demo: gain 0.85-1.15, white balance 0.93-1.07), which a shared model can only
    # average into blur; held-out views render at gain 1
    colour_gain: bool = False
    lr_gain: float = 5e-3  # Adam rate of the log gains: ~0.15 in a few hundred steps
    # --- optimisation (TensoRF defaults)
    steps: int = 30_000
    batch_rays: int = 4096
    lr_grid: float = 0.02
    lr_mlp: float = 1e-3
    # the env map is a grid too: at the MLP's 1e-3 it learnt the sky ~20x slower than the box grids, which
    # then painted the sky into the top of the box as view-dependent floaters (measured on the synthetic scene)
    lr_background: float = 0.02
    lr_decay_ratio: float = 0.1  # learning rates decay exponentially to 0.1x over the run
    l1_weight_initial: float = 8e-5  # TensoRF L1 on density before the first alpha mask
    l1_weight_rest: float = 4e-5  # TensoRF L1 after it
    # The feature L1 above pulls features to 0, i.e. sigma to softplus(shift): with the derived shift that is
    # the initial fog, not empty space. These act on the rendered sample opacities instead (0: off).
    alpha_l1_weight: float = 0.0  # x mean over rays of the sum of sample alphas: empty space -> 0
    alpha_entropy_weight: float = 0.0  # x mean over rays of the summed binary entropy of sample alphas (-> 0/1)
    distortion_weight: float = 0.0  # x mip-NeRF 360's distortion loss on the compositing weights (0: off)
    reg_start: int = 0  # step the two opacity regularisers start at (geometry forms from the fog first)
    # TensoRF uses TV only for forward-facing scenes (LLFF: 1.0). Measured here: at 0.1 its gradient outweighs
    # the photometric one ~30x on a fresh grid and training stalls at the background-only PSNR.
    tv_weight_density: float = 0.0
    tv_weight_app: float = 0.0
    # --- bookkeeping
    # CPU threads for torch during training and the cache (None: torch's default). On 2 cores shared with
    # other jobs one thread ran a step 9x faster than two (0.16 vs 1.49 s, load average 5: two OpenMP
    # threads wait on each other when one is descheduled); on an idle machine two are ~1.5x faster
    cpu_threads: int | None = None
    checkpoint_every: int = 1000  # steps between resume checkpoints
    eval_every: int = 1000  # steps between held-out PSNR measurements (the PSNR-vs-time curve)
    eval_max_images: int = 4  # held-out images rendered at each eval_every (all at the end)
    seed: int = 0
    ray_cache: RayCacheConfig = field(default_factory=RayCacheConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def digest(self) -> str:
        """Short hash of the training preset (a checkpoint stores it, and refuses another preset's).

        The ray-cache settings are left out: the cache is rebuilt from a finished checkpoint whenever they
        change (``render.build_neural_scene`` compares them), which must not force a retrain.
        """
        data = {k: v for k, v in self.to_dict().items() if k != "ray_cache"}
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]

    @classmethod
    def from_dict(cls, data: dict) -> TensorfConfig:
        data = dict(data)
        data["ray_cache"] = RayCacheConfig(**data.get("ray_cache", {}))
        for key in ("box_percentiles", "room_percentiles", "upsample_steps", "alpha_mask_steps"):
            if key in data:  # fields added later are absent from older checkpoints: their defaults apply
                data[key] = tuple(data[key])
        return cls(**data)


PRESETS: dict[str, TensorfConfig] = {
    # seconds: for tests only
    "tiny": TensorfConfig(
        name="tiny",
        max_image_size=48,
        holdout_every=4,
        grid_init=16,
        grid_final=24,
        upsample_steps=(30,),
        alpha_mask_steps=(40,),
        density_components=4,
        app_components=8,
        app_dim=12,
        mlp_width=32,
        max_samples=32,
        envmap_height=8,
        steps=80,
        batch_rays=128,
        init_alpha=0.05,  # a denser start fills the tiny box in fewer steps (measured: +2 dB at 80 steps)
        lr_decay_ratio=0.3,  # a short run: decay less
        lr_background=1e-3,  # in 80 steps a fast env map takes the blocks' pixels too (measured: 15 % opaque)
        checkpoint_every=20,
        eval_every=30,
        eval_max_images=2,
        # "normal" snap: after 80 unregularised steps the box is still fog, and the median termination seen
        # from a camera lies in that fog (measured: 15 % of points near a surface vs > 50 %)
        ray_cache=RayCacheConfig(num_points=200, epochs=2, rounds=10, samples_per_ray=8, snap_mode="normal"),
    ),
    # minutes on 2 CPU cores: METHOD.md's scale-down (grid 48^3 -> 100^3 in the box, components 8/16, MLP 64)
    "cpu": TensorfConfig(
        name="cpu",
        max_image_size=160,  # px: 160x120 training images keep ~0.5 M rays for ~100 photos
        # the box (the landmark) keeps 48^3 -> 100^3 voxels; "contracted" doubles each axis for the outside.
        # Measured on the default demo (docs/NEURAL.md): 1500 steps to 100^3 gave the cache better normals than
        # 3000 to 128^3 (28.7 vs 35.2 deg) at the same held-out PSNR (17.3 vs 17.0 dB) in half the time
        grid_init=48,
        grid_final=100,
        upsample_steps=(400, 800, 1200),
        # earlier than TensoRF's 2000/4000: pruning the emptied sky halves the samples (measured)
        alpha_mask_steps=(250, 600),
        density_components=8,
        app_components=16,
        mlp_width=64,
        step_ratio=1.0,  # one voxel per step: half the samples of TensoRF's 0.5 (measured: shading dominates)
        max_samples=128,
        envmap_height=32,
        # the square's pavement and facades in the grid (contracted) and the sky as an env map: measured on the
        # default demo against the landmark box with the ground-plane background (docs/NEURAL.md, runs 8 / 11):
        # normals 66 -> 35 deg, cache 84 -> 90 % near a surface, depth error 2.0 -> 0.8 m, PSNR 17.2 -> 17.0 dB
        space="contracted",
        background="envmap",
        colour_gain=True,  # runs 8 / 10: +0.3 dB held-out, +0.7 dB gain-fitted, cache 84 % vs 77 %
        distortion_weight=0.01,  # mip-NeRF 360's weight; run 13 vs 12: depth error 1.31 -> 0.96 m
        steps=1500,
        # run 18 vs 17 (docs/NEURAL.md): 1024 rays per step instead of 512, +0.3 dB held-out, normals 31 -> 24 deg,
        # depth error 0.89 -> 0.56 m, 3.0 -> 5.5 training minutes (the 10-minute budget allows it)
        batch_rays=1024,
        # the synthetic scene grew sky-coloured floaters in the empty top of the box without these (measured)
        init_alpha=0.003,  # a thinner start leaves the sky to the env map from step 0 (measured)
        alpha_l1_weight=1e-3,
        alpha_entropy_weight=1e-3,
        reg_start=100,
        cpu_threads=None,  # torch default (all cores); 1 helps only on a machine shared with other jobs
        checkpoint_every=250,
        eval_every=250,
        eval_max_images=3,
        ray_cache=RayCacheConfig(num_points=2000, epochs=4, rounds=50),
    ),
    # the paper-scale defaults, for a GPU
    "full": TensorfConfig(name="full"),
}


def get_preset(name: str) -> TensorfConfig:
    """A copy of a named preset (``tiny``, ``cpu``, ``full``)."""
    if name not in PRESETS:
        raise HistsceneError(f"unknown neural preset {name!r}; known: {', '.join(PRESETS)}")
    return dataclasses.replace(PRESETS[name])
