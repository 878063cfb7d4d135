"""Training windows: padding at the episode end, future-frame stride, view order, normalization, caches."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
import torch

from conftest import TINY_FEATURES, write_synthetic_dataset
from enfold.data.lerobot import DatasetError, LeRobotDataset
from enfold.data.stats import Normalizer
from enfold.data.windows import EnfoldWindows, FrameCache, collate_windows, window_indices, windows_loader
from enfold.models.config import ViewLayout


def test_window_indices_pad_and_stride():
    idx = window_indices(t=45, episode_length=50, action_horizon=32, future_frames=32, stride=4)
    assert idx.actions.tolist() == [45, 46, 47, 48, 49] + [49] * 27
    assert idx.action_is_pad.tolist() == [False] * 5 + [True] * 27
    assert idx.clip.tolist() == [45, 49, 49, 49, 49, 49, 49, 49, 49]
    middle = window_indices(t=3, episode_length=50, action_horizon=32, future_frames=32, stride=4)
    assert middle.clip.tolist() == [3, 7, 11, 15, 19, 23, 27, 31, 35] and not middle.action_is_pad.any()


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "ds"
    episodes = write_synthetic_dataset(root)
    return LeRobotDataset(root), episodes


def test_windows_hold_what_the_preset_asks(tiny_dataset, tiny_config):
    ds, episodes = tiny_dataset
    windows = EnfoldWindows(ds, tiny_config)
    last_episode = ds.episode(2)
    index = last_episode.start + last_episode.length - 2  # second-to-last frame of the last episode
    sample = windows[index]
    assert list(sample["views"]) == list(tiny_config.view_names)
    assert sample["video"]["scene"].shape == (9, 3, 64, 64) and sample["video"]["scene"].dtype == torch.uint8
    assert torch.equal(sample["video"]["scene"][0], sample["views"]["scene"])
    assert sample["action_is_pad"].tolist() == [False, False] + [True] * (tiny_config.temporal.action_horizon - 2)
    norm = windows.normalizer
    actions = norm.unnormalize("action", sample["actions"].numpy())
    original = episodes[2]["action"]
    assert np.allclose(actions[:2], original[-2:], atol=1e-5) and np.allclose(actions[2:], original[-1], atol=1e-5)
    state = episodes[2]["observation.state"][-2]
    assert np.allclose(norm.unnormalize("observation.state", sample["state"].numpy()), state, atol=1e-5)
    # the clip's frames are the current one then the last frame repeated (brightness encodes the frame index)
    brightness = sample["video"]["scene"][:, 0].float().mean(dim=(1, 2))
    assert brightness[0] < brightness[1] and torch.allclose(brightness[1:], brightness[1].expand(8), atol=1)
    assert sample["instruction"] == ds.tasks[0]
    # normalized actions over the dataset are centred
    assert abs(windows.actions.mean()) < 1e-4 and abs(windows.actions.std() - 1) < 1e-3


def test_batches_train_the_tiny_model(tiny_dataset, tiny_model):
    ds, _ = tiny_dataset
    loader = torch.utils.data.DataLoader(
        EnfoldWindows(ds, tiny_model.config), batch_size=3, shuffle=True, collate_fn=collate_windows
    )
    batch = next(iter(loader))
    losses = tiny_model.compute_losses(batch)
    assert torch.isfinite(losses.total)


def test_frame_cache_matches_decoding(tiny_dataset, tiny_config, tmp_path):
    ds, _ = tiny_dataset
    cache = FrameCache(ds, tiny_config, tmp_path / "cache")
    direct, cached = EnfoldWindows(ds, tiny_config), EnfoldWindows(ds, tiny_config, frame_cache=cache)
    for index in (0, 17, ds.num_frames - 1):
        assert torch.equal(direct[index]["video"]["gripper"], cached[index]["video"]["gripper"])
    assert len(list((tmp_path / "cache").glob("*.u8"))) == 2
    FrameCache(ds, tiny_config, tmp_path / "cache")  # reused, not rebuilt
    assert len(list((tmp_path / "cache").glob("*.u8"))) == 2


def test_frames_are_resized_to_the_preset(tmp_path, tiny_config):
    features = {**TINY_FEATURES, "observation.images.scene": {"dtype": "video", "shape": [96, 96, 3]}}
    from conftest import synthetic_episode
    from enfold.data.lerobot import LeRobotWriter

    with LeRobotWriter(tmp_path / "ds", 20, features) as writer:
        episode = synthetic_episode(20, 0)
        episode["observation.images.scene"] = np.zeros((20, 96, 96, 3), np.uint8)
        writer.add_episode(episode, "reach")
        writer.finalize()
    sample = EnfoldWindows(LeRobotDataset(tmp_path / "ds"), tiny_config)[0]
    assert sample["views"]["scene"].shape == (3, 64, 64)


def test_dataset_that_does_not_fit_the_preset(tiny_dataset, tiny_config):
    ds, _ = tiny_dataset
    libero_like = tiny_config.replace(
        views=(dataclasses.replace(tiny_config.views[0], name="front"), tiny_config.views[1])
    )
    with pytest.raises(DatasetError, match=r"needs features \['observation\.images\.front'\] that the dataset lacks"):
        EnfoldWindows(ds, libero_like)
    wider = tiny_config.replace(action_head=dataclasses.replace(tiny_config.action_head, action_dim=7))
    with pytest.raises(DatasetError, match=r"feature 'action' has shape \[4\]; preset 'tiny' expects \[7\]"):
        EnfoldWindows(ds, wider)


@pytest.mark.parametrize("mode", ["mean_std", "quantile"])
def test_normalizer_round_trip(tiny_dataset, tiny_config, tmp_path, mode):
    ds, _ = tiny_dataset
    norm = Normalizer.from_dataset_stats(ds.stats, ["action", "observation.state"], mode)
    norm.save(tmp_path / "norm_stats.json")
    loaded = Normalizer.load(tmp_path / "norm_stats.json")
    x = ds.columns["action"][:10]
    assert np.allclose(loaded.unnormalize("action", loaded.normalize("action", x)), x, atol=1e-5)
    assert np.allclose(loaded.normalize("action", x), norm.normalize("action", x))
    if mode == "quantile":
        z = loaded.normalize("action", ds.columns["action"])
        assert np.quantile(z, 0.5) == pytest.approx(0, abs=0.3) and (np.abs(z) <= 1.5).mean() > 0.97


def test_worker_processes_decode_after_the_parent_did(tiny_dataset, tiny_config):
    """FFmpeg thread pools do not survive fork(); workers must still decode (regression: they deadlocked)."""
    ds, _ = tiny_dataset
    windows = EnfoldWindows(ds, tiny_config)
    windows[0]  # the parent decodes first, as a training run's validation would
    batch = next(iter(windows_loader(windows, batch_size=4, num_workers=2)))
    assert batch.video["scene"].shape == (4, 9, 3, 64, 64)


def test_a_camera_no_view_reads_is_named(tmp_path, tiny_config):
    from conftest import synthetic_episode
    from enfold.data.lerobot import LeRobotWriter

    features = {**TINY_FEATURES, "observation.images.side": {"dtype": "video", "shape": [64, 64, 3]}}
    with LeRobotWriter(tmp_path / "three", fps=20, features=features, robot_type="sawyer") as writer:
        episode = synthetic_episode(12, seed=0)
        writer.add_episode({**episode, "observation.images.side": episode["observation.images.scene"]}, "reach")
        writer.finalize()
    with pytest.warns(UserWarning, match=r"\['observation.images.side'\] are not views of config 'tiny'"):
        EnfoldWindows(LeRobotDataset(tmp_path / "three"), tiny_config)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every camera read: nothing to say
        side = ViewLayout("side", 64, 64, 0, 128)
        EnfoldWindows(LeRobotDataset(tmp_path / "three"), tiny_config.replace(views=(*tiny_config.views, side)))
