"""The three losses of Enfold, one paper equation each (shared/paper/enfold.tex, Section 4)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def g2r_target(taps: list[torch.Tensor], num_condition_tokens: int) -> torch.Tensor:
    """Eq. (teacher_target): r_t^G = LN[A(H_theta(y_t, t, c, e, sg z))] over the future tokens.

    taps: generator block outputs (B, T*h*w, D); the clean conditioning frame's tokens are not predicted.
    """
    stacked = torch.cat(taps, dim=-1)[:, num_condition_tokens:]
    return F.layer_norm(stacked, stacked.shape[-1:])  # no affine: a fixed, stable scale


def g2r_loss(prediction: torch.Tensor, target: torch.Tensor, beta: float = 1.0) -> torch.Tensor:
    """Eq. (g2r): SmoothL1(F(z, gamma(t)), sg(r_t^G)); the caller passes an already detached target."""
    if prediction.shape != target.shape:
        raise ValueError(f"G2R prediction {tuple(prediction.shape)} does not match target {tuple(target.shape)}")
    return F.smooth_l1_loss(prediction.float(), target.float(), beta=beta)


def r2g_loss(velocity: torch.Tensor, target_velocity: torch.Tensor) -> torch.Tensor:
    """Eq. (r2g): || v_theta(y_t, t, c, e, sg z) - u_t ||^2 over the future latent frames."""
    return F.mse_loss(velocity.float(), target_velocity.float())


def action_loss(velocity: torch.Tensor, target_velocity: torch.Tensor, is_pad: torch.Tensor | None) -> torch.Tensor:
    """Eq. (task_readout) for the flow-matching action head; padded steps past the episode end do not count."""
    error = (velocity.float() - target_velocity.float()).pow(2).mean(-1)  # (B, H)
    if is_pad is None:
        return error.mean()
    valid = (~is_pad.bool()).float()
    return (error * valid).sum() / valid.sum().clamp(min=1.0)
