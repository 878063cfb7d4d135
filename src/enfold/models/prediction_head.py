"""Prediction head F(z, gamma(t)): maps the encoder's multi-level tokens to the generator's multi-level states at
the flow timestep t that corrupted the teacher's input.

One sequence, conditions combined by concatenation: [gamma(t) token, encoder tokens, learned queries of the target
grid]; 3D RoPE places encoder tokens on the current frame (t = 0) and queries on the future latent grid.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import PredictionHeadConfig
from .layers import HeadBlock, TimeEmbedding, rope_angles


def head_positions(encoder_grid: tuple[int, int], target_grid: tuple[int, int, int]) -> torch.Tensor:
    """(1 + He*We + T*H*W, 3) positions (t, y, x); encoder patches are rescaled onto the target's spatial grid."""
    he, we = encoder_grid
    t, h, w = target_grid
    ys = (torch.arange(he) + 0.5) * h / he - 0.5
    xs = (torch.arange(we) + 0.5) * w / we - 0.5
    enc = torch.stack(torch.meshgrid(torch.zeros(1), ys, xs, indexing="ij"), -1).reshape(-1, 3)
    query = torch.stack(
        torch.meshgrid(torch.arange(1, t + 1.0), torch.arange(h * 1.0), torch.arange(w * 1.0), indexing="ij"), -1
    ).reshape(-1, 3)
    return torch.cat([torch.zeros(1, 3), enc, query])


class PredictionHead(nn.Module):
    def __init__(
        self,
        config: PredictionHeadConfig,
        in_dim: int,
        out_dim: int,
        encoder_grid: tuple[int, int],
        target_grid: tuple[int, int, int],
    ) -> None:
        super().__init__()
        self.config = config
        self.target_grid = target_grid
        num_queries = target_grid[0] * target_grid[1] * target_grid[2]
        self.in_proj = nn.Linear(in_dim, config.hidden_size)
        self.time_embed = TimeEmbedding(config.time_embed_dim, config.hidden_size)
        self.queries = nn.Parameter(torch.randn(num_queries, config.hidden_size) * 0.02)
        self.blocks = nn.ModuleList(
            HeadBlock(config.hidden_size, config.num_heads, config.mlp_ratio) for _ in range(config.num_layers)
        )
        self.norm_out = nn.LayerNorm(config.hidden_size)
        self.out_proj = nn.Linear(config.hidden_size, out_dim)
        self.register_buffer("positions", head_positions(encoder_grid, target_grid), persistent=False)

    def forward(self, multi_level: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
        """multi_level: (B, N, in_dim); sigmas: (B,) -> (B, T*H*W, out_dim) predicted target tokens."""
        batch = multi_level.shape[0]
        time = self.time_embed(sigmas).unsqueeze(1)
        queries = self.queries.unsqueeze(0).expand(batch, -1, -1)
        x = torch.cat([time, self.in_proj(multi_level), queries], dim=1)
        cos, sin = rope_angles(self.positions, self.config.hidden_size // self.config.num_heads)
        for block in self.blocks:
            x, _ = block(x, cos, sin)
        return self.out_proj(self.norm_out(x[:, -queries.shape[1] :]))
