"""CUT (Park et al. 2020): one direction h -> m, a ResNet generator whose encoder layers feed PatchNCE, one
PatchGAN discriminator, least-squares GAN loss.

PatchNCE: at ``nce_layers`` of the generator's encoder (layer 0 the input convolution, 1..downsamplings the
strided convolutions, then the residual blocks), ``nce_patches`` locations per image are drawn (seeded); the
features of G(x) there (queries) and of x (keys, the same locations) go through a per-layer two-layer MLP and
L2 normalisation; each query's positive is the key at its own location and the other drawn locations of the same
image are its negatives (cross-entropy over cosine / ``nce_temperature``). As in CUT (not FastCUT), the same
loss on y -> G(y) keeps G from altering contemporary images (identity). The MLP heads train with the generator.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from histscene.adapt.pixel.config import PixelConfig
from histscene.adapt.pixel.nets import PatchGAN, ResnetGenerator, lsgan_d, lsgan_g


def layer_channels(cfg: PixelConfig) -> list[int]:
    """Channels of each encoder layer of the ResNet generator."""
    downs = [cfg.width * 2**i for i in range(cfg.downsamplings + 1)]
    return downs + [downs[-1]] * cfg.res_blocks


class CUT(nn.Module):
    def __init__(self, cfg: PixelConfig):
        super().__init__()
        self.cfg = cfg
        chans = layer_channels(cfg)
        bad = [i for i in cfg.nce_layers if i >= len(chans)]
        if bad:
            from histscene.errors import HistsceneError

            raise HistsceneError(f"CUT preset {cfg.name!r}: nce_layers {bad} beyond the {len(chans)} encoder layers")
        self.g = ResnetGenerator(cfg.width, cfg.downsamplings, cfg.res_blocks)
        self.heads = nn.ModuleList(
            nn.Sequential(nn.Linear(chans[i], 256), nn.ReLU(inplace=True), nn.Linear(256, 256)) for i in cfg.nce_layers
        )
        self.d_m = PatchGAN(cfg.disc_width, cfg.disc_layers)
        self._fake: torch.Tensor | None = None

    def generator_modules(self) -> list[nn.Module]:
        return [self.g, self.heads]

    def discriminator_modules(self) -> list[nn.Module]:
        return [self.d_m]

    def patch_nce(self, src: torch.Tensor, out: torch.Tensor, noise: torch.Generator) -> torch.Tensor:
        layers = tuple(self.cfg.nce_layers)
        fk = self.g(src, feature_layers=layers)
        fq = self.g(out, feature_layers=layers)
        total = 0.0
        for head, q, k in zip(self.heads, fq, fk, strict=True):
            b, c, hh, ww = q.shape
            n = min(self.cfg.nce_patches, hh * ww)
            ids = torch.randperm(hh * ww, generator=noise)[:n].to(q.device)
            qs = F.normalize(head(q.flatten(2)[:, :, ids].transpose(1, 2)), dim=-1)  # (B, n, 256)
            ks = F.normalize(head(k.flatten(2)[:, :, ids].transpose(1, 2)), dim=-1).detach()
            logits = qs @ ks.transpose(1, 2) / self.cfg.nce_temperature  # (B, n, n): positives on the diagonal
            labels = torch.arange(n, device=q.device).expand(b, n)
            total = total + F.cross_entropy(logits.reshape(b * n, n), labels.reshape(-1))
        return total / len(layers)

    def g_loss(self, h: torch.Tensor, m: torch.Tensor, noise: torch.Generator) -> tuple[torch.Tensor, dict]:
        fake = self.g(h)
        self._fake = fake.detach()
        gan = lsgan_g(self.d_m, fake)
        nce = self.patch_nce(h, fake, noise)
        nce_id = self.patch_nce(m, self.g(m), noise)
        loss = gan + self.cfg.lambda_nce * 0.5 * (nce + nce_id)
        return loss, {"gan": gan, "nce": nce, "nce_identity": nce_id}

    def d_loss(self, h: torch.Tensor, m: torch.Tensor) -> tuple[torch.Tensor, dict]:
        d = lsgan_d(self.d_m, m, self._fake)
        return d, {"d_m": d}

    @torch.no_grad()
    def translate(self, h: torch.Tensor) -> torch.Tensor:
        return self.g(h)

    def finish(self, targets: torch.Tensor) -> None:
        """Nothing to compute after training."""
