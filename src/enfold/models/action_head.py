"""Action head D: a conditional flow-matching transformer over a chunk of actions, reading sg(z) and the state.

Sequence [z tokens, state token | gamma(t) token, action tokens] with 1D RoPE. With `z_merge` k > 1 each k x k
block of z's patch tokens is concatenated before the input projection: the same numbers in k^2 fewer tokens.
With `z_position` "sincos" each z token's row and column on the canvas are added as a fixed sine-cosine code: RoPE
rotates queries and keys only, so the values the action tokens read carry no position of their own.
With `keypoints` K > 0 a spatial-softmax readout of z (`KeypointReadout`) adds one prefix token: where K learned
features are on the canvas, as coordinates.
The prefix (z, state) attends only to itself, so its keys/values do not depend on t and are computed once per chunk
(`context`), then reused by every Euler step; training uses the same two calls, so the cached path is the only path
the model trains and acts with.
`sample_uncached` recomputes the whole sequence at every step (same numbers, no reuse): the reference the cache is
tested against and the latency baseline it is measured against.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import ActionHeadConfig
from .flow import FlowSchedule, euler_sample
from .layers import HeadBlock, TimeEmbedding, apply_rope, rope_angles

Context = list[tuple[torch.Tensor, torch.Tensor]]


class ActionHead(nn.Module):
    def __init__(
        self,
        config: ActionHeadConfig,
        z_dim: int,
        horizon: int,
        z_grid: tuple[int, int] | None = None,
        state_history: int = 1,
    ) -> None:
        """`z_grid`: (rows, columns) of z's patch tokens, needed when `config.z_merge` > 1; `state_history`: how many
        proprioceptive states (oldest first, concatenated) the state token reads."""
        super().__init__()
        k = config.z_merge
        if k != 1 and (z_grid is None or k < 1 or z_grid[0] % k or z_grid[1] % k):
            raise ValueError(f"action_head.z_merge {k} does not tile z's patch grid {z_grid}")
        if config.z_position != "none" and z_grid is None:
            raise ValueError(f"action_head.z_position {config.z_position!r} needs z's patch grid (z_grid)")
        if config.keypoints and z_grid is None:
            raise ValueError(f"action_head.keypoints {config.keypoints} needs z's patch grid (z_grid)")
        self.config = config
        self.horizon = horizon
        self.z_grid = z_grid
        self.schedule = FlowSchedule(config.num_train_timesteps, config.flow_shift)
        self.z_proj = nn.Linear(z_dim * k * k, config.hidden_size)
        position = (
            grid_sincos((z_grid[0] // k, z_grid[1] // k), config.hidden_size) if config.z_position == "sincos" else None
        )
        self.register_buffer("z_position", position, persistent=False)
        self.keypoints = (
            KeypointReadout(z_dim, config.keypoints, z_grid, config.hidden_size) if config.keypoints else None
        )
        state_width = config.state_dim * state_history
        self.state_proj = nn.Linear(state_width, config.hidden_size) if config.reads_state else None
        self.time_embed = TimeEmbedding(config.time_embed_dim, config.hidden_size)
        self.action_in = nn.Linear(config.action_dim, config.hidden_size)
        self.blocks = nn.ModuleList(
            HeadBlock(config.hidden_size, config.num_heads, config.mlp_ratio) for _ in range(config.num_layers)
        )
        self.norm_out = nn.LayerNorm(config.hidden_size)
        self.action_out = nn.Linear(config.hidden_size, config.action_dim)

    def _rope(self, start: int, length: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        positions = torch.arange(start, start + length, device=device, dtype=torch.float32).unsqueeze(-1)
        return rope_angles(positions, self.config.hidden_size // self.config.num_heads)

    def _prefix(self, z: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """[z tokens (merged k x k), keypoint token if any, state token unless not `reads_state`] at the head's width.
        z: (B, N, z_dim); state: (B, S) with S = state_dim x state_history."""
        keypoint_token = [self.keypoints(z)] if self.keypoints is not None else []
        k = self.config.z_merge
        if k > 1:
            b, _, d = z.shape
            h, w = self.z_grid
            z = z.reshape(b, h // k, k, w // k, k, d).permute(0, 1, 3, 2, 4, 5).reshape(b, h * w // (k * k), k * k * d)
        tokens = self.z_proj(z)
        if self.z_position is not None:
            tokens = tokens + self.z_position.to(tokens.dtype)
        state_token = [self.state_proj(state.to(z.dtype)).unsqueeze(1)] if self.state_proj is not None else []
        return torch.cat([tokens, *keypoint_token, *state_token], dim=1)

    def context(self, z: torch.Tensor, state: torch.Tensor) -> Context:
        """Keys/values of the prefix (`_prefix`) in every block. z: (B, N, z_dim); state: (B, S)."""
        x = self._prefix(z, state)
        cos, sin = self._rope(0, x.shape[1], x.device)
        context = []
        for block in self.blocks:
            x, kv = block(x, cos, sin)
            context.append(kv)
        return context

    def velocity(self, noisy_actions: torch.Tensor, sigmas: torch.Tensor, context: Context) -> torch.Tensor:
        """noisy_actions: (B, H, A); sigmas: (B,) -> predicted velocity (B, H, A)."""
        x = self.action_in(noisy_actions.to(self.action_in.weight.dtype))
        x = torch.cat([self.time_embed(sigmas).unsqueeze(1).to(x.dtype), x], dim=1)
        cos, sin = self._rope(context[0][0].shape[2], x.shape[1], x.device)
        for block, kv in zip(self.blocks, context, strict=True):
            x, _ = block(x, cos, sin, context=kv)
        return self.action_out(self.norm_out(x[:, 1:]))

    @torch.no_grad()
    def sample(
        self,
        z: torch.Tensor,
        state: torch.Tensor,
        num_steps: int | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """An action chunk (B, H, A) by Euler integration from N(0, I); the context is computed once."""
        context = self.context(z, state)
        noise, sigmas = self._start(z, num_steps, noise, generator)
        return euler_sample(lambda x, s: self.velocity(x, s, context).float(), noise, sigmas)

    def initial_noise(
        self, batch_size: int, generator: torch.Generator | None = None, scale: float | None = None
    ) -> torch.Tensor:
        """Where sampling starts: N(0, I) drawn on the CPU (a seed gives the same chunk on any device), times
        `scale` (None: the config's `noise_scale`)."""
        shape = (batch_size, self.horizon, self.config.action_dim)
        return torch.randn(shape, generator=generator) * (self.config.noise_scale if scale is None else scale)

    def _start(
        self, z: torch.Tensor, num_steps: int | None, noise: torch.Tensor | None, generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The initial noise (drawn on the CPU, so a seed gives the same chunk on any device) and the Euler sigmas."""
        if noise is None:
            noise = self.initial_noise(z.shape[0], generator)
        sigmas = self.schedule.inference_sigmas(num_steps or self.config.sampling_steps, z.device)
        return noise.to(z.device, torch.float32), sigmas  # integrate in float32

    def velocity_uncached(
        self, noisy_actions: torch.Tensor, sigmas: torch.Tensor, z: torch.Tensor, state: torch.Tensor
    ) -> torch.Tensor:
        """`velocity(noisy_actions, sigmas, context(z, state))` in one pass over [z tokens, state, gamma(t), actions],
        the prefix masked from the suffix: the same function, with nothing reused between Euler steps."""
        prefix = self._prefix(z, state)
        actions = self.action_in(noisy_actions.to(self.action_in.weight.dtype))
        x = torch.cat([prefix, self.time_embed(sigmas).unsqueeze(1).to(actions.dtype), actions], dim=1)
        n_prefix, n = prefix.shape[1], x.shape[1]
        allowed = torch.ones(n, n, dtype=torch.bool, device=x.device)
        allowed[:n_prefix, n_prefix:] = False  # the prefix never sees t or the actions, as in `context`
        cos, sin = self._rope(0, n, x.device)
        for block in self.blocks:
            x = _masked_block(block, x, cos, sin, allowed)
        return self.action_out(self.norm_out(x[:, n_prefix + 1 :]))

    @torch.no_grad()
    def sample_uncached(
        self,
        z: torch.Tensor,
        state: torch.Tensor,
        num_steps: int | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """`sample` without the prefix cache: every Euler step runs the whole sequence (reference and baseline)."""
        noise, sigmas = self._start(z, num_steps, noise, generator)
        return euler_sample(lambda x, s: self.velocity_uncached(x, s, z, state).float(), noise, sigmas)


class KeypointReadout(nn.Module):
    """Spatial softmax over z's patch grid: K score maps (a linear map of each token), each softmax-normalised over
    the grid, give K expected (row, column) positions in [-1, 1]; their 2K numbers are projected to one token."""

    def __init__(self, z_dim: int, num_keypoints: int, grid: tuple[int, int], hidden_size: int) -> None:
        super().__init__()
        self.score = nn.Linear(z_dim, num_keypoints)
        self.proj = nn.Linear(2 * num_keypoints, hidden_size)
        rows, cols = torch.meshgrid(torch.linspace(-1, 1, grid[0]), torch.linspace(-1, 1, grid[1]), indexing="ij")
        self.register_buffer("grid", torch.stack([rows.reshape(-1), cols.reshape(-1)], dim=-1), persistent=False)

    def positions(self, z: torch.Tensor) -> torch.Tensor:
        """z: (B, N, z_dim) in raster order -> (B, K, 2) expected (row, column) of each keypoint."""
        if z.shape[1] != self.grid.shape[0]:
            raise ValueError(f"keypoint readout: z has {z.shape[1]} tokens, the patch grid {self.grid.shape[0]}")
        weights = self.score(z).float().softmax(dim=1)  # (B, N, K): softmax over positions, in float32
        return torch.einsum("bnk,nc->bkc", weights, self.grid)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """(B, N, z_dim) -> (B, 1, hidden_size)."""
        return self.proj(self.positions(z).flatten(1).to(self.proj.weight.dtype)).unsqueeze(1)


def grid_sincos(grid: tuple[int, int], dim: int) -> torch.Tensor:
    """(rows x columns, dim): half of each token's code the sines and cosines of its row, half those of its column
    (frequencies 1 / 10000^(i / (dim / 4)), as a 2D ViT's fixed position embedding), tokens in raster order."""
    if dim % 4:
        raise ValueError(f"a 2D sine-cosine position code needs a width divisible by 4, got {dim}")
    rows, cols = torch.meshgrid(torch.arange(grid[0]), torch.arange(grid[1]), indexing="ij")
    inv_freq = 1.0 / 10000 ** (torch.arange(dim // 4, dtype=torch.float32) / (dim // 4))
    codes = []
    for axis in (rows, cols):
        angles = axis.reshape(-1, 1).float() * inv_freq
        codes += [angles.sin(), angles.cos()]
    return torch.cat(codes, dim=-1)


def _masked_block(
    block: HeadBlock, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, allowed: torch.Tensor
) -> torch.Tensor:
    """`HeadBlock.forward` over a whole sequence with a boolean attention mask (HeadBlock itself takes none)."""
    b, n, d = x.shape
    q, k, v = block.qkv(block.norm1(x)).view(b, n, 3, block.num_heads, d // block.num_heads).permute(2, 0, 3, 1, 4)
    q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
    attended = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed)
    x = x + block.proj(attended.transpose(1, 2).reshape(b, n, d))
    return x + block.mlp(block.norm2(x))
