"""Localiser presets (IFFNeRF-style ray-query matching): kw-only dataclasses in a plain-dict registry.

``tiny`` is for tests (seconds), ``cpu`` for a 2-core CPU (minutes), ``full`` the IFFNeRF paper scale for a GPU
(docs/NEURAL.md "The localiser"; METHOD.md "Ray-query matching").
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass

from histscene.errors import HistsceneError

QUERY_CONTEXTS = ("none", "layout")  # LocaliserConfig.query_context


@dataclass(kw_only=True)
class LocaliserConfig:
    """One localiser preset. The token width C is not here: it is taken from the tokens (any backbone)."""

    name: str  # preset name (recorded in checkpoints and results)
    # --- ray encoder (METHOD.md: PE of origin 8, direction 8, colour 6 -> 141-d -> MLP 256-256 + skip -> d)
    origin_freqs: int = 8  # positional-encoding frequencies of the ray origin (box-normalised to [-1, 1])
    direction_freqs: int = 8  # frequencies of the unit direction u
    colour_freqs: int = 6  # frequencies of the rendered RGB in [0, 1]
    hidden: int = 256  # width of the ray MLP's hidden layers
    width: int = 384  # d: ray features, projected tokens and attention width (DINOv2 ViT-S/14: 384)
    token_pos_freqs: int = 4  # frequencies of the 2-D token-position code added to the queries (grid in [-1, 1])
    # tokens standardised per channel (mean / std of the training frames' tokens, kept in the checkpoint) before
    # W_q: backbones' token scales differ (the classical patch descriptor's unit-norm 256-d patches are ~0.06 per
    # channel, DINOv2's layer-normed tokens ~1), and unscaled small tokens left the queries to the position code,
    # so the scores ignored the image (docs/NEURAL.md); False: the raw tokens, as the paper
    standardise_tokens: bool = True
    # image context added to every query (QUERY_CONTEXTS): "none" is the paper's (DINOv2's last-layer tokens carry
    # the whole image through self-attention); "layout": the standardised tokens average-pooled to a
    # ``context_grid`` x ``context_grid`` grid, flattened, MLP (``hidden``) -> d, for backbones whose tokens are
    # local descriptors and so cannot tell where the camera stands (docs/NEURAL.md "Query context")
    query_context: str = "none"
    context_grid: int = 4
    # --- target (paper Eq. 5-6): s~ = 1 - tanh(delta / lambda), normalised to sum K
    lambda_m: float | None = None  # lambda in scene metres; None: lambda_fraction x the cache points' box side
    lambda_fraction: float = 0.1  # IFFNeRF's lambda = 1 scene unit on scenes ~3 units wide; scaled to metres
    # --- training (IFFNeRF: Adam 4e-3, 1500 steps x 32 images, all rays)
    steps: int = 1500  # optimiser steps
    images_per_step: int = 32  # training images (contemporary frames with poses) per step
    rays_per_step: int | None = None  # candidate rays per step, drawn from the cache; None: all of them
    resample_every: int = 10  # IFFNeRF: draw a fresh ray subset every 10 steps (only when rays_per_step)
    lr: float = 4e-3  # Adam learning rate
    lr_final_ratio: float = 0.1  # exponential decay of the rate to this share at the last step
    # --- pose recovery (paper Eq. 7)
    top_k: int = 100  # IFFNeRF: the 100 best-scoring rays (one per origin) define the pose
    inference_rays: int | None = None  # rays scored at inference (seeded subset of the cache); None: all
    seed: int = 0  # seeds the initialisation, the image and ray draws
    device: str | None = None  # torch device; None: CUDA when available, else the CPU
    # torch intra-op threads while training on the CPU; None: torch's default. The trained weights depend on the
    # thread count (the order of floating-point sums), so a fixed count gives the same weights on any machine
    cpu_threads: int | None = None

    def __post_init__(self):
        if self.query_context not in QUERY_CONTEXTS:
            raise HistsceneError(
                f"localiser preset {self.name!r}: query_context {self.query_context!r}; "
                f"known: {', '.join(QUERY_CONTEXTS)}"
            )
        if self.context_grid < 1:
            raise HistsceneError(f"localiser preset {self.name!r}: context_grid must be >= 1, got {self.context_grid}")

    def digest(self) -> str:
        """Hash of the fields that change the trained weights (not the pose-recovery or inference fields)."""
        skip = {"name", "top_k", "inference_rays", "device", "cpu_threads"}
        d = {k: v for k, v in dataclasses.asdict(self).items() if k not in skip}
        if d["query_context"] == "none":  # checkpoints from before the option keep their digest
            d.pop("query_context")
            d.pop("context_grid")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


PRESETS: dict[str, LocaliserConfig] = {
    # tests: a few seconds on one core
    "tiny": LocaliserConfig(
        name="tiny", hidden=32, width=16, steps=40, images_per_step=4, rays_per_step=512, top_k=16,
        origin_freqs=4, direction_freqs=4, colour_freqs=2, token_pos_freqs=2, cpu_threads=1,
    ),
    # a 2-core CPU (METHOD.md: width 128, ray features once per step, cached tokens, 8-16 images per step)
    "cpu": LocaliserConfig(
        name="cpu", hidden=128, width=128, steps=600, images_per_step=8, rays_per_step=8192, top_k=100,
        inference_rays=None, cpu_threads=1,
    ),
    # IFFNeRF paper scale, for a GPU
    "full": LocaliserConfig(name="full"),
}  # fmt: skip


def get_preset(name: str) -> LocaliserConfig:
    """A copy of a named preset (``tiny``, ``cpu``, ``full``)."""
    if name not in PRESETS:
        raise HistsceneError(f"unknown localiser preset {name!r}; known: {', '.join(PRESETS)}")
    return dataclasses.replace(PRESETS[name])
