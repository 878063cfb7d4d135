"""Bad inputs fail with a message that names the problem."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from enfold.models.config import EnfoldConfig, ViewLayout, get_preset


def _obs(config, **override):
    obs = {
        "views": {v.name: torch.rand(3, v.height, v.width) for v in config.views},
        "state": torch.zeros(config.action_head.state_dim),
    }
    obs.update(override)
    return obs


def test_wrong_number_of_views(tiny_model, tiny_config):
    only_one = {"scene": torch.rand(3, 64, 64)}
    with pytest.raises(ValueError, match=r"takes 2 views \['scene', 'gripper'\], got 1"):
        tiny_model.act(_obs(tiny_config, views=only_one), "reach")


def test_image_size_not_matching_preset(tiny_model, tiny_config):
    views = {"scene": torch.rand(3, 64, 64), "gripper": torch.rand(3, 48, 64)}
    with pytest.raises(ValueError, match=r"\['gripper'\] has shape \(1, 3, 48, 64\).*expects \(\.\.\., 3, 64, 64\)"):
        tiny_model.act(_obs(tiny_config, views=views), "reach")


def test_channel_last_uint8_images_are_accepted(tiny_model, tiny_config):
    views = {v.name: torch.randint(0, 255, (v.height, v.width, 3), dtype=torch.uint8) for v in tiny_config.views}
    assert tiny_model.act(_obs(tiny_config, views=views), "reach").shape == (1, tiny_config.temporal.action_horizon, 4)


@pytest.mark.parametrize("instruction", [None, "", "   "])
def test_missing_instruction(tiny_model, tiny_config, instruction):
    with pytest.raises(ValueError, match="instruction"):
        tiny_model.act(_obs(tiny_config), instruction)


def test_missing_instruction_in_training_batch(tiny_model, tiny_batch):
    with pytest.raises(ValueError, match="missing instruction"):
        tiny_model.compute_losses(dataclasses.replace(tiny_batch, instruction=None))


def test_state_dimension_mismatch(tiny_model, tiny_config, tiny_batch):
    with pytest.raises(ValueError, match=r"observation\['state'\] has shape \(1, 7\).*last dimension 4"):
        tiny_model.act(_obs(tiny_config, state=torch.zeros(7)), "reach")
    with pytest.raises(ValueError, match=r"state has shape \(2, 5\)"):
        tiny_model.compute_losses(dataclasses.replace(tiny_batch, state=torch.zeros(2, 5)))


def test_action_dimension_and_horizon_mismatch(tiny_model, tiny_batch):
    with pytest.raises(ValueError, match=r"actions has shape \(2, 32, 7\).*last dimension 4"):
        tiny_model.compute_losses(dataclasses.replace(tiny_batch, actions=torch.zeros(2, 32, 7)))
    horizon = tiny_model.config.temporal.action_horizon
    with pytest.raises(ValueError, match=rf"actions have shape \(2, 8, 4\); expected \(2, {horizon}, 4\)"):
        tiny_model.compute_losses(dataclasses.replace(tiny_batch, actions=torch.zeros(2, 8, 4)))


def test_future_clip_errors(tiny_model, tiny_batch):
    with pytest.raises(ValueError, match="needs the future clip"):
        tiny_model.compute_losses(dataclasses.replace(tiny_batch, video=None))
    short = {k: v[:, :5] for k, v in tiny_batch.video.items()}
    with pytest.raises(ValueError, match=r"video clips have \[5\] frames.*expects 9"):
        tiny_model.compute_losses(dataclasses.replace(tiny_batch, video=short))
    with pytest.raises(ValueError, match=r"video_latents have shape \(2, 8, 2, 8, 16\)"):
        tiny_model.compute_losses(
            dataclasses.replace(tiny_batch, video=None, video_latents=torch.zeros(2, 8, 2, 8, 16))
        )


def test_invalid_presets_are_refused():
    tiny = get_preset("tiny")
    with pytest.raises(ValueError, match="not divisible by the encoder patch size"):
        tiny.replace(views=(ViewLayout("scene", 60, 64),))
    with pytest.raises(ValueError, match="view names must be unique"):
        tiny.replace(views=(ViewLayout("a", 64, 64), ViewLayout("a", 64, 64, 0, 64)))
    with pytest.raises(ValueError, match="generator tap 9 outside"):
        tiny.replace(generator=dataclasses.replace(tiny.generator, tap_layers=(9,)))
    with pytest.raises(ValueError, match=r"vae.temporal_downsample needs one entry per downsampling stage.*= 2"):
        tiny.replace(vae=dataclasses.replace(tiny.vae, dim_mult=(1, 2, 4)))
    with pytest.raises(ValueError, match="unknown preset 'nope'"):
        get_preset("nope")
    with pytest.raises(ValueError, match=r"unknown config key 'encoder.hiden_size'; did you mean encoder.hidden_size"):
        EnfoldConfig.from_dict({**tiny.to_dict(), "encoder": {"hiden_size": 3}})
