"""enfold.processor: the one preprocessing path. Training windows, ControlPolicy, the model's canvas and the RoboTwin
adapter make the same views from the same camera frames, and no module reaches into another's private helpers."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
import torch

import enfold
from enfold import Enfold
from enfold.data.lerobot import LeRobotDataset
from enfold.data.stats import Normalizer
from enfold.data.windows import EnfoldWindows, normalizer_from_dataset
from enfold.eval.robotwin import fit_image as robotwin_fit
from enfold.policy import ControlPolicy
from enfold.processor import Processor, compose_canvas, fit_frames


def test_every_consumer_makes_the_same_view(tmp_path, text_encoder):
    from enfold.data.dataset_config import config_for_dataset
    from test_own_dataset import write_own_dataset

    dataset = LeRobotDataset(write_own_dataset(tmp_path / "own", lengths=(12,)))
    config = config_for_dataset(dataset, enfold.get_preset("tiny"))
    normalizer = normalizer_from_dataset(dataset, config)
    processor = Processor(config, normalizer)
    raw = dataset.camera_frames("image", 0, [5])[0]  # (480, 640, 3), as the robot's camera gives it
    fitted = processor.fit_views({"image": raw})["image"][0]
    window = EnfoldWindows(dataset, config, normalizer)[5]
    np.testing.assert_array_equal(window["views"]["image"].permute(1, 2, 0).numpy(), fitted)  # training's view
    np.testing.assert_array_equal(robotwin_fit(raw, 64, 80, config.data.image_fit), fitted)  # the RoboTwin adapter's
    np.testing.assert_allclose(window["state"].numpy(), processor.normalize_state(dataset.columns["state"][5]))

    torch.manual_seed(0)
    model = Enfold(config, components=("encoder", "action_head"), text_encoder=text_encoder)
    canvas = processor.canvas({"image": fitted})
    torch.testing.assert_close(canvas, model.canvas({"image": torch.from_numpy(fitted).permute(2, 0, 1)[None]}))
    assert canvas.shape == (1, 3, 64, 80) and float(canvas.max()) <= 1.0

    # ControlPolicy takes the raw camera image and makes the same view (and the same chunk)
    policy = ControlPolicy(model, normalizer)
    state = dataset.columns["state"][5]
    policy.reseed(1)
    from_raw = policy.infer({"views": {"image": raw}, "state": state})
    policy.reseed(1)
    np.testing.assert_array_equal(from_raw, policy.infer({"views": {"image": fitted}, "state": state}))
    # its actions: unnormalized and clamped by the processor
    chunk = np.full((1, config.temporal.action_horizon, 34), 50.0, np.float32)
    np.testing.assert_array_equal(processor.actions(chunk)[0, 0], normalizer.stats["actions"]["max"])


def test_canvas_tiles_views_where_the_layout_puts_them(tiny_config):
    views = {v.name: torch.full((2, 3, v.height, v.width), float(i + 1)) for i, v in enumerate(tiny_config.views)}
    canvas = compose_canvas(views, tiny_config.views)
    assert canvas.shape == (2, 3, 64, 128) and canvas[..., :64].eq(1).all() and canvas[..., 64:].eq(2).all()
    uint8 = {k: torch.full((3, 64, 64), 255, dtype=torch.uint8) for k in views}  # unbatched, channels first
    assert Processor(tiny_config).canvas(uint8).eq(1.0).all()


def test_no_module_calls_anothers_private_preprocessing():
    root = Path(enfold.__file__).parent
    private = re.compile(r"(?<!self)\.(_canvas|_observation|_frame_conditioning)\(")
    offenders = [
        f"{path.relative_to(root)}:{i}: {line.strip()}"
        for path in sorted(root.rglob("*.py"))
        for i, line in enumerate(path.read_text().splitlines(), 1)
        if private.search(line)
    ]
    assert not offenders, offenders


def test_processor_needs_the_configs_keys(tiny_config):
    normalizer = Normalizer("mean_std", {"state": {"mean": np.zeros(4, np.float32), "std": np.ones(4, np.float32)}})
    with pytest.raises(ValueError, match=r"lack 'observation\.state'"):
        Processor(tiny_config, normalizer)
    with pytest.raises(ValueError, match="no normalization statistics"):
        Processor(tiny_config).normalize_state(np.zeros(4))
    assert Processor(tiny_config).describe()["image_fit"] == "resize"
    with pytest.raises(ValueError, match="image fit must be one of"):
        fit_frames(np.zeros((1, 32, 32, 3), np.uint8), 64, 64, "stretch")


def test_noise_scale_zero_gives_one_chunk_per_observation_and_overrides_the_exports(tiny_model):
    def with_noise_scale(scale: float) -> Enfold:
        head = dataclasses.replace(tiny_model.config.action_head, noise_scale=scale)
        model = Enfold(
            dataclasses.replace(tiny_model.config, action_head=head),
            components=("encoder", "action_head"),
            text_encoder=tiny_model.text_encoder,
        )
        model.load_state_dict(tiny_model.state_dict(), strict=False)
        return model

    assert tiny_model.config.action_head.noise_scale == 0.0  # the tiny preset's: chunks from the mean path
    sampled = with_noise_scale(1.0)
    config = sampled.config
    dims = config.action_head
    stats = {
        config.data.state_key: {"mean": np.zeros(dims.state_dim), "std": np.ones(dims.state_dim)},
        config.data.action_key: {"mean": np.zeros(dims.action_dim), "std": np.ones(dims.action_dim)},
    }
    normalizer = Normalizer("mean_std", stats)
    views = {v.name: np.random.default_rng(0).integers(0, 255, (v.height, v.width, 3), np.uint8) for v in config.views}
    observation = {"views": views, "state": np.zeros(dims.state_dim, np.float32), "instruction": "reach"}

    def chunks(scale: float | None, seeds: tuple[int, ...]) -> list[np.ndarray]:
        policy = ControlPolicy(sampled, normalizer, clamp_actions=False, noise_scale=scale)
        out = []
        for seed in seeds:
            policy.reseed(seed)
            out.append(policy.infer(observation))
        return out

    np.testing.assert_array_equal(chunks(1.0, (4,))[0], chunks(None, (4,))[0])  # the export's own scale
    a, b = chunks(0.0, (1, 2))
    np.testing.assert_array_equal(a, b)  # no noise: the same chunk whatever the seed
    x, y = chunks(1.0, (1, 2))
    assert np.abs(x - y).max() > 1e-3
    half = chunks(0.5, (1,))[0]
    assert np.abs(half - x).max() > 1e-4 and np.abs(half - a).max() > 1e-4  # between, neither end
    with pytest.raises(ValueError, match="noise_scale"):
        ControlPolicy(sampled, normalizer, noise_scale=1.5)

    # the same scale recorded in the config: the action head draws it, every path agrees with the override above
    policy = ControlPolicy(with_noise_scale(0.5), normalizer, clamp_actions=False)
    policy.reseed(1)
    np.testing.assert_allclose(policy.infer(observation), half, atol=1e-5)
    policy = ControlPolicy(tiny_model, normalizer, clamp_actions=False)  # the preset's 0
    np.testing.assert_allclose(policy.infer(observation), a, atol=1e-5)
    with pytest.raises(ValueError, match="noise_scale must be in"):
        dataclasses.replace(config, action_head=dataclasses.replace(dims, noise_scale=-0.1))

    # Euler steps other than the export's (3): another chunk from the same start, as the model's own sampler gives it
    few = ControlPolicy(tiny_model, normalizer, clamp_actions=False, sampling_steps=1)
    assert (few.sampling_steps, policy.sampling_steps) == (1, tiny_model.config.action_head.sampling_steps)
    coarse = few.infer(observation)
    assert np.abs(coarse - a).max() > 1e-4
    torch_views = {k: torch.from_numpy(v) for k, v in views.items()}
    state = torch.from_numpy(few.processor.normalize_state(observation["state"]))[None]
    direct = tiny_model.act({"views": torch_views, "state": state}, "reach", num_steps=1)
    np.testing.assert_allclose(coarse, few.processor.actions(direct.numpy())[0], atol=1e-5)
    for bad in (0, 2.5):
        with pytest.raises(ValueError, match="sampling_steps must be an integer >= 1"):
            ControlPolicy(tiny_model, normalizer, sampling_steps=bad)
