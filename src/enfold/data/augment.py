"""Training-time image augmentation, applied to a batch before the model sees it.

`random_shift` is DrQ's (Kostrikov et al. 2020): each view is padded by replicating its border and cropped back at a
random offset, one offset per sample and view, shared by the current frame and the frames of its future clip, so the
clip stays a consistent video of the shifted scene. Latents precomputed by the VAE cannot follow the shift: over a
latent cache only the encoder's current frames move (the teacher sees the scene where it is).

`task_shift` keeps the encoder's and the teacher's input as recorded and gives the task head a shifted copy of the
current views (`EnfoldBatch.task_views`): the head, the only part the action loss trains, learns to act from small
shifts of the scene while G2R's target stays aligned with the frame the encoder sees. (The action-only variant's
encoder is on the task's route and reads `task_views` itself: for it, the same as `random_shift`.)
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F

from ..models.enfold import EnfoldBatch


def shift_images(images: torch.Tensor, offsets: torch.Tensor, pad: int) -> torch.Tensor:
    """images (B, ..., C, H, W), offsets (B, 2) of (dy, dx) in [0, 2 * pad] -> the shifted images, same shape/dtype."""
    b, h, w = images.shape[0], images.shape[-2], images.shape[-1]
    flat = images.reshape(b, -1, h, w)
    padded = F.pad(flat.float(), (pad, pad, pad, pad), mode="replicate").to(images.dtype)
    crops = [padded[i, :, dy : dy + h, dx : dx + w] for i, (dy, dx) in enumerate(offsets.tolist())]
    return torch.stack(crops).reshape(images.shape)


def _offsets(images: torch.Tensor, pad: int, generator: torch.Generator | None) -> torch.Tensor:
    """(B, 2) random (dy, dx) in [0, 2 * pad], one per sample of a view."""
    return torch.randint(0, 2 * pad + 1, (images.shape[0], 2), generator=generator)


def random_shift(batch: EnfoldBatch, pad: int, generator: torch.Generator | None = None) -> EnfoldBatch:
    """The batch with every view (and its clip, if the batch carries pixels) shifted by up to `pad` pixels."""
    if pad <= 0:
        return batch
    views, video = {}, None if batch.video is None else {}
    for name, images in batch.views.items():
        offsets = _offsets(images, pad, generator)
        views[name] = shift_images(images, offsets, pad)
        if video is not None:
            video[name] = shift_images(batch.video[name], offsets, pad)
    return dataclasses.replace(batch, views=views, video=video)


def task_shift(batch: EnfoldBatch, pad: int, generator: torch.Generator | None = None) -> EnfoldBatch:
    """The batch with `task_views`: each current view shifted by up to `pad` pixels (views and clip unchanged)."""
    if pad <= 0:
        return batch
    task_views = {
        name: shift_images(images, _offsets(images, pad, generator), pad) for name, images in batch.views.items()
    }
    return dataclasses.replace(batch, task_views=task_views)
