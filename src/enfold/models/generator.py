"""Video generator G: diffusers' CosmosTransformer3DModel (Cosmos-Predict 2.5) over Wan-VAE latents, conditioned
on the instruction and on the detached representation z (R2G), with the block outputs exposed for G2R.

`forward` is the transformer's own forward written out step by step, so that one teacher-forced pass returns both
the velocity (for L_R2G) and the outputs of the tapped blocks (for the G2R target), and z joins the text context after
the transformer's cross-attention projection.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from diffusers import CosmosTransformer3DModel
from torch import nn

from .config import GeneratorConfig
from .pretrained import load_checked

logger = logging.getLogger(__name__)


@dataclass
class GeneratorOutput:
    velocity: torch.Tensor  # (B, C, T, h, w)
    taps: list[torch.Tensor]  # per tapped block: (B, T * h' * w', hidden)


def cosmos_kwargs(config: GeneratorConfig, latent_channels: int, text_token_dim: int) -> dict:
    return {
        "in_channels": latent_channels + 1,  # + condition mask
        "out_channels": latent_channels,
        "num_attention_heads": config.num_heads,
        "attention_head_dim": config.head_dim,
        "num_layers": config.num_layers,
        "mlp_ratio": config.mlp_ratio,
        "text_embed_dim": config.text_embed_dim,
        "adaln_lora_dim": config.adaln_lora_dim,
        "max_size": tuple(config.max_size),
        "patch_size": tuple(config.patch_size),
        "rope_scale": tuple(config.rope_scale),
        "concat_padding_mask": True,
        "extra_pos_embed_type": None,
        "use_crossattn_projection": True,
        "crossattn_proj_in_channels": text_token_dim,
        "encoder_hidden_states_channels": config.text_embed_dim,
    }


# config fields of a Cosmos checkpoint that must agree with the preset
_CHECKED_FIELDS = (
    "in_channels",
    "out_channels",
    "num_attention_heads",
    "attention_head_dim",
    "num_layers",
    "text_embed_dim",
    "patch_size",
    "use_crossattn_projection",
    "crossattn_proj_in_channels",
)


# the Enfold config field each checked key comes from
_FIELD_NAMES = {
    "in_channels": "vae.z_dim + 1",
    "out_channels": "vae.z_dim",
    "num_attention_heads": "generator.num_heads",
    "attention_head_dim": "generator.head_dim",
    "num_layers": "generator.num_layers",
    "text_embed_dim": "generator.text_embed_dim",
    "patch_size": "generator.patch_size",
    "use_crossattn_projection": "Cosmos-Predict 2.5's text projection",
    "crossattn_proj_in_channels": "text.token_dim",
}


def load_cosmos(path: str | Path, kwargs: dict) -> CosmosTransformer3DModel:
    expected = {k: kwargs[k] for k in _CHECKED_FIELDS}
    return load_checked(
        CosmosTransformer3DModel,
        path,
        what="generator",
        expected=expected,
        subfolder="transformer",
        fields=_FIELD_NAMES,
    )


def latent_padding_mask(
    pixel_padding_mask: torch.Tensor | None, batch_size: int, latent_hw: tuple[int, int], like: torch.Tensor
) -> torch.Tensor:
    """(B, 1, h, w) padding mask at latent resolution.

    Replaces diffusers' `torchvision.transforms.functional.resize(..., NEAREST)` in CosmosTransformer3DModel.forward:
    torchvision is not a dependency, and F.interpolate(mode="nearest") is the same nearest-neighbour resize.
    """
    if pixel_padding_mask is None:
        return like.new_zeros(batch_size, 1, *latent_hw)
    return F.interpolate(pixel_padding_mask.to(like.dtype), size=latent_hw, mode="nearest")


class VideoGenerator(nn.Module):
    def __init__(self, config: GeneratorConfig, latent_channels: int, text_token_dim: int, z_dim: int | None) -> None:
        """`z_dim`: the width of the z tokens it is conditioned on (R2G); None builds the video-only generator."""
        super().__init__()
        self.config = config
        kwargs = cosmos_kwargs(config, latent_channels, text_token_dim)
        # R2G: z tokens projected to the cross-attention width (trained by R2G) and appended to the text context.
        self.z_proj = nn.Linear(z_dim, config.text_embed_dim) if z_dim is not None else None
        if config.pretrained:
            self.transformer = load_cosmos(config.pretrained, kwargs)
            self.missing_from_checkpoint = ["z_proj.weight", "z_proj.bias"] if self.z_proj is not None else []
            if self.missing_from_checkpoint:
                logger.warning(
                    "generator checkpoint %s lacks (freshly initialised): %s",
                    config.pretrained,
                    ", ".join(self.missing_from_checkpoint),
                )
        else:
            self.transformer = CosmosTransformer3DModel(**kwargs)
            self.missing_from_checkpoint = []

    def forward(
        self,
        latents: torch.Tensor,
        frame_sigmas: torch.Tensor,
        condition_mask: torch.Tensor,
        text_tokens: torch.Tensor,
        text_mask: torch.Tensor,
        z: torch.Tensor | None,
        taps: tuple[int, ...] = (),
        padding_mask: torch.Tensor | None = None,
    ) -> GeneratorOutput:
        """latents: (B, C, T, h, w), the clean conditioning frame(s) and the noisy future; frame_sigmas: (B, T);
        condition_mask: (B, 1, T, h, w), 1 on clean frames; text_tokens/mask: (B, L, D)/(B, L); z: (B, N, z_dim),
        or None (the video-only generator); taps: the blocks whose outputs are returned."""
        tf = self.transformer
        batch, _, frames, height, width = latents.shape
        p_t, p_h, p_w = tf.config.patch_size

        # 1. condition mask and padding mask as extra input channels
        dtype = tf.proj_out.weight.dtype
        hidden = torch.cat([latents.to(dtype), condition_mask.to(dtype)], dim=1)
        padding = latent_padding_mask(padding_mask, batch, (height, width), hidden)
        hidden = torch.cat([hidden, padding.unsqueeze(2).expand(-1, -1, frames, -1, -1)], dim=1)

        # 2. positions, patches, per-frame timestep embedding (sigma in [0, 1], as Cosmos-Predict 2.5 is fed)
        rope = tf.rope(hidden)
        extra_pos = tf.learnable_pos_embed(hidden) if tf.config.extra_pos_embed_type else None
        hidden = tf.patch_embed(hidden).flatten(1, 3)  # (B, T*h'*w', D)
        grid = (frames // p_t, height // p_h, width // p_w)
        temb, embedded_t = tf.time_embed(hidden, frame_sigmas.flatten().to(hidden.dtype))
        temb, embedded_t = (
            x.view(batch, grid[0], 1, 1, -1).expand(-1, -1, grid[1], grid[2], -1).flatten(1, 3)
            for x in (temb, embedded_t)
        )

        # 3. context: projected text tokens followed by projected z tokens
        context, context_mask = tf.crossattn_proj(text_tokens.to(hidden.dtype)), text_mask.bool()
        if z is not None:
            if self.z_proj is None:
                raise ValueError("this generator was built video-only (no z projection) and takes no z")
            context = torch.cat([context, self.z_proj(z.to(hidden.dtype))], dim=1)
            context_mask = torch.cat([context_mask, context_mask.new_ones(batch, z.shape[1])], dim=1)
        attention_mask = context_mask[:, None, None, :]

        # 4. blocks, keeping the outputs that form the G2R target
        outputs = []
        for index, block in enumerate(tf.transformer_blocks):
            args = (hidden, context, embedded_t, temb, rope, extra_pos, attention_mask)
            if torch.is_grad_enabled() and tf.gradient_checkpointing:
                hidden = tf._gradient_checkpointing_func(block, *args)
            else:
                hidden = block(*args)
            if index in taps:
                outputs.append(hidden)

        # 5. output head and unpatchify (diffusers' own permutation)
        hidden = tf.proj_out(tf.norm_out(hidden, embedded_t, temb))
        hidden = hidden.unflatten(2, (p_h, p_w, p_t, -1)).unflatten(1, grid)
        velocity = hidden.permute(0, 7, 1, 6, 2, 4, 3, 5).flatten(6, 7).flatten(4, 5).flatten(2, 3)
        return GeneratorOutput(velocity=velocity, taps=outputs)
