from __future__ import annotations

import pytest

from enfold.models.config import PRESETS, EnfoldConfig, apply_overrides, get_preset


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_round_trip_through_json(name, tmp_path):
    config = PRESETS[name]
    config.save(tmp_path / "config.json")
    assert EnfoldConfig.load(tmp_path / "config.json") == config


def test_paper_presets_follow_the_training_configuration_table():
    libero, robotwin, real = PRESETS["paper-libero"], PRESETS["paper-robotwin"], PRESETS["paper-real"]
    assert libero.canvas_size == (224, 448) and len(libero.views) == 2
    assert robotwin.canvas_size == (384, 320) and len(robotwin.views) == 3
    assert real.canvas_size == (256, 320) and len(real.views) == 1
    for config in (libero, robotwin, real):
        assert config.encoder.tap_layers == (7, 15, 23, 31) and config.encoder.text_insert_layer == 8
        assert config.generator.tap_layers == (7, 15, 23, 27)
        assert config.multi_level_dim == 5120 and config.g2r_target_dim == 8192
        assert config.prediction_head.num_layers == 10 and config.prediction_head.hidden_size == 1024
        assert config.action_head.hidden_size == 1024 and config.action_head.time_embed_dim == 256
        assert (config.action_head.num_train_timesteps, config.action_head.flow_shift) == (1000, 5.0)
        assert config.action_head.sampling_steps == 10 and config.temporal.action_horizon == 32
        assert config.temporal.vae_future_frames == 8 and config.latent_frames == 3  # 1+8 frames -> 1+2 latents
        assert (config.loss.lambda_r2g, config.loss.lambda_task) == (1.0, 1.0)
    assert (libero.action_head.num_layers, real.action_head.num_layers, robotwin.action_head.num_layers) == (10, 10, 16)
    assert (libero.temporal.replan_steps, robotwin.temporal.replan_steps) == (10, 24)
    assert (libero.training.global_batch_size, robotwin.training.global_batch_size) == (128, 320)
    assert (libero.training.steps, real.training.steps, robotwin.training.steps) == (21_700, 40_800, 94_925)


def test_tiny_keeps_every_mechanism():
    tiny = PRESETS["tiny"]
    assert len(tiny.encoder.tap_layers) == 4 and tiny.encoder.tap_layers[-1] == tiny.encoder.num_layers - 1
    assert len(tiny.generator.tap_layers) == 4 and tiny.generator.tap_layers[-1] == tiny.generator.num_layers - 1
    assert 0 < tiny.encoder.text_insert_layer < tiny.encoder.num_layers
    assert tiny.latent_frames == 3 and len(tiny.views) == 2


def test_overrides_are_typed_and_checked():
    base = get_preset("tiny")
    config = apply_overrides(
        base,
        ["encoder.stem=conv", "encoder.stem_channels=[8, 16, 32]", "action_head.num_layers=4", "loss.lambda_r2g=2",
         "vae.pretrained=/some/dir", "generator.pretrained=null", "training.random_shift=4"],
    )  # fmt: skip
    assert config.encoder.stem == "conv" and config.encoder.stem_channels == (8, 16, 32)
    assert config.action_head.num_layers == 4 and config.loss.lambda_r2g == 2.0
    assert isinstance(config.loss.lambda_r2g, float) and config.training.random_shift == 4
    assert config.vae.pretrained == "/some/dir" and config.generator.pretrained is None
    assert apply_overrides(base, []) == base
    # fields that must change together are checked once, after the last assignment, in either order
    coupled = ["vae.dim_mult=[1,2,4]", "vae.temporal_downsample=[true,true]"]
    for order in (coupled, coupled[::-1]):
        assert apply_overrides(base, order).vae.spatial_compression == 4
    bad = {
        "encoder.stemm=conv": r"unknown config key 'encoder.stemm'; did you mean encoder.stem",
        "action_head.num_layers=four": r"'action_head.num_layers' takes int, got 'four'",
        "action_head.num_layers=2.5": r"takes int, got 2.5",
        "encoder.stem_channels=3": r"takes tuple\[int, ...\]",
        "encoder=3": r"'encoder' takes EncoderConfig",
        "views=[]": r"unknown config key 'views'",
        "loss": r"not of the form dotted.key=value",
        "name.x=1": r"'name' is a str, not a section",
        "vae.dim_mult=[1,2,4]": r"vae.temporal_downsample needs one entry per downsampling stage",
        "encoder.stem=pixels": r"encoder.stem must be 'patch' or 'conv'",  # the config's own validation still runs
    }
    for assignment, match in bad.items():
        with pytest.raises(ValueError, match=match):
            apply_overrides(base, [assignment])
