"""Ray-query cross-attention (paper Sec. 3.1, Eq. 3-4): image tokens query the candidate rays.

One head. Queries ``Q = W_q F_q + P`` from the K image tokens (any backbone's width C; standardised per channel with
the training tokens' statistics unless ``standardise_tokens`` is off) plus a 2-D token position code ``P`` (with
``query_context = "layout"`` every query also gets ``MLP(pool_g(F))``, the tokens' layout average-pooled to a
g x g grid: local descriptors carry no view of the whole image); keys ``K_r = W_k psi_r(R)`` from the N ray
features; ``A = softmax_N(Q K_r^T / sqrt d)`` (each patch distributes one unit of attention over the rays) and the
ray score ``s_j = sum_k A_kj`` (so ``sum_j s_j = K``).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from histscene.errors import HistsceneError
from histscene.localise.config import LocaliserConfig
from histscene.localise.encoder import RayEncoder, encoding_width, positional_encoding


def token_grid_positions(h: int, w: int, device=None) -> torch.Tensor:
    """Token centres of an (h, w) grid in [-1, 1] (x = column, y = row): (h w, 2), row-major like the tokens."""
    ys = (torch.arange(h, dtype=torch.float32, device=device) + 0.5) / h * 2 - 1
    xs = (torch.arange(w, dtype=torch.float32, device=device) + 0.5) / w * 2 - 1
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([xx.reshape(-1), yy.reshape(-1)], dim=-1)


class Localiser(nn.Module):
    """Ray encoder + one-head cross-attention. ``token_dim`` is C of the backbone's tokens (B, H, W, C)."""

    def __init__(self, cfg: LocaliserConfig, *, token_dim: int, centre: torch.Tensor, half: torch.Tensor):
        super().__init__()
        self.token_dim = int(token_dim)
        self.width = cfg.width
        self.pos_freqs = cfg.token_pos_freqs
        self.rays = RayEncoder(origin_freqs=cfg.origin_freqs, direction_freqs=cfg.direction_freqs,
                               colour_freqs=cfg.colour_freqs, hidden=cfg.hidden, width=cfg.width, centre=centre,
                               half=half)  # fmt: skip
        self.standardise = cfg.standardise_tokens
        # per-channel statistics of the training tokens (set by training; identity until then)
        self.register_buffer("token_mean", torch.zeros(self.token_dim))
        self.register_buffer("token_std", torch.ones(self.token_dim))
        self.query = nn.Linear(self.token_dim, cfg.width)
        self.position = nn.Linear(encoding_width(2, cfg.token_pos_freqs), cfg.width)
        self.key = nn.Linear(cfg.width, cfg.width)
        self.context = None
        if cfg.query_context == "layout":  # pooled token layout -> one vector added to every query
            g = cfg.context_grid
            self.context = nn.Sequential(nn.AdaptiveAvgPool2d(g), nn.Flatten(), nn.Linear(self.token_dim * g * g,
                                         cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, cfg.width))  # fmt: skip

    def ray_keys(self, origins: torch.Tensor, directions: torch.Tensor, colours: torch.Tensor) -> torch.Tensor:
        """Keys (N, d) of N rays (origins ENU m, unit u, colours in [0, 1]; each (N, 3))."""
        return self.key(self.rays(origins, directions, colours))

    def queries(self, tokens: torch.Tensor) -> torch.Tensor:
        """Token grids (B, H, W, C) -> queries (B, H W, d)."""
        if tokens.ndim != 4 or tokens.shape[-1] != self.token_dim:
            raise HistsceneError(
                f"tokens of shape {tuple(tokens.shape)}: expected (B, H, W, {self.token_dim}) (the backbone the "
                "localiser was trained with)"
            )
        b, h, w, c = tokens.shape
        if self.standardise:
            tokens = (tokens - self.token_mean) / self.token_std
        pos = positional_encoding(token_grid_positions(h, w, tokens.device), self.pos_freqs)
        q = self.query(tokens.reshape(b, h * w, c)) + self.position(pos)[None]
        if self.context is not None:
            q = q + self.context(tokens.permute(0, 3, 1, 2))[:, None]
        return q

    def attention(self, tokens: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
        """A (B, K, N): softmax over the rays of ``q k^T / sqrt d`` (tokens (B, H, W, C), keys (N, d))."""
        q = self.queries(tokens)
        return torch.softmax(q @ keys.T / math.sqrt(self.width), dim=-1)

    def scores(self, tokens: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
        """Ray scores (B, N): ``s_j = sum_k A_kj``; each row sums to K = H W."""
        return self.attention(tokens, keys).sum(dim=1)
