"""MUNIT (Huang et al. 2018): each image is a domain-shared content code and a domain-specific style code.

Per domain: a content encoder (convolution, downsamplings, residual blocks, instance norm), a style encoder
(strided convolutions without norm, global average pooling, a 1 x 1 convolution to ``style_dim``) and a
decoder (AdaIN residual blocks whose scale / shift come from an MLP of the style, upsampling with layer norm,
tanh). Losses: within-domain image reconstruction L1 (``lambda_recon``), and for the cross-domain translations
with styles **sampled** from N(0, I) (as MUNIT's training) the content and style reconstruction L1
(``lambda_latent``) and a least-squares PatchGAN loss per domain (MUNIT uses a multi-scale discriminator; here
one PatchGAN scale, the same as the other pixel models).

Style at inference: **taken from the target images, not sampled** — after training, the mean style code of the
scene's selected contemporary targets (``target_style``, stored in the checkpoint), so a query's translation is
deterministic and in the targets' look.
"""

from __future__ import annotations

import torch
from torch import nn

from histscene.adapt.pixel.config import PixelConfig
from histscene.adapt.pixel.nets import (
    AdaIN,
    AdaINResBlock,
    PatchGAN,
    ResBlock,
    conv_block,
    decoder_layers,
    encoder_layers,
    lsgan_d_both,
    lsgan_g,
)


class _StyleEncoder(nn.Module):
    def __init__(self, cfg: PixelConfig):
        super().__init__()
        layers, ch = [conv_block(3, cfg.width, 7, norm="none")], cfg.width
        for i in range(cfg.downsamplings + 2):
            nxt = ch * 2 if i < 2 else ch
            layers.append(conv_block(ch, nxt, 3, stride=2, norm="none"))
            ch = nxt
        self.net = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Conv2d(ch, cfg.style_dim, 1))

    def forward(self, x):
        return self.net(x).flatten(1)


class _Decoder(nn.Module):
    def __init__(self, cfg: PixelConfig):
        super().__init__()
        ch = cfg.width * 2**cfg.downsamplings
        self.blocks = nn.ModuleList(AdaINResBlock(ch) for _ in range(cfg.res_blocks))
        self.adains = [m for m in self.blocks.modules() if isinstance(m, AdaIN)]
        self.mlp = nn.Sequential(nn.Linear(cfg.style_dim, 256), nn.ReLU(inplace=True), nn.Linear(256, 256),
                                 nn.ReLU(inplace=True), nn.Linear(256, 2 * ch * len(self.adains)))  # fmt: skip
        self.up = nn.Sequential(*decoder_layers(ch, cfg.downsamplings, norm="ln", mode="upsample"))
        self.ch = ch

    def forward(self, content, style):
        params = self.mlp(style).split(self.ch, dim=1)
        for i, a in enumerate(self.adains):
            a.gamma, a.beta = params[2 * i], params[2 * i + 1]
        x = content
        for b in self.blocks:
            x = b(x)
        return self.up(x)


class _Content(nn.Module):
    def __init__(self, cfg: PixelConfig):
        super().__init__()
        layers, ch = encoder_layers(cfg.width, cfg.downsamplings)
        self.net = nn.Sequential(*layers, *[ResBlock(ch) for _ in range(cfg.res_blocks)])

    def forward(self, x):
        return self.net(x)


class MUNIT(nn.Module):
    def __init__(self, cfg: PixelConfig):
        super().__init__()
        self.cfg = cfg
        self.c_h, self.c_m = _Content(cfg), _Content(cfg)
        self.s_h, self.s_m = _StyleEncoder(cfg), _StyleEncoder(cfg)
        self.dec_h, self.dec_m = _Decoder(cfg), _Decoder(cfg)
        self.d_h, self.d_m = PatchGAN(cfg.disc_width, cfg.disc_layers), PatchGAN(cfg.disc_width, cfg.disc_layers)
        self.register_buffer("target_style", torch.zeros(cfg.style_dim))
        self._fakes: tuple[torch.Tensor, torch.Tensor] | None = None

    def generator_modules(self) -> list[nn.Module]:
        return [self.c_h, self.c_m, self.s_h, self.s_m, self.dec_h, self.dec_m]

    def discriminator_modules(self) -> list[nn.Module]:
        return [self.d_h, self.d_m]

    def g_loss(self, h: torch.Tensor, m: torch.Tensor, noise: torch.Generator) -> tuple[torch.Tensor, dict]:
        c = self.cfg
        ch_, cm_ = self.c_h(h), self.c_m(m)
        sh_, sm_ = self.s_h(h), self.s_m(m)
        rec = (self.dec_h(ch_, sh_) - h).abs().mean() + (self.dec_m(cm_, sm_) - m).abs().mean()
        rand_m = torch.randn(len(h), c.style_dim, generator=noise).to(h.device)
        rand_h = torch.randn(len(m), c.style_dim, generator=noise).to(m.device)
        fake_m, fake_h = self.dec_m(ch_, rand_m), self.dec_h(cm_, rand_h)
        self._fakes = (fake_m.detach(), fake_h.detach())
        content = (self.c_m(fake_m) - ch_).abs().mean() + (self.c_h(fake_h) - cm_).abs().mean()
        style = (self.s_m(fake_m) - rand_m).abs().mean() + (self.s_h(fake_h) - rand_h).abs().mean()
        gan = lsgan_g(self.d_m, fake_m) + lsgan_g(self.d_h, fake_h)
        loss = gan + c.lambda_recon * rec + c.lambda_latent * (content + style)
        return loss, {"gan": gan, "recon": rec, "content": content, "style": style}

    def d_loss(self, h: torch.Tensor, m: torch.Tensor) -> tuple[torch.Tensor, dict]:
        return lsgan_d_both(self.d_m, self.d_h, h, m, self._fakes)

    @torch.no_grad()
    def translate(self, h: torch.Tensor, style: torch.Tensor | None = None) -> torch.Tensor:
        """h -> m with ``style`` (B, style_dim) or, by default, the targets' mean style (``target_style``)."""
        s = self.target_style.expand(len(h), -1) if style is None else style
        return self.dec_m(self.c_h(h), s)

    @torch.no_grad()
    def finish(self, targets: torch.Tensor) -> None:
        """Store the mean style code of the target images (the inference style)."""
        self.target_style.copy_(torch.cat([self.s_m(t[None]) for t in targets]).mean(0))
