"""The ray encoder: positional encodings of a candidate ray's origin, direction and colour, then an MLP.

IFFNeRF (METHOD.md): ``[x, sin 2^k x, cos 2^k x]`` for k < L, origin (L = 8), direction (8), colour (6):
3 + 6 L each, 141-d in all; MLP ``141 -> hidden -> hidden``, the input concatenated again (skip),
``-> hidden -> d``.
"""

from __future__ import annotations

import torch
from torch import nn


def positional_encoding(x: torch.Tensor, freqs: int) -> torch.Tensor:
    """``[x, sin(2^k x), cos(2^k x)]_{k < freqs}``: (..., D) -> (..., D (1 + 2 freqs))."""
    if freqs == 0:
        return x
    scales = 2.0 ** torch.arange(freqs, dtype=x.dtype, device=x.device)  # (F,)
    xs = (x[..., None, :] * scales[:, None]).flatten(-2)  # (..., F D)
    return torch.cat([x, torch.sin(xs), torch.cos(xs)], dim=-1)


def encoding_width(dim: int, freqs: int) -> int:
    """Width of ``positional_encoding`` of a ``dim``-vector."""
    return dim * (1 + 2 * freqs)


class RayEncoder(nn.Module):
    """Rays ``(origin, u, colour)`` -> features (N, d).

    Origins are normalised to the box ``[centre - half, centre + half] -> [-1, 1]`` (the candidate-ray
    points' box, stored as buffers) so that the encoding's frequencies are in scene-relative units.
    """

    def __init__(self, *, origin_freqs: int, direction_freqs: int, colour_freqs: int, hidden: int, width: int,
                 centre: torch.Tensor, half: torch.Tensor):  # fmt: skip
        super().__init__()
        self.freqs = (origin_freqs, direction_freqs, colour_freqs)
        d_in = sum(encoding_width(3, f) for f in self.freqs)
        self.register_buffer("box_centre", torch.as_tensor(centre, dtype=torch.float32).reshape(3))
        self.register_buffer("box_half", torch.as_tensor(half, dtype=torch.float32).reshape(3))
        self.first = nn.Sequential(nn.Linear(d_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.second = nn.Sequential(nn.Linear(hidden + d_in, hidden), nn.ReLU(), nn.Linear(hidden, width))

    @property
    def input_width(self) -> int:
        return sum(encoding_width(3, f) for f in self.freqs)

    def forward(self, origins: torch.Tensor, directions: torch.Tensor, colours: torch.Tensor) -> torch.Tensor:
        """origins (N, 3) ENU m, unit directions u (N, 3), colours (N, 3) in [0, 1] -> features (N, d)."""
        o = (origins - self.box_centre) / self.box_half
        fo, fd, fc = self.freqs
        x = torch.cat(
            [positional_encoding(o, fo), positional_encoding(directions, fd), positional_encoding(colours, fc)], -1
        )
        return self.second(torch.cat([self.first(x), x], dim=-1))
