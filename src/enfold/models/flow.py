"""Rectified-flow utilities shared by the action head and the video generator.

Convention (diffusers / Cosmos-Predict 2.5): x_sigma = (1 - sigma) * x_0 + sigma * noise, sigma in [0, 1], and the
network predicts the velocity u = noise - x_0, so an Euler step is x <- x + (sigma_next - sigma) * v.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import torch


def shift_sigmas(sigmas: torch.Tensor, shift: float) -> torch.Tensor:
    """Time shift of SD3 / Wan: spends more of the schedule at high noise when shift > 1."""
    return shift * sigmas / (1.0 + (shift - 1.0) * sigmas)


@dataclass(frozen=True)
class FlowSchedule:
    num_train_timesteps: int = 1000
    shift: float = 5.0

    def sample_training_sigmas(
        self, batch_size: int, device: torch.device | str, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """One of the `num_train_timesteps` discrete, shifted noise levels per sample."""
        steps = torch.randint(1, self.num_train_timesteps + 1, (batch_size,), generator=generator, device="cpu")
        sigmas = shift_sigmas(steps.float() / self.num_train_timesteps, self.shift)
        return sigmas.to(device)

    def inference_sigmas(self, num_steps: int, device: torch.device | str = "cpu") -> torch.Tensor:
        """num_steps + 1 shifted levels from pure noise (1) to data (0)."""
        return shift_sigmas(torch.linspace(1.0, 0.0, num_steps + 1, device=device), self.shift)


def add_noise(x0: torch.Tensor, noise: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
    sigmas = sigmas.reshape(-1, *([1] * (x0.ndim - 1))).to(x0.dtype)
    return (1.0 - sigmas) * x0 + sigmas * noise


def velocity_target(x0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    return noise - x0


def euler_sample(
    velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], noise: torch.Tensor, sigmas: torch.Tensor
) -> torch.Tensor:
    """Integrate dx/dsigma = v(x, sigma) from sigmas[0] to sigmas[-1]; `velocity` gets a per-sample sigma."""
    x = noise
    for sigma, sigma_next in itertools.pairwise(sigmas):
        v = velocity(x, sigma.expand(x.shape[0]))
        x = x + (sigma_next - sigma).to(x.dtype) * v
    return x
