"""CycleGAN (Zhu et al. 2017) on images: two ResNet generators G_h->m and G_m->h, two PatchGAN discriminators,
least-squares GAN losses, cycle L1 (``lambda_cycle``) and identity L1 (``lambda_identity``)."""

from __future__ import annotations

import torch
from torch import nn

from histscene.adapt.pixel.config import PixelConfig
from histscene.adapt.pixel.nets import PatchGAN, ResnetGenerator, lsgan_d_both, lsgan_g


class CycleGAN(nn.Module):
    def __init__(self, cfg: PixelConfig):
        super().__init__()
        self.cfg = cfg
        self.g_hm = ResnetGenerator(cfg.width, cfg.downsamplings, cfg.res_blocks)
        self.g_mh = ResnetGenerator(cfg.width, cfg.downsamplings, cfg.res_blocks)
        self.d_m = PatchGAN(cfg.disc_width, cfg.disc_layers)
        self.d_h = PatchGAN(cfg.disc_width, cfg.disc_layers)
        self._fakes: tuple[torch.Tensor, torch.Tensor] | None = None

    def generator_modules(self) -> list[nn.Module]:
        return [self.g_hm, self.g_mh]

    def discriminator_modules(self) -> list[nn.Module]:
        return [self.d_m, self.d_h]

    def g_loss(self, h: torch.Tensor, m: torch.Tensor, noise: torch.Generator) -> tuple[torch.Tensor, dict]:
        c = self.cfg
        fake_m, fake_h = self.g_hm(h), self.g_mh(m)
        self._fakes = (fake_m.detach(), fake_h.detach())
        gan = lsgan_g(self.d_m, fake_m) + lsgan_g(self.d_h, fake_h)
        cycle = (self.g_mh(fake_m) - h).abs().mean() + (self.g_hm(fake_h) - m).abs().mean()
        ident = (self.g_hm(m) - m).abs().mean() + (self.g_mh(h) - h).abs().mean()
        loss = gan + c.lambda_cycle * cycle + c.lambda_identity * ident
        return loss, {"gan": gan, "cycle": cycle, "identity": ident}

    def d_loss(self, h: torch.Tensor, m: torch.Tensor) -> tuple[torch.Tensor, dict]:
        return lsgan_d_both(self.d_m, self.d_h, h, m, self._fakes)

    @torch.no_grad()
    def translate(self, h: torch.Tensor) -> torch.Tensor:
        return self.g_hm(h)

    def finish(self, targets: torch.Tensor) -> None:
        """Nothing to compute after training."""
