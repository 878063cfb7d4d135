"""Building blocks of the two heads: rotary position embeddings over 1 or 3 axes and a pre-norm transformer block
that can attend to cached context keys/values (so the action head's context is computed once per chunk)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from diffusers.models.embeddings import TimestepEmbedding, get_timestep_embedding
from torch import nn


def rope_angles(positions: torch.Tensor, head_dim: int, theta: float = 10000.0) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin of multi-axis RoPE. positions: (L, n_axes), float; each axis gets an even share of head_dim."""
    n_axes = positions.shape[-1]
    per_axis = [(head_dim // n_axes) // 2 * 2] * n_axes
    per_axis[0] += head_dim - sum(per_axis)  # remainder to the first axis (time for 3D) keeps shares even
    angles = []
    for axis, dim in enumerate(per_axis):
        inv_freq = 1.0 / theta ** (torch.arange(0, dim, 2, device=positions.device, dtype=torch.float32) / dim)
        angles.append(positions[:, axis : axis + 1].float() * inv_freq)
    angles = torch.cat(angles, dim=-1)  # (L, head_dim / 2)
    angles = torch.cat([angles, angles], dim=-1)
    return angles.cos(), angles.sin()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x: (B, heads, L, head_dim)."""
    half = x.shape[-1] // 2
    rotated = torch.cat([-x[..., half:], x[..., :half]], dim=-1)
    return (x.float() * cos + rotated.float() * sin).to(x.dtype)


class TimeEmbedding(nn.Module):
    """gamma(t): sinusoidal features of the flow timestep (sigma * 1000) followed by an MLP."""

    def __init__(self, embed_dim: int, hidden_size: int) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.mlp = TimestepEmbedding(embed_dim, hidden_size)

    def forward(self, sigmas: torch.Tensor) -> torch.Tensor:
        features = get_timestep_embedding(sigmas * 1000.0, self.embed_dim, flip_sin_to_cos=True, downscale_freq_shift=0)
        return self.mlp(features.to(self.mlp.linear_1.weight.dtype))


class HeadBlock(nn.Module):
    """Pre-norm self-attention block with RoPE. `context` holds keys/values of tokens computed earlier (a prefix);
    the block's own tokens attend to them and to each other, while the prefix never sees these tokens."""

    def __init__(self, hidden_size: int, num_heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(hidden_size)
        self.qkv = nn.Linear(hidden_size, 3 * hidden_size)
        self.proj = nn.Linear(hidden_size, hidden_size)
        self.norm2 = nn.LayerNorm(hidden_size)
        inner = int(hidden_size * mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(hidden_size, inner), nn.GELU(approximate="tanh"), nn.Linear(inner, hidden_size)
        )

    def forward(
        self,
        x: torch.Tensor,
        cos: torch.Tensor,
        sin: torch.Tensor,
        context: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        b, n, d = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(b, n, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        keys, values = (k, v) if context is None else (torch.cat([context[0], k], 2), torch.cat([context[1], v], 2))
        attended = F.scaled_dot_product_attention(q, keys, values)
        x = x + self.proj(attended.transpose(1, 2).reshape(b, n, d))
        x = x + self.mlp(self.norm2(x))
        return x, (k, v)
