"""Action-free video in joint training: unlabelled windows train G2R and R2G, never the action loss; mixed batches."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from conftest import TINY_FEATURES, make_batch, write_synthetic_dataset
from enfold import Enfold
from enfold.cli import main
from enfold.data.lerobot import DatasetError, LeRobotDataset
from enfold.data.windows import EnfoldWindows, MixedOrder, check_dataset_fits
from enfold.train import trainer
from enfold.train.trainer import EpochOrder, TrainConfig, train

VIDEO_FEATURES = {k: v for k, v in TINY_FEATURES.items() if k != "action"}


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("mix")
    write_synthetic_dataset(root / "labelled")
    write_synthetic_dataset(root / "video", lengths=(30, 35), features=VIDEO_FEATURES)
    return str(root / "labelled"), str(root / "video")


def _losses(model: Enfold, batch) -> dict[str, float]:
    return model.compute_losses(batch, generator=torch.Generator().manual_seed(3)).as_floats()


def test_an_unlabelled_window_never_reaches_the_action_loss(tiny_model, tiny_config):
    batch = dataclasses.replace(
        make_batch(tiny_config, batch_size=3), action_labelled=torch.tensor([True, False, True])
    )
    base = _losses(tiny_model, batch)
    moved = batch.actions.clone()
    moved[1] += 5.0  # the unlabelled window's placeholder actions
    assert _losses(tiny_model, dataclasses.replace(batch, actions=moved)) == base
    moved[0] += 5.0  # a labelled one
    assert _losses(tiny_model, dataclasses.replace(batch, actions=moved))["action"] != base["action"]

    none = dataclasses.replace(batch, action_labelled=torch.zeros(3, dtype=torch.bool))
    tiny_model.zero_grad(set_to_none=True)
    losses = tiny_model.compute_losses(none, generator=torch.Generator().manual_seed(3))
    losses.total.backward()
    floats = losses.as_floats()
    assert floats["action"] == 0.0 and floats["g2r"] > 0 and floats["r2g"] > 0
    head = [p.grad for p in tiny_model.action_head.parameters()]
    assert all(g is None or not g.any() for g in head)  # the head learns nothing from video
    assert any(p.grad is not None and p.grad.any() for p in tiny_model.encoder.parameters())  # G2R trains U


def test_action_only_refuses_action_free_windows(tiny_config, text_encoder):
    config = tiny_config.replace(loss=dataclasses.replace(tiny_config.loss, variant="action-only"))
    model = Enfold(config, text_encoder=text_encoder)
    batch = dataclasses.replace(make_batch(config, with_video=False), action_labelled=torch.tensor([True, False]))
    with pytest.raises(ValueError, match=r"action-only.*1 of the batch's 2 windows are action-free"):
        model.compute_losses(batch)


def test_video_windows_need_only_cameras_and_are_all_padding(datasets, tiny_config):
    _, video_root = datasets
    video = LeRobotDataset(video_root)
    with pytest.raises(DatasetError, match=r"needs features.*'action'"):
        check_dataset_fits(video, tiny_config)
    windows = EnfoldWindows(video, tiny_config, labelled=False)
    sample = windows[10]
    assert sample["action_labelled"] is False and sample["action_is_pad"].all()
    assert sample["video"]["scene"].shape[0] == 1 + tiny_config.temporal.vae_future_frames


def test_mixed_order_fills_each_batch_at_the_ratio_and_resumes_exactly():
    labelled, video, per, vid = 40, 25, 3, 2

    def batches(skip: int) -> list[list[int]]:
        order = EpochOrder(labelled, seed=1, epoch=2, rank=0, world=1, batch=per, skip_batches=skip)
        return list(MixedOrder(order, labelled, video, per, vid, seed=1, epoch=2, rank=0, skip_batches=skip))

    full = batches(0)
    assert len(full) == labelled // per and all(len(b) == per + vid for b in full)
    seen = [i for b in full for i in b[:per]]
    assert len(set(seen)) == len(seen) and max(seen) < labelled  # each labelled window at most once per epoch
    assert all(labelled <= i < labelled + video for b in full for i in b[per:])
    assert len({i for b in full for i in b[per:]}) > vid  # not the same video windows every batch
    assert batches(4) == full[4:]  # a resumed epoch draws what the uninterrupted one would


def test_training_mixes_video_into_each_batch(datasets, tmp_path):
    labelled, video = datasets
    cfg = TrainConfig(
        dataset=labelled, output=str(tmp_path / "run"), steps=2, batch_size=4, warmup_steps=1, log_every=1,
        save_every=2, progress=False, video_datasets=(video,), video_ratio=0.5,
    )  # fmt: skip
    run = trainer._prepare(cfg)
    batch = next(trainer._batches(run))
    assert batch.action_labelled.tolist() == [True, True, False, False]
    assert batch.action_is_pad[2:].all() and not batch.action_is_pad[:2].all()
    result = train(dataclasses.replace(cfg, output=str(tmp_path / "run2")))
    assert result.steps == 2 and all(np.isfinite(v) for v in result.last.values())
    recorded = json.loads((tmp_path / "run2" / "run_config.json").read_text())["train"]
    assert recorded["video_datasets"] == [video] and recorded["video_ratio"] == 0.5


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"variant": "action-only"}, r"action-only.*trains the encoder from actions alone"),
        ({"video_ratio": 1.0}, "must be in"),
        ({"video_ratio": 0.1}, "leaves 0 video windows"),
        ({"video_latent_caches": ("x",)}, "needs --latent-cache"),
    ],
)
def test_bad_video_mixing_is_refused_before_training(datasets, tmp_path, change, message):
    labelled, video = datasets
    cfg = TrainConfig(dataset=labelled, output=str(tmp_path / "r"), steps=1, batch_size=4, progress=False,
                      video_datasets=(video,), **change)  # fmt: skip
    with pytest.raises(ValueError, match=message):
        trainer._prepare(cfg)


def test_video_at_another_frame_rate_is_refused(datasets, tmp_path):
    labelled, _ = datasets
    other = tmp_path / "other"
    write_synthetic_dataset(other, lengths=(30,), features=VIDEO_FEATURES)
    info = json.loads((other / "meta/info.json").read_text())
    (other / "meta/info.json").write_text(json.dumps({**info, "fps": 10}))
    cfg = TrainConfig(dataset=labelled, output=str(tmp_path / "r"), steps=1, batch_size=4, progress=False,
                      video_datasets=(str(other),))  # fmt: skip
    with pytest.raises(DatasetError, match=r"10 fps.*same rate"):
        trainer._prepare(cfg)


def test_collect_without_actions_writes_a_video_pool(tmp_path, capsys):
    out = tmp_path / "pool"
    args = ["collect", "--output", str(out), "--tasks", "door-close-v3", "--demos-per-task", "1", "--no-actions"]
    assert main([*args, "--workers", "1", "--max-steps", "150"]) == 0
    ds = LeRobotDataset(out)
    assert "action" not in ds.features and "observation.images.scene" in ds.features
    assert json.loads((out / "meta/enfold_collection.json").read_text())["actions"] is False
    assert ds.tasks == ["door close"]
