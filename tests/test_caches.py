"""Latent and text caches: equal to the pixel path, skip the VAE, refuse stale caches, atomic builds."""

from __future__ import annotations

import dataclasses
import gc
import json
import os
import shutil

import numpy as np
import pytest
import torch

from conftest import CallCounter, write_synthetic_dataset
from enfold import Enfold
from enfold.data.lerobot import LeRobotDataset
from enfold.data.windows import EnfoldWindows, collate_windows
from enfold.models.vae import VideoVAE
from enfold.train.caches import (
    LatentCache,
    StaleCacheError,
    build_latent_cache,
    build_text_cache,
    text_cache_encoder,
    vae_identity,
)

LENGTHS = (6, 9)  # 15 windows: the tiny VAE encodes a few per second on a CPU


@pytest.fixture(scope="module")
def built(tmp_path_factory, tiny_config, text_encoder):
    root = tmp_path_factory.mktemp("caches")
    write_synthetic_dataset(root / "ds", lengths=LENGTHS)
    dataset = LeRobotDataset(root / "ds")
    torch.manual_seed(0)  # the same weights as the tiny_model fixture
    model = Enfold(tiny_config, text_encoder=text_encoder)
    path = build_latent_cache(dataset, tiny_config, model.vae, root / "latents", batch_size=4, shard_size=4)
    return dataset, path, model


def test_cached_latents_equal_the_pixel_path(built, tiny_config):
    dataset, path, model = built
    manifest = json.loads((path / "manifest.json").read_text())
    assert manifest["num_windows"] == dataset.num_frames == sum(LENGTHS)
    assert manifest["shards"] == [f"latents-{i:05d}.safetensors" for i in range(4)]  # 15 rows in shards of 4
    assert manifest["geometry"]["video_stride"] == tiny_config.temporal.video_stride
    assert manifest["dtype"] == "float16" and manifest["vae_identity"] == vae_identity(model.vae)
    cache = LatentCache(path, dataset, tiny_config, vae_identity(model.vae))
    everything = np.arange(dataset.num_frames)
    pixels = collate_windows([EnfoldWindows(dataset, tiny_config)[i] for i in everything])
    with torch.no_grad():
        reference = model._future_latents(pixels)
    cached = cache.latents(everything)
    assert cached.dtype == torch.float32 and cached.shape == reference.shape == (15, 8, 3, 8, 16)
    # float16 storage: the rounding is ~5e-4 of the latents' scale; the manifest records it for the whole cache
    assert manifest["cast_max_abs_error"] <= 1e-3 * manifest["max_abs_latent"]
    torch.testing.assert_close(cached, reference, atol=1e-3 * manifest["max_abs_latent"] + 1e-5, rtol=0)
    shuffled = np.array([14, 0, 5, 5, 3])  # any order, across shards, repeats
    assert torch.equal(cache.latents(shuffled), cached[shuffled])


def test_training_from_the_cache_skips_the_vae_and_gives_the_same_losses(built, tiny_config, tiny_model):
    dataset, path, _ = built
    cache = LatentCache(path, dataset, tiny_config, vae_identity(tiny_model.vae))  # tiny_model: the same VAE
    asked = []
    reader = LeRobotDataset(dataset.root)
    decode = reader.camera_frames
    reader.camera_frames = lambda key, episode, frames: asked.append(len(frames)) or decode(key, episode, frames)
    pixel_windows = EnfoldWindows(dataset, tiny_config)
    cached_windows = EnfoldWindows(reader, tiny_config, latent_cache=cache)
    indices = [0, 5, 8, 14]
    sample = cached_windows[indices[0]]
    assert "video" not in sample and sample["video_latents"].shape == (8, 3, 8, 16)
    assert set(asked) == {1}  # only frame t of each view is decoded, never the future clip
    pixel_batch = collate_windows([pixel_windows[i] for i in indices])
    cached_batch = collate_windows([cached_windows[i] for i in indices])
    assert cached_batch.video is None and cached_batch.video_latents.shape == (4, 8, 3, 8, 16)
    for name in tiny_config.view_names:
        assert torch.equal(cached_batch.views[name], pixel_batch.views[name])

    encoder_calls = CallCounter(tiny_model.vae.model.encoder)
    with torch.no_grad():
        from_pixels = tiny_model.compute_losses(pixel_batch, generator=torch.Generator().manual_seed(3))
    assert encoder_calls.count > 0
    encoder_calls.count = 0
    from_cache = tiny_model.compute_losses(cached_batch, generator=torch.Generator().manual_seed(3))
    from_cache.total.backward()
    assert encoder_calls.count == 0
    for name, value in from_cache.as_floats().items():
        assert value == pytest.approx(from_pixels.as_floats()[name], rel=2e-3, abs=1e-5), name


def test_the_cache_serves_forked_workers(built, tiny_config):
    dataset, path, _ = built
    cache = LatentCache(path, dataset, tiny_config)
    cache.latents(np.array([0]))  # the parent maps the shards first
    # garbage PyAV containers of earlier tests must close in the parent: collected in a forked worker they deadlock it
    gc.collect()
    loader = torch.utils.data.DataLoader(
        EnfoldWindows(dataset, tiny_config, latent_cache=cache),
        batch_size=5,
        num_workers=2,
        collate_fn=collate_windows,
        timeout=60,
    )
    batches = list(loader)
    assert torch.equal(torch.cat([b.video_latents for b in batches]), cache.latents(np.arange(dataset.num_frames)))


def test_a_changed_dataset_is_refused(built, tiny_config, tmp_path):
    dataset, path, _ = built
    shutil.copytree(dataset.root, tmp_path / "ds")  # same files and times: the same fingerprint
    LatentCache(path, LeRobotDataset(tmp_path / "ds"), tiny_config)
    changed = tmp_path / "ds" / "meta" / "stats.json"
    stat = changed.stat()
    os.utime(changed, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    with pytest.raises(StaleCacheError, match=r"the dataset at .*ds changed since the cache was built .*fingerprint"):
        LatentCache(path, LeRobotDataset(tmp_path / "ds"), tiny_config)


def test_another_vae_is_refused(built, tiny_config):
    dataset, path, model = built
    torch.manual_seed(1)
    other = VideoVAE(tiny_config.vae)
    assert vae_identity(other) != vae_identity(model.vae)
    with pytest.raises(StaleCacheError, match=r"the VAE differs from the one that built the cache \(identity"):
        LatentCache(path, dataset, tiny_config, vae_identity(other))
    with pytest.raises(FileExistsError, match="the VAE differs"):  # nor is it overwritten by a build
        build_latent_cache(dataset, tiny_config, other, path, progress=False)


@pytest.mark.parametrize(
    ("change", "cause"),
    [({"video_stride": 8}, r"video_stride changed: 16 -> 8"), ({"video_future_frames": 64}, r"video_future_frames")],
)
def test_another_clip_geometry_is_refused(built, tiny_config, change, cause):
    dataset, path, _ = built
    config = tiny_config.replace(temporal=dataclasses.replace(tiny_config.temporal, **change))
    with pytest.raises(StaleCacheError, match=cause):
        LatentCache(path, dataset, config)
    wider = tiny_config.replace(views=(dataclasses.replace(tiny_config.views[0], width=32), tiny_config.views[1]))
    with pytest.raises(StaleCacheError, match=r"views changed: \[scene 64x64 at \(0, 0\)"):
        LatentCache(path, dataset, wider)
    # the action horizon does not enter the clip: the cache stays valid
    longer = tiny_config.replace(temporal=dataclasses.replace(tiny_config.temporal, action_horizon=16))
    LatentCache(path, dataset, longer)


def test_an_existing_cache_is_reused_not_rebuilt(built, tiny_config):
    dataset, path, model = built
    calls = CallCounter(model.vae.model.encoder)
    assert build_latent_cache(dataset, tiny_config, model.vae, path, progress=False) == path
    assert calls.count == 0


def test_an_interrupted_build_leaves_no_cache(built, tiny_config, tmp_path, monkeypatch):
    dataset, _, model = built
    output = tmp_path / "latents"
    encode, calls = model.vae.encode, []

    def failing(video):
        calls.append(1)
        if len(calls) == 4:  # the second batch (the first two calls probe frame separability)
            raise KeyboardInterrupt
        return encode(video)

    monkeypatch.setattr(model.vae, "encode", failing)
    with pytest.raises(KeyboardInterrupt):
        build_latent_cache(dataset, tiny_config, model.vae, output, batch_size=4, shard_size=4, progress=False)
    assert not output.exists() and not (tmp_path / "latents.incomplete").exists()
    with pytest.raises(FileNotFoundError, match="no latent cache"):
        LatentCache(output, dataset, tiny_config)
    # a killed build leaves <output>.incomplete: it is never read, and the next build starts over
    (tmp_path / "latents.incomplete").mkdir()
    (tmp_path / "latents.incomplete" / "latents-00000.safetensors").write_bytes(b"partial")
    with pytest.raises(FileNotFoundError, match="interrupted build"):
        LatentCache(output, dataset, tiny_config)
    monkeypatch.setattr(model.vae, "encode", encode)
    build_latent_cache(dataset, tiny_config, model.vae, output, batch_size=8, num_workers=2, progress=False)
    assert sorted(p.name for p in output.iterdir()) == ["latents-00000.safetensors", "manifest.json"]
    assert LatentCache(output, dataset, tiny_config).latents(np.arange(15)).shape == (15, 8, 3, 8, 16)


def test_text_cache_holds_every_task(built, tiny_config, text_encoder, tmp_path):
    dataset, _, _ = built
    directory = build_text_cache(dataset, tiny_config, tmp_path, encoder=text_encoder)
    assert directory == tmp_path / "text" and len(list(directory.glob("*.safetensors"))) == len(dataset.tasks) == 2
    cached = text_cache_encoder(tiny_config, directory).encode(dataset.tasks[:1])
    direct = text_encoder.encode(dataset.tasks[:1])
    torch.testing.assert_close(cached.pooled, direct.pooled)
    assert len(list(directory.glob("*.safetensors"))) == 2  # served from the cache, nothing new written


def test_a_frame_separable_vae_is_cached_frame_by_frame(built, tiny_config, tmp_path):
    """The VAE stage's inflated VAE codes clips frame by frame: each frame is encoded once and the windows gather
    their latents, equal to encoding every window's clip (the random tiny VAE of `built` mixes frames: per clip)."""
    from enfold.train.vae_stage import inflate_temporal

    dataset, path, model = built
    assert json.loads((path / "manifest.json").read_text())["encoding"] == "per-clip"
    torch.manual_seed(1)
    vae = VideoVAE(tiny_config.vae)
    inflate_temporal(vae.model)
    separable = build_latent_cache(dataset, tiny_config, vae, tmp_path / "latents", batch_size=4, shard_size=8)
    manifest = json.loads((separable / "manifest.json").read_text())
    assert manifest["encoding"] == "per-frame" and manifest["separable_positions"] == [0, 4, 8]
    everything = np.arange(dataset.num_frames)
    pixels = collate_windows([EnfoldWindows(dataset, tiny_config)[i] for i in everything])
    with torch.no_grad():
        reference = vae.encode(model._future_clip(pixels))  # every window's clip through the VAE
    cached = LatentCache(separable, dataset, tiny_config, vae_identity(vae)).latents(everything)
    torch.testing.assert_close(cached, reference, atol=1e-3 * manifest["max_abs_latent"] + 1e-5, rtol=0)


def _prepare_over_the_cache(built, tmp_path, override: str, warning: str):
    """Prepare a one-step run with the latent cache and one config override; the warning it must give."""
    from enfold.train import trainer

    dataset, path, _ = built
    cfg = trainer.TrainConfig(dataset=str(dataset.root), output=str(tmp_path / "run"), steps=1, batch_size=4,
                              latent_cache=str(path), overrides=(override,), progress=False)  # fmt: skip
    with pytest.warns(UserWarning, match=warning):
        return trainer._prepare(cfg)


def test_random_shift_over_a_latent_cache_warns_that_the_teacher_is_not_shifted(built, tmp_path):
    _prepare_over_the_cache(built, tmp_path, "training.random_shift=4", "teacher's clip stays unshifted")


def test_a_pixel_variant_given_a_latent_cache_trains_from_pixels_and_says_so(built, tmp_path):
    run = _prepare_over_the_cache(built, tmp_path, "loss.variant=action-only", "trains from pixels: .* is not read")
    assert run.windows.latent_cache is None
