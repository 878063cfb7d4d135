"""Predictive encoder U: DINOv3 ViT (transformers' DINOv3ViTModel) over the tiled camera views, with the instruction
inserted into the token stream from `text_insert_layer` on.

Outputs z, the final block's patch tokens after DINOv3's own final norm, at the encoder's width (each reader owns
the projection it reads z through: the action head's input layer, the generator's context projection), and the
multi-level tokens (block outputs at `tap_layers`, concatenated, LayerNorm) for the prediction head.

`stem="conv"` replaces the patch embedding by early convolutions (4x4, stride 2, one per halving of the patch size,
then a 1x1 projection to tokens; Xiao et al. 2021, Masked World Models): small ViTs trained from nothing on 64x64
robot images keep small objects better through them. The DINOv3 blocks, RoPE and token layout stay as they are.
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
    z: torch.Tensor  # (B, N, hidden_size)
    multi_level: torch.Tensor | None  # (B, N, len(tap_layers) * hidden); None where no prediction head reads it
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
    fields = {hf: f"encoder.{ours}" for hf, ours in _CHECKED_FIELDS.items()}
    return load_checked(
        DINOv3ViTModel, path, what="encoder", expected=expected, fields=fields, attn_implementation="sdpa"
    )


class ConvStem(nn.Sequential):
    """Early convolutions in the place of DINOv3's patch embedding: (B, 3, H, W) -> (B, hidden, H / p, W / p)."""

    def __init__(self, patch_size: int, channels: tuple[int, ...], hidden_size: int) -> None:
        layers: list[nn.Module] = []
        in_channels = 3
        for out_channels in channels:
            layers += [nn.Conv2d(in_channels, out_channels, 4, stride=2, padding=1), nn.GELU()]
            in_channels = out_channels
        layers.append(nn.Conv2d(in_channels, hidden_size, 1))
        super().__init__(*layers)
        if 2 ** len(channels) != patch_size:  # EnfoldConfig refuses this first; a stem built alone is checked here
            raise ValueError(f"{len(channels)} stride-2 layers downsample by {2 ** len(channels)}, not {patch_size}")

    @property
    def weight(self) -> torch.Tensor:
        """DINOv3ViTEmbeddings casts its input to `patch_embeddings.weight.dtype`."""
        return self[-1].weight


class PredictiveEncoder(nn.Module):
    def __init__(
        self, config: EncoderConfig, text_dim: int, canvas_size: tuple[int, int], multi_level: bool = True
    ) -> None:
        """`multi_level=False` (action-only: no prediction head) skips the taps and their norm."""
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
        if config.stem == "conv":
            self.vit.embeddings.patch_embeddings = ConvStem(config.patch_size, config.stem_channels, config.hidden_size)
        self.text_proj = nn.Linear(text_dim, config.hidden_size)
        self.multi_level_norm = nn.LayerNorm(len(config.tap_layers) * config.hidden_size) if multi_level else None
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
            if index in self.config.tap_layers and self.multi_level_norm is not None:
                taps.append(hidden[:, -num_patches:])
        z = self.vit.norm(hidden)[:, -num_patches:]
        multi_level = self.multi_level_norm(torch.cat(taps, dim=-1)) if taps else None
        p = self.config.patch_size
        return EncoderOutput(z=z, multi_level=multi_level, grid=(canvas.shape[-2] // p, canvas.shape[-1] // p))
