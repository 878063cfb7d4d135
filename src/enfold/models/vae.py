"""The frozen video VAE: diffusers' AutoencoderKLWan (Wan 2.1, the tokenizer of Cosmos-Predict 2.5)."""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from diffusers import AutoencoderKLWan
from diffusers.models.autoencoders.autoencoder_kl_wan import WanCausalConv3d
from torch import nn

from .config import VAEConfig
from .pretrained import load_checked


def wan_vae(config: VAEConfig) -> AutoencoderKLWan:
    kwargs = {}
    if config.z_dim != 16:  # Wan's published latent statistics are for 16 channels; a new VAE starts neutral
        kwargs = {"latents_mean": [0.0] * config.z_dim, "latents_std": [1.0] * config.z_dim}
    vae = AutoencoderKLWan(
        base_dim=config.base_dim,
        z_dim=config.z_dim,
        dim_mult=list(config.dim_mult),
        num_res_blocks=config.num_res_blocks,
        temperal_downsample=list(config.temporal_downsample),
        **kwargs,
    )
    return with_single_frame_convolutions(vae)


def load_wan_vae(path: str | Path, config: VAEConfig) -> AutoencoderKLWan:
    expected = {
        "base_dim": config.base_dim,
        "z_dim": config.z_dim,
        "dim_mult": list(config.dim_mult),
        "num_res_blocks": config.num_res_blocks,
        "temperal_downsample": list(config.temporal_downsample),
    }
    return with_single_frame_convolutions(
        load_checked(
            AutoencoderKLWan,
            path,
            what="VAE",
            expected=expected,
            subfolder="vae",
            fields={"temperal_downsample": "vae.temporal_downsample", **{k: f"vae.{k}" for k in expected}},
        )
    )


class SingleFrameCausalConv3d(WanCausalConv3d):
    """Wan's causal 3D convolution that runs a lone frame with nothing cached before it (an image, the first frame of
    a clip) as the 2D convolution it then is: its causal padding frames are zeros, so only the kernel's last temporal
    slice meets data and the other slices get no gradient. The same numbers (tested) for a third of the work."""

    def forward(self, x: torch.Tensor, cache_x: torch.Tensor | None = None) -> torch.Tensor:
        if x.shape[2] != 1 or cache_x is not None or self._padding[4] != self.kernel_size[0] - 1:
            return super().forward(x, cache_x)
        spatial = F.pad(x[:, :, 0], self._padding[:4])  # (left, right, top, bottom)
        return F.conv2d(spatial, self.weight[:, :, -1], self.bias, self.stride[1:]).unsqueeze(2)


def with_single_frame_convolutions(vae: AutoencoderKLWan) -> AutoencoderKLWan:
    """`vae` with every causal convolution a SingleFrameCausalConv3d (same weights, same state dict)."""
    for module in vae.modules():
        if type(module) is WanCausalConv3d:
            module.__class__ = SingleFrameCausalConv3d
    return vae


class VideoVAE(nn.Module):
    """Pixels in [0, 1] <-> normalized latents ((mu - mean) / std, as the Cosmos-Predict 2.5 pipeline feeds them)."""

    def __init__(self, config: VAEConfig, frozen: bool = True) -> None:
        super().__init__()
        self.config = config
        self.frozen = frozen
        self.model = load_wan_vae(config.pretrained, config) if config.pretrained else wan_vae(config)
        self.register_buffer(
            "latents_mean", torch.tensor(self.model.config.latents_mean).view(1, -1, 1, 1, 1), persistent=False
        )
        self.register_buffer(
            "latents_std", torch.tensor(self.model.config.latents_std).view(1, -1, 1, 1, 1), persistent=False
        )
        if frozen:
            self.requires_grad_(False)
            self.model.eval()

    def train(self, mode: bool = True) -> VideoVAE:
        return super().train(mode and not self.frozen)

    def encode(self, video: torch.Tensor) -> torch.Tensor:
        """video: (B, 3, T, H, W) in [0, 1] -> (B, z_dim, 1 + (T - 1) / 4, H / 8, W / 8)."""
        with torch.set_grad_enabled(not self.frozen and torch.is_grad_enabled()):
            mean = self.model.encode((video * 2.0 - 1.0).to(self.model.dtype)).latent_dist.mode().float()
            return (mean - self.latents_mean) / self.latents_std  # float32 whatever the VAE's dtype

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        with torch.set_grad_enabled(not self.frozen and torch.is_grad_enabled()):
            video = self.model.decode((latents.float() * self.latents_std + self.latents_mean).to(self.model.dtype))
            return ((video.sample.float() + 1.0) / 2.0).clamp(0.0, 1.0)
