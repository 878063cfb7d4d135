"""The paper's ablation variants: what each builds, and where each loss's gradient goes."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from enfold import Enfold
from enfold.models.enfold import future_pixel_target


def _variant(config, variant, **extra):
    return config.replace(loss=dataclasses.replace(config.loss, variant=variant, **extra))


def _has_grad(module) -> bool:
    return any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())


def test_action_only_trains_the_encoder_through_the_action_loss(tiny_config, tiny_batch, text_encoder):
    model = Enfold(_variant(tiny_config, "action-only"), text_encoder=text_encoder)
    assert model.components == ("encoder", "action_head")
    losses = model.compute_losses(tiny_batch)
    assert float(losses.g2r) == 0 and float(losses.r2g) == 0
    losses.action.backward()
    assert _has_grad(model.encoder) and _has_grad(model.action_head)


def test_video_only_generator_never_sees_z(tiny_config, tiny_batch, text_encoder):
    model = Enfold(_variant(tiny_config, "video-only"), text_encoder=text_encoder)
    assert model.generator.z_proj is None  # built without a z projection: nothing of it can stay frozen or unused
    assert not any(name.startswith("generator.z_proj") for name in model.state_dict())
    losses = model.compute_losses(tiny_batch)
    losses.total.backward()
    assert _has_grad(model.generator.transformer) and _has_grad(model.encoder)
    latents = torch.zeros(1, tiny_config.vae.z_dim, 3, 8, 16)
    with pytest.raises(ValueError, match="video-only"):
        model.generator(latents, torch.ones(1, 3), torch.zeros(1, 1, 3, 8, 16), torch.zeros(1, 2, 384),
                        torch.ones(1, 2, dtype=torch.bool), torch.zeros(1, 4, 64))  # fmt: skip


def test_single_level_target_is_one_block(tiny_config, tiny_batch, text_encoder):
    config = _variant(tiny_config, "single-level", single_level_tap=1)
    assert config.teacher_taps == (1,) and config.g2r_target_dim == config.generator.hidden_size
    model = Enfold(config, text_encoder=text_encoder)
    assert torch.isfinite(model.compute_losses(tiny_batch).g2r)


def test_future_pixels_predicts_the_frames_without_a_generator(tiny_config, tiny_batch, text_encoder):
    config = _variant(tiny_config, "future-pixels")
    model = Enfold(config, text_encoder=text_encoder)
    assert "generator" not in model.components and "vae" not in model.components
    losses = model.compute_losses(tiny_batch)
    assert float(losses.r2g) == 0
    losses.g2r.backward()
    assert _has_grad(model.encoder) and _has_grad(model.prediction_head) and not _has_grad(model.action_head)
    clip = torch.rand(2, 3, 9, 64, 128)
    target = future_pixel_target(clip, config)
    t, h, w = config.generator_grid
    assert target.shape == (2, t * h * w, config.g2r_target_dim)
    # token (latent frame 0, row 0, col 1) holds future frames 1..4, pixels [0:16, 16:32], scaled to [-1, 1]
    patch = clip[0, :, 1:5, 0:16, 16:32] * 2 - 1
    assert torch.allclose(target[0, 1], patch.permute(1, 0, 2, 3).reshape(-1))
    with pytest.raises(ValueError, match="needs the future clip"):
        model.compute_losses(dataclasses.replace(tiny_batch, video=None))


def test_unknown_variant():
    from enfold import get_preset

    with pytest.raises(ValueError, match=r"loss\.variant 'pixels' is not one of"):
        _variant(get_preset("tiny"), "pixels")


def test_action_only_windows_decode_no_future(tiny_config, text_encoder, tmp_path):
    """Action-only reads no future clip: its windows decode frame t alone, and the batch trains without video."""
    from conftest import write_synthetic_dataset
    from enfold.data.lerobot import LeRobotDataset
    from enfold.data.windows import EnfoldWindows, collate_windows

    write_synthetic_dataset(tmp_path / "ds", lengths=(12,))
    dataset = LeRobotDataset(tmp_path / "ds")
    config = _variant(tiny_config, "action-only")
    asked: list[int] = []
    camera_frames = dataset.camera_frames

    def counting(key, episode, frames):
        asked.append(len(frames))
        return camera_frames(key, episode, frames)

    dataset.camera_frames = counting
    samples = [EnfoldWindows(dataset, config)[i] for i in (0, 5)]
    assert "video" not in samples[0] and set(asked) == {1}
    batch = collate_windows(samples)
    assert batch.video is None and batch.video_latents is None
    losses = Enfold(config, text_encoder=text_encoder).compute_losses(batch)
    assert torch.isfinite(losses.action) and float(losses.g2r) == 0
    asked.clear()
    full = EnfoldWindows(dataset, tiny_config)[0]  # the generator's variants still read the whole clip
    assert full["video"]["scene"].shape[0] == 1 + tiny_config.temporal.vae_future_frames and set(asked) == {9}
