"""UNIT (Liu et al. 2017): a shared latent space between the two domains, VAE-GAN with shared weights.

Encoders E_h, E_m (convolution, downsamplings, residual blocks) share their last residual block; generators
G_h, G_m share their first; the latent is ``z = mu + n``, ``n ~ N(0, I)`` (UNIT's unit-variance encoder), with
the KL term ``mean(mu^2) / 2``. Losses: within-domain reconstruction L1 (``lambda_recon``) + KL
(``lambda_kl``), translations judged by a PatchGAN per domain (least squares, as UNIT's released code),
cycle reconstruction L1 (``lambda_cycle``) + the KL of the cycle's latents. Translation h -> m at inference:
``G_m(mu_h)`` (no noise).
"""

from __future__ import annotations

import torch
from torch import nn

from histscene.adapt.pixel.config import PixelConfig
from histscene.adapt.pixel.nets import PatchGAN, ResBlock, decoder_layers, encoder_layers, lsgan_d_both, lsgan_g


class _Encoder(nn.Module):
    def __init__(self, cfg: PixelConfig, shared: nn.Module):
        super().__init__()
        layers, ch = encoder_layers(cfg.width, cfg.downsamplings)
        self.net = nn.Sequential(*layers, *[ResBlock(ch) for _ in range(max(0, cfg.res_blocks - 1))])
        self.shared = shared

    def forward(self, x):
        return self.shared(self.net(x))


class _Generator(nn.Module):
    def __init__(self, cfg: PixelConfig, shared: nn.Module):
        super().__init__()
        ch = cfg.width * 2**cfg.downsamplings
        self.shared = shared
        self.net = nn.Sequential(*[ResBlock(ch) for _ in range(max(0, cfg.res_blocks - 1))],
                                 *decoder_layers(ch, cfg.downsamplings))  # fmt: skip

    def forward(self, z):
        return self.net(self.shared(z))


class UNIT(nn.Module):
    def __init__(self, cfg: PixelConfig):
        super().__init__()
        self.cfg = cfg
        ch = cfg.width * 2**cfg.downsamplings
        self.enc_shared, self.gen_shared = ResBlock(ch), ResBlock(ch)
        self.e_h, self.e_m = _Encoder(cfg, self.enc_shared), _Encoder(cfg, self.enc_shared)
        self.g_h, self.g_m = _Generator(cfg, self.gen_shared), _Generator(cfg, self.gen_shared)
        self.d_h, self.d_m = PatchGAN(cfg.disc_width, cfg.disc_layers), PatchGAN(cfg.disc_width, cfg.disc_layers)
        self._fakes: tuple[torch.Tensor, torch.Tensor] | None = None

    def generator_modules(self) -> list[nn.Module]:
        return [self.e_h, self.e_m, self.g_h, self.g_m]  # the shared blocks are inside them (counted once)

    def discriminator_modules(self) -> list[nn.Module]:
        return [self.d_h, self.d_m]

    @staticmethod
    def _sample(mu: torch.Tensor, noise: torch.Generator) -> torch.Tensor:
        return mu + torch.randn(mu.shape, generator=noise).to(mu.device)

    def g_loss(self, h: torch.Tensor, m: torch.Tensor, noise: torch.Generator) -> tuple[torch.Tensor, dict]:
        c = self.cfg
        mu_h, mu_m = self.e_h(h), self.e_m(m)
        z_h, z_m = self._sample(mu_h, noise), self._sample(mu_m, noise)
        rec = (self.g_h(z_h) - h).abs().mean() + (self.g_m(z_m) - m).abs().mean()
        kl = 0.5 * ((mu_h**2).mean() + (mu_m**2).mean())
        fake_m, fake_h = self.g_m(z_h), self.g_h(z_m)
        self._fakes = (fake_m.detach(), fake_h.detach())
        gan = lsgan_g(self.d_m, fake_m) + lsgan_g(self.d_h, fake_h)
        mu_hm, mu_mh = self.e_m(fake_m), self.e_h(fake_h)
        cyc_h = (self.g_h(self._sample(mu_hm, noise)) - h).abs().mean()
        cyc = cyc_h + (self.g_m(self._sample(mu_mh, noise)) - m).abs().mean()
        kl_cyc = 0.5 * ((mu_hm**2).mean() + (mu_mh**2).mean())
        loss = gan + c.lambda_recon * rec + c.lambda_kl * (kl + kl_cyc) + c.lambda_cycle * cyc
        return loss, {"gan": gan, "recon": rec, "kl": kl, "cycle": cyc}

    def d_loss(self, h: torch.Tensor, m: torch.Tensor) -> tuple[torch.Tensor, dict]:
        return lsgan_d_both(self.d_m, self.d_h, h, m, self._fakes)

    @torch.no_grad()
    def translate(self, h: torch.Tensor) -> torch.Tensor:
        return self.g_m(self.e_h(h))

    def finish(self, targets: torch.Tensor) -> None:
        """Nothing to compute after training."""
