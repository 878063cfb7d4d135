"""The VAE training stage: it learns, it stores latent statistics Enfold's loader reads, it writes atomically."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from conftest import TINY_FEATURES
from enfold import get_preset
from enfold.data.lerobot import LeRobotDataset, LeRobotWriter
from enfold.data.windows import EnfoldWindows
from enfold.models.vae import VideoVAE, load_wan_vae, wan_vae
from enfold.train import vae_stage
from enfold.train.vae_stage import REPORT_NAME, inflate_temporal, train_vae

LENGTHS = (30, 34, 38, 32)
FAST = {"batch_size": 2, "image_batch_size": 8, "log_every": 5, "progress": False, "eval_clips": 4, "stats_clips": 24}


def _two_level_episode(length: int, seed: int) -> dict:
    """Flat frames, dark in even episodes and bright in odd ones (the gripper view inverted): one bit per clip for
    the latents to carry, which a fresh VAE learns in a few dozen steps (MetaWorld frames take hundreds; the demo's
    report gives that stage's PSNR)."""
    rng = np.random.default_rng(seed)
    level = 40 if seed % 2 == 0 else 215
    scene = np.full((length, 64, 64, 3), level, np.uint8)
    return {
        "observation.images.scene": scene,
        "observation.images.gripper": 255 - scene,
        "observation.state": rng.normal(size=(length, 4)).astype(np.float32),
        "action": rng.normal(size=(length, 4)).astype(np.float32),
    }


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("vae_stage") / "dataset"
    with LeRobotWriter(root, fps=20, features=TINY_FEATURES, robot_type="sawyer") as writer:
        for i, length in enumerate(LENGTHS):
            writer.add_episode(_two_level_episode(length, i), "look at the light")
        writer.finalize()
    return root


@pytest.fixture(scope="module")
def trained(dataset):
    output = dataset.parent / "vae"
    report = train_vae(dataset, output, image_steps=40, steps=4, learning_rate=3e-3, **FAST)
    return output, report


def _canvas_clips(config, dataset, rows):
    windows = EnfoldWindows(LeRobotDataset(dataset), config)
    collate = vae_stage._ClipCollate(config.views)
    return collate([windows[int(i)] for i in rows])


def test_inflated_vae_codes_a_static_clip_as_its_frame():
    torch.manual_seed(0)
    vae = wan_vae(get_preset("tiny").vae).eval()
    inflate_temporal(vae)
    image = torch.rand(1, 3, 1, 64, 128) * 2 - 1
    with torch.no_grad():
        z_image, z_clip = (vae.encode(x).latent_dist.mode() for x in (image, image.expand(-1, -1, 9, -1, -1)))
        assert z_clip.shape == (1, 8, 3, 8, 16)
        assert torch.allclose(z_clip, z_image.expand_as(z_clip), atol=1e-5)
        decoded = vae.decode(z_clip).sample
        assert torch.allclose(decoded, vae.decode(z_image).sample.expand_as(decoded), atol=1e-5)


def test_reconstruction_improves(trained):
    _, report = trained
    phases = [(p["phase"], p["step"]) for p in report.loss_curve if "loss" in p]
    assert phases == [("image", s) for s in range(5, 45, 5)] + [("clip", 44)]
    images = [p["recon"] for p in report.loss_curve if p["phase"] == "image" and "loss" in p]
    assert images[-1] < 0.5 * images[0], report.loss_curve
    assert report.psnr_after_images > report.psnr_before + 5.0
    assert report.psnr_after > report.psnr_before + 5.0, (report.psnr_before, report.psnr_after)
    assert report.eval_split == "held-out episodes" and report.eval_clips == 4


def test_output_loads_with_latent_statistics(trained, dataset):
    output, report = trained
    config = get_preset("tiny")
    loaded = load_wan_vae(output, config.vae)
    assert loaded.config.latents_mean == pytest.approx(report.latents_mean)
    assert loaded.config.latents_std == pytest.approx(report.latents_std)
    fresh = wan_vae(config.vae)
    changed = [not torch.equal(a, b) for a, b in zip(loaded.parameters(), fresh.parameters(), strict=True)]
    assert sum(changed) > 0.9 * len(changed)  # the trained weights, not a fresh initialisation

    vae = VideoVAE(dataclasses.replace(config.vae, pretrained=str(output)))
    assert torch.allclose(vae.latents_mean.flatten(), torch.tensor(report.latents_mean))
    assert torch.allclose(vae.latents_std.flatten(), torch.tensor(report.latents_std))
    rows = np.arange(0, sum(LENGTHS), 4)  # every 4th window of the dataset
    with torch.no_grad():
        latents = torch.cat([vae.encode(clip) for clip in _canvas_clips(config, dataset, rows).split(8)])
    assert latents.shape == (len(rows), 8, 3, 8, 16)
    per_channel = latents.transpose(0, 1).flatten(1)
    assert per_channel.mean(1).abs().max() < 0.35, per_channel.mean(1)
    assert ((per_channel.std(1) > 0.65) & (per_channel.std(1) < 1.5)).all(), per_channel.std(1)


def test_report_file(trained, dataset):
    output, report = trained
    saved = json.loads((output / REPORT_NAME).read_text())
    assert saved["status"] == "complete"
    assert saved["dataset"] == str(dataset.resolve())
    assert saved["loss_curve"] == report.loss_curve
    assert saved["vae"]["z_dim"] == 8 and saved["image_steps"] == 40 and saved["steps"] == 4
    assert saved["wall_seconds"] >= saved["train_seconds"] > 0
    assert not output.with_name(output.name + ".incomplete").exists()


def test_existing_output_is_refused(trained, dataset):
    output, _ = trained
    with pytest.raises(FileExistsError, match="already exists"):
        train_vae(dataset, output, steps=1, **FAST)


def test_failure_midway_leaves_only_incomplete(dataset, monkeypatch):
    output = dataset.parent / "vae_failed"
    calls, vae_loss = [], vae_stage.vae_loss

    def failing_loss(*args, **kwargs):
        calls.append(1)
        if len(calls) > 2:
            raise RuntimeError("simulated failure")
        return vae_loss(*args, **kwargs)

    monkeypatch.setattr(vae_stage, "vae_loss", failing_loss)
    with pytest.raises(RuntimeError, match="simulated failure"):
        train_vae(dataset, output, image_steps=4, steps=2, **FAST)
    assert len(calls) == 3
    assert not output.exists()
    partial = output.with_name(output.name + ".incomplete")
    assert partial.is_dir()
    assert json.loads((partial / REPORT_NAME).read_text())["status"] == "running"


def test_bad_arguments(dataset, tmp_path):
    with pytest.raises(ValueError, match="image_steps \\+ steps must be at least 1"):
        train_vae(dataset, tmp_path / "vae", image_steps=0, steps=0, **FAST)
    with pytest.raises(ValueError, match="steps must be >= 0"):
        train_vae(dataset, tmp_path / "vae", steps=-1, **FAST)
    with pytest.raises(ValueError, match="image_steps"):
        train_vae(dataset, tmp_path / "vae", image_steps=-1, **FAST)
    with pytest.raises(ValueError, match="unknown preset"):
        train_vae(dataset, tmp_path / "vae", preset="nope", steps=1, **FAST)
    with pytest.raises(ValueError, match="hard_pixel_fraction in \\(0, 1\\]"):
        train_vae(dataset, tmp_path / "vae", hard_pixel_weight=1.0, hard_pixel_fraction=0.0, **FAST)
    with pytest.raises(ValueError, match="hard_pixel_weight must be >= 0"):
        train_vae(dataset, tmp_path / "vae", hard_pixel_weight=-1.0, **FAST)
    assert not (tmp_path / "vae").exists() and not (tmp_path / "vae.incomplete").exists()


def test_constant_psnr_of_a_predicted_image():
    video = torch.full((2, 3, 3, 4, 4), 0.5)
    assert vae_stage.constant_psnr(torch.full((3, 4, 4), 0.4), video) == pytest.approx(20.0, abs=1e-4)  # MSE 0.01


def test_a_trained_vae_beats_the_mean_frame(trained):
    _, report = trained
    assert report.psnr_mean_frame > report.psnr_before  # a fresh VAE's grey is worse than the mean of the frames
    assert report.psnr_after > report.psnr_mean_frame + vae_stage.MEAN_FRAME_MARGIN


def test_a_vae_no_better_than_the_mean_frame_warns(dataset, tmp_path):
    with pytest.warns(UserWarning, match="do not clearly beat the training clips' mean frame"):
        report = train_vae(dataset, tmp_path / "vae", image_steps=1, **FAST)
    assert report.psnr_after < report.psnr_mean_frame + vae_stage.MEAN_FRAME_MARGIN


def test_hard_pixel_error_is_the_mean_of_each_clips_worst_pixels():
    error = torch.zeros(2, 3, 1, 10, 10)
    error[0, :, 0, 0, :2] = 1.0  # clip 0: two bad pixels (3 per pixel, over colour)
    error[1, 0, 0, 5, 5] = 3.0  # clip 1: one bad pixel in one channel
    # the worst 2% = 2 pixels per clip: clip 0 -> (3 + 3) / 2 / 3 = 1, clip 1 -> (3 + 0) / 2 / 3 = 0.5
    assert vae_stage.hard_pixel_error(error, 0.02).item() == pytest.approx(0.75)
    assert vae_stage.hard_pixel_error(error, 1e-9).item() == pytest.approx(1.0)  # at least one pixel per clip
    assert vae_stage.hard_pixel_error(error, 1.0).item() == pytest.approx(error.mean().item())


def test_hard_pixel_weight_trains_and_is_reported(dataset, tmp_path):
    report = train_vae(
        dataset, tmp_path / "vae", image_steps=6, hard_pixel_weight=2.0, hard_pixel_fraction=0.05, **FAST
    )
    saved = json.loads((tmp_path / "vae" / REPORT_NAME).read_text())
    assert (saved["hard_pixel_weight"], saved["hard_pixel_fraction"]) == (2.0, 0.05)
    assert report.hard_pixel_weight == 2.0
    plain = train_vae(dataset, tmp_path / "plain", image_steps=6, **FAST)
    assert report.recon_start > plain.recon_start  # the worst pixels' term adds to the reconstruction loss


def test_single_frame_convolutions_compute_what_wans_do():
    from diffusers import AutoencoderKLWan

    from enfold.models.vae import SingleFrameCausalConv3d

    config = get_preset("tiny").vae
    ours = wan_vae(config)
    theirs = AutoencoderKLWan(**{k: v for k, v in ours.config.items() if not k.startswith("_")})
    theirs.load_state_dict(ours.state_dict())
    assert any(type(m) is SingleFrameCausalConv3d for m in ours.modules())
    assert not any(type(m) is SingleFrameCausalConv3d for m in theirs.modules())
    torch.manual_seed(0)
    with torch.no_grad():  # random (not inflated) weights: every temporal slice would matter if it met data
        for p in ours.parameters():
            p.add_(0.05 * torch.randn_like(p))
        theirs.load_state_dict(ours.state_dict())
    for frames in (1, 9):  # an image (the 2D path everywhere), a clip (the first frame 2D, the rest 3D with cache)
        x = torch.rand(2, 3, frames, 32, 32) * 2 - 1
        out_ours, out_theirs = (m.decode(m.encode(x).latent_dist.mode()).sample for m in (ours, theirs))
        assert torch.allclose(out_ours, out_theirs, atol=1e-5), frames
    image = torch.rand(2, 3, 1, 32, 32) * 2 - 1
    for model in (ours, theirs):
        model.zero_grad()
        model.decode(model.encode(image).latent_dist.mode()).sample.square().mean().backward()
    pairs = list(zip(ours.parameters(), theirs.parameters(), strict=True))
    assert [a.grad is None for a, _ in pairs] == [b.grad is None for _, b in pairs]  # e.g. the unused time convs
    worst = max((a.grad - b.grad).abs().max().item() for a, b in pairs if a.grad is not None)
    assert worst < 1e-5
