"""Settings of the pixel-space translation models (CycleGAN, CUT, UNIT, MUNIT): one kw-only dataclass, presets
per model in a plain-dict registry (``PRESETS[model][preset]``).

``tiny`` is for smoke tests (seconds), ``cpu`` for a 2-core CPU (128 px, few residual blocks), ``full`` the
papers' scale (256 px, 9 residual blocks for CycleGAN / CUT, 4 for UNIT / MUNIT) for a GPU.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from histscene.errors import HistsceneError

MODELS = ("cyclegan", "cut", "unit", "munit")


@dataclass(kw_only=True)
class PixelConfig:
    """One translation preset; the loss weights default to each paper's."""

    name: str = "custom"  # preset name, recorded in the checkpoint
    model: str = "cyclegan"  # one of MODELS
    size: int = 128  # training crop side (px); images are resized so their shorter side has this many px
    width: int = 32  # generator channels of the first convolution (doubled per downsampling)
    downsamplings: int = 2  # stride-2 convolutions of the encoder (2: a 128 px crop -> 32 x 32 features)
    res_blocks: int = 3  # residual blocks at the lowest resolution (CycleGAN 256 px: 9)
    disc_width: int = 32  # PatchGAN channels of its first layer (doubled per strided layer, at most 8x)
    disc_layers: int = 3  # strided 4 x 4 layers of the PatchGAN (3: the 70 x 70 PatchGAN of pix2pix)
    style_dim: int = 8  # MUNIT: style code length
    nce_layers: tuple[int, ...] = (0, 1, 2, 3)  # CUT: encoder layers (input conv, downsamplings, first block)
    nce_patches: int = 64  # CUT: patches per layer and image (CUT: 256)
    nce_temperature: float = 0.07  # CUT: tau
    lambda_cycle: float = 10.0  # CycleGAN / UNIT: cycle L1 weight
    lambda_identity: float = 5.0  # CycleGAN: identity L1 weight (0.5 lambda_cycle)
    lambda_nce: float = 1.0  # CUT: PatchNCE weight (on x -> G(x) and, CUT not FastCUT, on y -> G(y))
    lambda_recon: float = 10.0  # UNIT / MUNIT: within-domain image reconstruction L1
    lambda_kl: float = 0.01  # UNIT: KL of the shared latent (0.1 in UNIT's config for the cycle term too)
    lambda_latent: float = 1.0  # MUNIT: content and style reconstruction L1
    lr: float = 2e-4  # Adam learning rate (CycleGAN / CUT: 2e-4; UNIT / MUNIT: 1e-4 in their configs)
    betas: tuple[float, float] = (0.5, 0.999)  # Adam betas
    steps: int = 2000  # optimisation steps (one generator and one discriminator update each)
    decay_from: float = 0.5  # share of the steps after which the learning rate falls linearly to 0
    batch_size: int = 1  # images per domain per step (CycleGAN: 1)
    min_images: int = 8  # fewer historic-train or target images is an error
    seed: int = 0  # initialisation, crops and noise
    device: str = "cpu"  # torch device; "auto": CUDA when available
    cpu_threads: int | None = None  # torch intra-op threads while training on the CPU; None: torch's default

    def __post_init__(self):
        if self.model not in MODELS:
            raise HistsceneError(f"unknown translation model {self.model!r}; known: {', '.join(MODELS)}")
        if self.size % (2**self.downsamplings):
            raise HistsceneError(f"preset {self.name!r}: size {self.size} is not divisible by 2^downsamplings")


def _presets(model: str, full_blocks: int, lr: float, cpu_steps: int = 1000) -> dict[str, PixelConfig]:
    return {
        "tiny": PixelConfig(name="tiny", model=model, size=32, width=8, res_blocks=1, disc_width=8, disc_layers=2,
                            style_dim=4, nce_patches=16, steps=4, batch_size=2, min_images=2, lr=lr, cpu_threads=1),
        # width 32: 2.7 CPU s per generator update on one thread (hours per run); two threads on the shared CPU
        # were 15x slower than one (benchmark/bench_pixel.py): width 16, one thread, 1000 steps (MUNIT 800)
        "cpu": PixelConfig(name="cpu", model=model, size=128, width=16, res_blocks=3, disc_width=16, disc_layers=3,
                           steps=cpu_steps, batch_size=1, lr=lr, cpu_threads=1),
        "full": PixelConfig(name="full", model=model, size=256, width=64, res_blocks=full_blocks, disc_width=64,
                            disc_layers=3, nce_patches=256, steps=200_000, batch_size=1, min_images=16, lr=lr,
                            device="auto"),
    }  # fmt: skip


PRESETS: dict[str, dict[str, PixelConfig]] = {
    "cyclegan": _presets("cyclegan", 9, 2e-4),
    "cut": _presets("cut", 9, 2e-4),
    "unit": _presets("unit", 4, 1e-4),
    # MUNIT's content and style encoders cost 0.91 CPU s per step: 1000 steps were 15.1 CPU minutes (16.7 wall
    # minutes on the demo), over the 15-minute target; 800 steps are ~12
    "munit": _presets("munit", 4, 1e-4, cpu_steps=800),
}


def get_preset(model: str, name: str) -> PixelConfig:
    """A copy of preset ``name`` (``tiny``, ``cpu``, ``full``) of translation model ``model``."""
    if model not in PRESETS:
        raise HistsceneError(f"unknown translation model {model!r}; known: {', '.join(PRESETS)}")
    if name not in PRESETS[model]:
        raise HistsceneError(f"unknown {model} preset {name!r}; known: {', '.join(PRESETS[model])}")
    return dataclasses.replace(PRESETS[model][name])
