"""Building blocks shared by the translation models: the ResNet generator halves (Johnson et al. 2016, as in
CycleGAN), the PatchGAN discriminator (pix2pix), AdaIN residual blocks (MUNIT) and the LSGAN losses."""

from __future__ import annotations

import torch
from torch import nn


def conv_block(cin: int, cout: int, k: int, stride: int = 1, norm: str = "in", act: str = "relu") -> nn.Sequential:
    """Reflection-padded convolution + norm (``in`` instance, ``ln`` layer, ``none``) + activation."""
    layers: list[nn.Module] = [nn.ReflectionPad2d(k // 2), nn.Conv2d(cin, cout, k, stride)]
    if norm == "in":
        layers.append(nn.InstanceNorm2d(cout))
    elif norm == "ln":
        layers.append(nn.GroupNorm(1, cout))  # layer norm over (C, H, W), MUNIT's decoder
    layers.append({"relu": nn.ReLU(inplace=True), "lrelu": nn.LeakyReLU(0.2, inplace=True), "none": nn.Identity()}[act])
    return nn.Sequential(*layers)


class ResBlock(nn.Module):
    """Two 3 x 3 convolutions with instance norm and a skip connection."""

    def __init__(self, ch: int):
        super().__init__()
        self.body = nn.Sequential(conv_block(ch, ch, 3), conv_block(ch, ch, 3, act="none"))

    def forward(self, x):
        return x + self.body(x)


def encoder_layers(width: int, downsamplings: int) -> tuple[list[nn.Module], int]:
    """c7s1-width, then ``downsamplings`` stride-2 3 x 3 convolutions doubling the channels; (layers, channels)."""
    layers: list[nn.Module] = [conv_block(3, width, 7)]
    ch = width
    for _ in range(downsamplings):
        layers.append(conv_block(ch, ch * 2, 3, stride=2))
        ch *= 2
    return layers, ch


def decoder_layers(ch: int, upsamplings: int, norm: str = "in", mode: str = "transpose") -> list[nn.Module]:
    """Per level a x2 upsampling halving the channels, then c7s1-3 and tanh. ``mode`` ``transpose``: a stride-2
    3 x 3 transposed convolution (CycleGAN's ResNet generator); ``upsample``: nearest-neighbour x2 + a 5 x 5
    convolution (MUNIT's decoder)."""
    layers: list[nn.Module] = []
    for _ in range(upsamplings):
        if mode == "transpose":
            layers += [nn.ConvTranspose2d(ch, ch // 2, 3, 2, padding=1, output_padding=1)]
            layers += [nn.InstanceNorm2d(ch // 2) if norm == "in" else nn.GroupNorm(1, ch // 2), nn.ReLU(True)]
        else:
            layers += [nn.Upsample(scale_factor=2, mode="nearest"), conv_block(ch, ch // 2, 5, norm=norm)]
        ch //= 2
    layers += [nn.ReflectionPad2d(3), nn.Conv2d(ch, 3, 7), nn.Tanh()]
    return layers


class ResnetGenerator(nn.Module):
    """CycleGAN / CUT generator: encoder, residual blocks, decoder; ``layers`` exposes the encoder stages."""

    def __init__(self, width: int, downsamplings: int, res_blocks: int):
        super().__init__()
        enc, ch = encoder_layers(width, downsamplings)
        self.layers = nn.ModuleList(enc + [ResBlock(ch) for _ in range(res_blocks)])
        self.decoder = nn.Sequential(*decoder_layers(ch, downsamplings))

    def forward(self, x, feature_layers: tuple[int, ...] | None = None):
        feats = []
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if feature_layers is not None and i in feature_layers:
                feats.append(x)
        return feats if feature_layers is not None else self.decoder(x)


class PatchGAN(nn.Module):
    """pix2pix PatchGAN: ``layers`` stride-2 4 x 4 convs (no norm on the first), a stride-1 4 x 4 conv, then a
    4 x 4 conv to one score per patch."""

    def __init__(self, width: int, layers: int):
        super().__init__()
        mods: list[nn.Module] = [nn.Conv2d(3, width, 4, 2, 1), nn.LeakyReLU(0.2, True)]
        ch = width
        for i in range(1, layers):
            nxt = width * min(2**i, 8)
            mods += [nn.Conv2d(ch, nxt, 4, 2, 1), nn.InstanceNorm2d(nxt), nn.LeakyReLU(0.2, True)]
            ch = nxt
        nxt = width * min(2**layers, 8)
        mods += [nn.Conv2d(ch, nxt, 4, 1, 1), nn.InstanceNorm2d(nxt), nn.LeakyReLU(0.2, True)]
        mods.append(nn.Conv2d(nxt, 1, 4, 1, 1))
        self.net = nn.Sequential(*mods)

    def forward(self, x):
        return self.net(x)


def lsgan_d(disc: nn.Module, real: torch.Tensor, fake: torch.Tensor) -> torch.Tensor:
    """Least-squares discriminator loss (Mao et al. 2017): real -> 1, generated -> 0, halved."""
    return 0.5 * (((disc(real) - 1) ** 2).mean() + (disc(fake.detach()) ** 2).mean())


def lsgan_d_both(
    d_m: nn.Module, d_h: nn.Module, h: torch.Tensor, m: torch.Tensor, fakes: tuple[torch.Tensor, torch.Tensor]
) -> tuple[torch.Tensor, dict]:
    """Both domains' discriminator losses (:func:`lsgan_d`) against the generator step's (fake m, fake h):
    their sum and each one, for the translators with a discriminator per domain (CycleGAN, UNIT, MUNIT)."""
    fake_m, fake_h = fakes
    dm, dh = lsgan_d(d_m, m, fake_m), lsgan_d(d_h, h, fake_h)
    return dm + dh, {"d_m": dm, "d_h": dh}


def lsgan_g(disc: nn.Module, fake: torch.Tensor) -> torch.Tensor:
    """Least-squares generator loss: generated -> 1."""
    return ((disc(fake) - 1) ** 2).mean()


class AdaIN(nn.Module):
    """Adaptive instance norm: instance-normalised features scaled and shifted by externally set (B, C) params."""

    def __init__(self, ch: int):
        super().__init__()
        self.norm = nn.InstanceNorm2d(ch, affine=False)
        self.gamma: torch.Tensor | None = None
        self.beta: torch.Tensor | None = None

    def forward(self, x):
        return self.norm(x) * (1 + self.gamma[:, :, None, None]) + self.beta[:, :, None, None]


class AdaINResBlock(nn.Module):
    """Residual block whose two norms are AdaIN (MUNIT's decoder)."""

    def __init__(self, ch: int):
        super().__init__()
        self.pad1, self.conv1, self.n1 = nn.ReflectionPad2d(1), nn.Conv2d(ch, ch, 3), AdaIN(ch)
        self.pad2, self.conv2, self.n2 = nn.ReflectionPad2d(1), nn.Conv2d(ch, ch, 3), AdaIN(ch)

    def forward(self, x):
        y = torch.relu(self.n1(self.conv1(self.pad1(x))))
        return x + self.n2(self.conv2(self.pad2(y)))
