"""Predictive encoder U: DINOv3 ViT (transformers' DINOv3ViTModel) over the tiled camera views, with the instruction
inserted into the token stream from `text_insert_layer` on.

Outputs z (last-block patch tokens -> z_dim, LayerNorm) for the action head and the generator, and the multi-level
tokens (block outputs at `tap_layers`, concatenated, LayerNorm) for the prediction head.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from transformers import DINOv3ViTConfig, DINOv3ViTModel

from .config import EncoderConfig
from .pretrained import load_checked

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# config fields of a DINOv3 checkpoint that must agree with the preset
_CHECKED_FIELDS = {
    "hidden_size": "hidden_size",
    "num_hidden_layers": "num_layers",
    "num_attention_heads": "num_heads",
    "intermediate_size": "intermediate_size",
    "num_register_tokens": "num_register_tokens",
    "patch_size": "patch_size",
    "use_gated_mlp": "use_gated_mlp",
}


@dataclass
class EncoderOutput:
    z: torch.Tensor  # (B, N, z_dim)
    multi_level: torch.Tensor  # (B, N, len(tap_layers) * hidden)
    grid: tuple[int, int]  # patch grid (h, w) of the N tokens


def dinov3_config(config: EncoderConfig) -> DINOv3ViTConfig:
    return DINOv3ViTConfig(
        hidden_size=config.hidden_size,
        num_hidden_layers=config.num_layers,
        num_attention_heads=config.num_heads,
        intermediate_size=config.intermediate_size,
        num_register_tokens=config.num_register_tokens,
        patch_size=config.patch_size,
        use_gated_mlp=config.use_gated_mlp,
        hidden_act="silu" if config.use_gated_mlp else "gelu",
        layerscale_value=config.layerscale_value,
        rope_theta=config.rope_theta,
    )


def load_dinov3(path: str | Path, config: EncoderConfig) -> DINOv3ViTModel:
    expected = {hf: getattr(config, ours) for hf, ours in _CHECKED_FIELDS.items()}
    return load_checked(DINOv3ViTModel, path, what="encoder", expected=expected, attn_implementation="sdpa")


class PredictiveEncoder(nn.Module):
    def __init__(self, config: EncoderConfig, text_dim: int, canvas_size: tuple[int, int]) -> None:
        super().__init__()
        self.config = config
        self.canvas_size = canvas_size
        if config.pretrained:
            self.vit = load_dinov3(config.pretrained, config)
        else:
            self.vit = DINOv3ViTModel(dinov3_config(config))
        # RoPE coordinate jitter/rescale is a pretraining augmentation; fine-tuning sees fixed robot cameras.
        self.vit.config.pos_embed_shift = self.vit.config.pos_embed_jitter = self.vit.config.pos_embed_rescale = None
        self.vit.embeddings.mask_token.requires_grad_(False)  # masked-image pretraining only; never used here
        self.text_proj = nn.Linear(text_dim, config.hidden_size)
        self.multi_level_norm = nn.LayerNorm(len(config.tap_layers) * config.hidden_size)
        self.z_proj = nn.Linear(config.hidden_size, config.z_dim)
        self.z_norm = nn.LayerNorm(config.z_dim)
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, canvas: torch.Tensor, text_pooled: torch.Tensor) -> EncoderOutput:
        """canvas: (B, 3, H, W) in [0, 1]; text_pooled: (B, text_dim)."""
        pixels = ((canvas - self.pixel_mean) / self.pixel_std).to(self.vit.embeddings.patch_embeddings.weight.dtype)
        hidden = self.vit.embeddings(pixels)
        rope = self.vit.rotary_emb(pixels)
        num_patches = rope[0].shape[-2]
        # DINOv3 applies RoPE to the last num_patches tokens, so text goes after CLS+registers, before the patches.
        num_prefix = hidden.shape[1] - num_patches
        text = self.text_proj(text_pooled.to(hidden.dtype)).unsqueeze(1)
        taps = []
        for index, layer in enumerate(self.vit.model.layer):
            if index == self.config.text_insert_layer:
                hidden = torch.cat([hidden[:, :num_prefix], text, hidden[:, num_prefix:]], dim=1)
            hidden = layer(hidden, position_embeddings=rope)
            if index in self.config.tap_layers:
                taps.append(hidden[:, -num_patches:])
        patches = self.vit.norm(hidden)[:, -num_patches:]
        z = self.z_norm(self.z_proj(patches))
        multi_level = self.multi_level_norm(torch.cat(taps, dim=-1))
        p = self.config.patch_size
        return EncoderOutput(z=z, multi_level=multi_level, grid=(canvas.shape[-2] // p, canvas.shape[-1] // p))
