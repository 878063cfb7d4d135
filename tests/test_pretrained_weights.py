"""The real loading code (`from_pretrained(local_dir)`) on tiny random checkpoints of the same classes."""

from __future__ import annotations

import dataclasses
import json
import logging

import pytest
import torch
from diffusers import AutoencoderKLWan, CosmosTransformer3DModel
from transformers import DINOv3ViTModel

from enfold import Enfold
from enfold.models.encoder import dinov3_config
from enfold.models.generator import cosmos_kwargs
from enfold.models.vae import wan_vae


def _save_tiny_weights(config, root):
    torch.manual_seed(7)
    dino = DINOv3ViTModel(dinov3_config(config.encoder))
    dino.save_pretrained(root / "dinov3")
    cosmos = CosmosTransformer3DModel(**cosmos_kwargs(config.generator, config.vae.z_dim, config.text.token_dim))
    cosmos.save_pretrained(root / "cosmos" / "transformer")  # pipeline layout: <root>/transformer
    vae = wan_vae(config.vae)
    vae.save_pretrained(root / "wan_vae")
    return dino, cosmos, vae


def _with_paths(config, root):
    return config.replace(
        encoder=dataclasses.replace(config.encoder, pretrained=str(root / "dinov3")),
        generator=dataclasses.replace(config.generator, pretrained=str(root / "cosmos")),
        vae=dataclasses.replace(config.vae, pretrained=str(root / "wan_vae")),
    )


def test_pretrained_components_load_and_missing_params_are_named(tiny_config, text_encoder, tmp_path, caplog):
    dino, cosmos, vae = _save_tiny_weights(tiny_config, tmp_path)
    with caplog.at_level(logging.WARNING):
        model = Enfold(_with_paths(tiny_config, tmp_path), text_encoder=text_encoder)
    for ours, theirs in ((model.encoder.vit, dino), (model.generator.transformer, cosmos), (model.vae.model, vae)):
        for key, value in theirs.state_dict().items():
            assert torch.equal(ours.state_dict()[key], value), key
    assert model.generator.missing_from_checkpoint == ["z_proj.weight", "z_proj.bias"]
    assert "z_proj.weight" in caplog.text
    # an Enfold checkpoint of that model reloads from its own file, not from the original directories
    model.save_pretrained(tmp_path / "enfold")
    for sub in ("dinov3", "cosmos", "wan_vae"):
        for f in (tmp_path / sub).rglob("*.safetensors"):
            f.unlink()
    reloaded = Enfold.from_pretrained(tmp_path / "enfold", text_encoder=text_encoder)
    assert torch.equal(reloaded.encoder.vit.embeddings.cls_token, dino.embeddings.cls_token)


def test_encoder_weights_of_another_size_are_refused(tiny_config, tmp_path):
    bigger = dataclasses.replace(tiny_config.encoder, hidden_size=96, num_heads=4)
    DINOv3ViTModel(dinov3_config(bigger)).save_pretrained(tmp_path / "dinov3")
    config = tiny_config.replace(encoder=dataclasses.replace(tiny_config.encoder, pretrained=str(tmp_path / "dinov3")))
    fit = r"encoder weights at .*dinov3 do not fit the config: hidden_size=96 \(encoder\.hidden_size = 64\)"
    with pytest.raises(ValueError, match=fit):
        Enfold(config, components=("encoder", "action_head"))


def test_generator_weights_of_another_size_are_refused(tiny_config, tmp_path):
    deeper = dataclasses.replace(tiny_config.generator, num_layers=6)
    kwargs = cosmos_kwargs(deeper, tiny_config.vae.z_dim, tiny_config.text.token_dim)
    CosmosTransformer3DModel(**kwargs).save_pretrained(tmp_path / "cosmos")
    config = tiny_config.replace(
        generator=dataclasses.replace(tiny_config.generator, pretrained=str(tmp_path / "cosmos"))
    )
    fit = r"generator weights at .*cosmos do not fit the config: num_layers=6 \(generator\.num_layers = 4\)"
    with pytest.raises(ValueError, match=fit):
        Enfold(config)


def test_vae_weights_with_wrong_latent_channels_are_refused(tiny_config, tmp_path):
    AutoencoderKLWan(
        base_dim=8, z_dim=4, num_res_blocks=1, latents_mean=[0.0] * 4, latents_std=[1.0] * 4
    ).save_pretrained(tmp_path / "vae")
    config = tiny_config.replace(vae=dataclasses.replace(tiny_config.vae, pretrained=str(tmp_path / "vae")))
    with pytest.raises(ValueError, match=r"VAE weights at .*vae do not fit the config: z_dim=4 \(vae\.z_dim = 8\)"):
        Enfold(config)


def test_weights_whose_tensors_do_not_match_their_config(tiny_config, tmp_path):
    """A directory whose config.json claims the preset's size but whose tensors are of another size."""
    bigger = dataclasses.replace(tiny_config.encoder, intermediate_size=256)
    DINOv3ViTModel(dinov3_config(bigger)).save_pretrained(tmp_path / "dinov3")
    DINOv3ViTModel(dinov3_config(tiny_config.encoder)).config.save_pretrained(tmp_path / "dinov3")
    config = tiny_config.replace(encoder=dataclasses.replace(tiny_config.encoder, pretrained=str(tmp_path / "dinov3")))
    with pytest.raises(ValueError, match="could not be loaded"):
        Enfold(config, components=("encoder", "action_head"))


def test_missing_weights_directory(tiny_config, tmp_path):
    config = tiny_config.replace(encoder=dataclasses.replace(tiny_config.encoder, pretrained=str(tmp_path / "nope")))
    with pytest.raises(FileNotFoundError, match=r"has no config\.json"):
        Enfold(config, components=("encoder", "action_head"))


# --- through the command line: --encoder-weights, --generator-weights, --vae, --text-encoder, or the config file ----


def _tiny_text_model(root, hidden=32, layers=2):
    """A random BERT of another width with MiniLM's tokenizer, in the transformers layout (save_pretrained)."""
    from transformers import AutoTokenizer, BertConfig, BertModel

    from enfold.models.text_encoder import resolve_text_source

    torch.manual_seed(3)
    config = BertConfig(
        hidden_size=hidden, num_hidden_layers=layers, num_attention_heads=2, intermediate_size=2 * hidden
    )
    BertModel(config).save_pretrained(root)
    AutoTokenizer.from_pretrained(resolve_text_source("minilm")).save_pretrained(root)
    return root


def _weights_flags(root):
    return [
        "--encoder-weights", str(root / "dinov3"), "--generator-weights", str(root / "cosmos"),
        "--vae", str(root / "wan_vae"), "--text-encoder", str(root / "text"),
    ]  # fmt: skip


def test_train_loads_every_pretrained_component_from_the_command_line(tiny_config, tmp_path):
    from safetensors.torch import load_file

    from conftest import write_synthetic_dataset
    from enfold.cli import main
    from enfold.policy import ControlPolicy

    text = dataclasses.replace(tiny_config.text, pooled_dim=32, token_dim=32)  # the width of the text model below
    dino, cosmos, vae = _save_tiny_weights(tiny_config.replace(text=text), tmp_path)
    _tiny_text_model(tmp_path / "text")
    write_synthetic_dataset(tmp_path / "data", lengths=(20, 20))
    run = tmp_path / "run"
    argv = ["train", "--dataset", str(tmp_path / "data"), "--output", str(run), "--steps", "1", "--batch-size", "2"]
    argv += ["--learning-rate", "1e-12", "--weight-decay", "0", "--warmup-steps", "1", *_weights_flags(tmp_path)]
    argv += ["--set", "text.pooled_dim=32", "--set", "text.token_dim=32"]
    assert main(argv) == 0
    model = json.loads((run / "run_config.json").read_text())["model"]
    assert model["encoder"]["pretrained"] == str(tmp_path / "dinov3")
    assert model["text"] == {**model["text"], "source": str(tmp_path / "text"), "pooled_dim": 32}
    weights = load_file(run / "checkpoints" / "step-000001" / "model.safetensors")
    for prefix, theirs, atol in (
        ("encoder.vit.", dino, 1e-6),
        ("generator.transformer.", cosmos, 1e-6),
        ("vae.model.", vae, 0),
    ):
        for key, value in theirs.state_dict().items():
            torch.testing.assert_close(weights[prefix + key], value, atol=atol, rtol=0, msg=prefix + key)
    # the control export reads instructions with that text model (its source is in the config, its weights are not)
    policy = ControlPolicy.load(run / "control")
    assert policy.model.text_encoder.encoder.model.config.hidden_size == 32


def test_pretrained_paths_in_a_config_file(tiny_config, tmp_path, capsys):
    from conftest import write_synthetic_dataset
    from enfold.cli import main

    _save_tiny_weights(tiny_config, tmp_path)
    write_synthetic_dataset(tmp_path / "data", lengths=(20,))
    path = tmp_path / "config.json"
    _with_paths(tiny_config, tmp_path).save(path)
    base = ["train", "--dataset", str(tmp_path / "data"), "--steps", "1", "--batch-size", "2"]
    assert main([*base, "--config", str(path), "--output", str(tmp_path / "ok")]) == 0
    capsys.readouterr()
    # each mismatch: exit 2, one line naming the file and the config field
    deeper = dataclasses.replace(tiny_config.encoder, num_layers=6, num_heads=2, patch_size=16)
    DINOv3ViTModel(dinov3_config(deeper)).save_pretrained(tmp_path / "other_dinov3")
    _tiny_text_model(tmp_path / "text")
    cases = [
        (["--encoder-weights", str(tmp_path / "other_dinov3")], "num_hidden_layers=6 (encoder.num_layers = 4)"),
        (["--encoder-weights", str(tmp_path / "other_dinov3")], "num_attention_heads=2 (encoder.num_heads = 4)"),
        (["--encoder-weights", str(tmp_path / "other_dinov3")], "patch_size=16 (encoder.patch_size = 8)"),
        (["--set", "encoder.num_layers=3"], "encoder layer 3 outside 0..2 (encoder.tap_layers [0, 1, 2, 3], beyond"),
        (["--set", "generator.num_heads=4"], "num_attention_heads=2 (generator.num_heads = 4)"),
        (["--vae", str(tmp_path / "dinov3")], "VAE weights at"),
        (["--text-encoder", str(tmp_path / "text")], "text.pooled_dim: the model gives 32, the config has 384"),
        (["--generator-weights", str(tmp_path / "absent")], "has no config.json"),
    ]
    for i, (extra, expected) in enumerate(cases):
        assert main([*base, "--config", str(path), "--output", str(tmp_path / f"r{i}"), *extra]) == 2, extra
        err = capsys.readouterr().err  # (transformers' own loading bar may come first)
        last = err.strip().splitlines()[-1]
        assert last.startswith("enfold train: error: ") and expected in last and "Traceback" not in err, (extra, err)
