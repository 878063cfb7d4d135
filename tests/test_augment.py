"""DrQ random shift: each view and its future clip move together, by at most the padding, borders replicated."""

from __future__ import annotations

import torch

from conftest import make_batch
from enfold import get_preset
from enfold.data.augment import random_shift, shift_images, task_shift


def test_shift_images_is_a_replicate_padded_crop():
    image = torch.arange(16, dtype=torch.float32).view(1, 1, 4, 4)
    same = shift_images(image, torch.tensor([[1, 1]]), pad=1)
    assert torch.equal(same, image)  # offset = pad: the original window
    down_right = shift_images(image, torch.tensor([[0, 0]]), pad=1)  # content moves by +1 pixel, border repeated
    assert torch.equal(down_right[0, 0, 1:, 1:], image[0, 0, :3, :3])
    assert torch.equal(down_right[0, 0, 0, 1:], image[0, 0, 0, :3]) and down_right[0, 0, 0, 0] == image[0, 0, 0, 0]
    uint8 = torch.randint(0, 256, (2, 3, 3, 8, 8), dtype=torch.uint8)  # (B, T, C, H, W) keeps its dtype and shape
    shifted = shift_images(uint8, torch.tensor([[0, 2], [2, 0]]), pad=1)
    assert shifted.dtype == torch.uint8 and shifted.shape == uint8.shape


def test_random_shift_moves_each_view_and_its_clip_together():
    config = get_preset("tiny")
    batch = make_batch(config, batch_size=3)
    batch.views = {k: v.clone() for k, v in batch.views.items()}
    for name in batch.views:  # the clip's first frame is the current frame, as in the training windows
        batch.video[name][:, 0] = batch.views[name]
    shifted = random_shift(batch, pad=4, generator=torch.Generator().manual_seed(0))
    assert random_shift(batch, pad=0) is batch
    moved = 0
    for name, views in shifted.views.items():
        assert views.shape == batch.views[name].shape
        assert torch.equal(shifted.video[name][:, 0], views)  # the same offset for the frame and its clip
        moved += int(not torch.equal(views, batch.views[name]))
        for i in range(3):  # some offset in [-4, 4]^2 reproduces each shifted sample
            candidates = [
                shift_images(batch.views[name][i : i + 1], torch.tensor([[dy, dx]]), 4)
                for dy in range(9)
                for dx in range(9)
            ]
            assert any(torch.equal(c[0], views[i]) for c in candidates)
    assert moved == 2
    again = random_shift(batch, pad=4, generator=torch.Generator().manual_seed(0))
    assert all(torch.equal(again.views[k], shifted.views[k]) for k in shifted.views)  # seeded: resumable
    latents_only = random_shift(batch.__class__(**{**batch.__dict__, "video": None}), 4, torch.Generator())
    assert latents_only.video is None  # over a latent cache only the current frames move


def test_task_shift_gives_the_head_shifted_views_and_leaves_the_rest():
    config = get_preset("tiny")
    batch = make_batch(config, batch_size=4)
    assert task_shift(batch, pad=0) is batch and batch.task_views is None
    shifted = task_shift(batch, pad=3, generator=torch.Generator().manual_seed(0))
    assert shifted.views is batch.views and shifted.video is batch.video  # encoder and teacher: as recorded
    assert set(shifted.task_views) == set(batch.views)
    moved = 0
    for name, views in shifted.task_views.items():
        assert views.shape == batch.views[name].shape
        for i in range(4):
            candidates = [shift_images(batch.views[name][i : i + 1], torch.tensor([[dy, dx]]), 3)[0]
                          for dy in range(7) for dx in range(7)]  # fmt: skip
            assert any(torch.equal(c, views[i]) for c in candidates)
            moved += int(not torch.equal(views[i], batch.views[name][i]))
    assert moved >= 6  # of 8 samples x views, an unshifted draw has probability 1/49 each
