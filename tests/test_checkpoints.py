"""Save/reload of Enfold checkpoints and the control-only load."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors import safe_open

import enfold.models.enfold as enfold_module
from enfold import CONTROL, Enfold


def _observation(config, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {
        "views": {v.name: torch.rand(3, v.height, v.width, generator=g) for v in config.views},
        "state": torch.randn(config.action_head.state_dim, generator=g),
    }


def test_save_reload_identical_outputs(tiny_model, tiny_batch, text_encoder, tmp_path):
    tiny_model.save_pretrained(tmp_path / "ckpt")
    reloaded = Enfold.from_pretrained(tmp_path / "ckpt", text_encoder=text_encoder)
    tiny_model.eval()
    for key, value in tiny_model.state_dict().items():
        assert torch.equal(value, reloaded.state_dict()[key]), key
    obs = _observation(tiny_model.config)
    noise = torch.randn(1, 32, tiny_model.config.action_head.action_dim)
    assert torch.equal(
        tiny_model.act(obs, "open the drawer", noise=noise), reloaded.act(obs, "open the drawer", noise=noise)
    )
    a = tiny_model.compute_losses(tiny_batch, generator=torch.Generator().manual_seed(3)).as_floats()
    b = reloaded.compute_losses(tiny_batch, generator=torch.Generator().manual_seed(3)).as_floats()
    assert a == b
    video_a = tiny_model.imagine(obs, "open the drawer", num_steps=2, generator=torch.Generator().manual_seed(4))
    video_b = reloaded.imagine(obs, "open the drawer", num_steps=2, generator=torch.Generator().manual_seed(4))
    assert torch.equal(video_a, video_b)


def test_control_load_never_builds_generator_or_vae(tiny_model, text_encoder, tmp_path, monkeypatch):
    tiny_model.save_pretrained(tmp_path / "full")
    tiny_model.save_pretrained(tmp_path / "control", components=CONTROL)

    def refuse(*args, **kwargs):
        raise AssertionError("the control path built a generator or a VAE")

    monkeypatch.setattr(enfold_module.VideoGenerator, "__init__", refuse)
    monkeypatch.setattr(enfold_module.VideoVAE, "__init__", refuse)
    obs = _observation(tiny_model.config)
    noise = torch.randn(1, 32, tiny_model.config.action_head.action_dim)
    expected = tiny_model.eval().act(obs, "open the drawer", noise=noise)
    for source in ("full", "control"):
        policy = Enfold.from_pretrained(tmp_path / source, components=CONTROL, text_encoder=text_encoder)
        assert not hasattr(policy, "generator") and not hasattr(policy, "vae")
        assert not hasattr(policy, "prediction_head")
        assert torch.equal(policy.act(obs, "open the drawer", noise=noise), expected)
        with pytest.raises(RuntimeError, match="imagine needs the generator"):
            policy.imagine(obs, "open the drawer")
    with safe_open(tmp_path / "control" / "model.safetensors", framework="pt") as f:
        prefixes = {key.split(".")[0] for key in f.keys()}  # noqa: SIM118 (safe_open is not a dict)
        assert json.loads(f.metadata()["components"]) == list(CONTROL)
    assert prefixes == set(CONTROL)


def test_control_export_cannot_pose_as_full(tiny_model, text_encoder, tmp_path):
    tiny_model.save_pretrained(tmp_path / "control", components=CONTROL)
    with pytest.raises(ValueError, match=r"lacks .* tensors"):
        Enfold.from_pretrained(tmp_path / "control", text_encoder=text_encoder)


def test_missing_or_corrupt_checkpoint(tmp_path, tiny_model):
    with pytest.raises(FileNotFoundError, match="not an Enfold checkpoint"):
        Enfold.from_pretrained(tmp_path)
    tiny_model.save_pretrained(tmp_path / "c")
    (tmp_path / "c" / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"config\.json: not valid JSON"):
        Enfold.from_pretrained(tmp_path / "c")


def test_checkpoints_of_another_format_are_refused_by_name(tiny_model, tmp_path):
    from safetensors.torch import load_file, save_file

    from enfold.train.checkpoint import CheckpointError, load_training_state

    directory = tiny_model.save_pretrained(tmp_path / "old", components=CONTROL)
    weights = directory / enfold_module.WEIGHTS_NAME
    with safe_open(weights, framework="pt") as f:
        assert f.metadata()["format"] == enfold_module.FORMAT_VERSION == "enfold-2"
    # an enfold-1 export: z went through encoder.z_proj / z_norm, and its config had encoder.z_dim
    tensors = load_file(weights)
    tensors["encoder.z_proj.weight"] = torch.zeros(64, 64)
    save_file(tensors, weights, metadata={"format": "enfold-1", "components": json.dumps(list(CONTROL))})
    config = json.loads((directory / "config.json").read_text())
    config["encoder"]["z_dim"] = 64
    (directory / "config.json").write_text(json.dumps(config))
    message = r"format 'enfold-1' \(z went through a frozen random projection.*reads 'enfold-2': train it again"
    with pytest.raises(enfold_module.CheckpointFormatError, match=message):
        Enfold.from_pretrained(directory)
    with pytest.raises(CheckpointError, match=r"cannot resume from .*format 'enfold-1'"):
        load_training_state(directory, tiny_model, None, None)
