"""enfold and the real `lerobot` (0.7.1) on the same files: lerobot reads what enfold writes, enfold reads what
lerobot writes, and lerobot runs an enfold control export as a policy plugin (`lerobot_policy_enfold`)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset as TheirDataset

from enfold.data.lerobot import LeRobotDataset as OurDataset


def test_lerobot_loads_an_enfold_collected_mt10_dataset(mt10_dataset):
    ours = OurDataset(mt10_dataset)
    theirs = TheirDataset("enfold/mt10", root=mt10_dataset, video_backend="pyav", return_uint8=True)
    assert (theirs.num_frames, theirs.num_episodes) == (ours.num_frames, ours.num_episodes)
    assert ours.num_episodes >= 2
    tasks = theirs.meta.tasks
    assert [tasks.index[list(tasks["task_index"]).index(i)] for i in range(len(ours.tasks))] == ours.tasks
    episodes = theirs.meta.episodes
    assert list(episodes["dataset_from_index"]) == [e.start for e in ours.episodes]
    assert list(episodes["dataset_to_index"]) == [e.start + e.length for e in ours.episodes]
    assert list(episodes["length"]) == [e.length for e in ours.episodes]
    for key in ("observation.state", "action"):
        for name in ("mean", "std", "min", "max", "q01", "q99", "count"):
            np.testing.assert_allclose(np.asarray(theirs.meta.stats[key][name]), ours.stats[key][name], rtol=1e-6)
    cameras = ours.camera_keys
    assert cameras == ["observation.images.scene", "observation.images.gripper"]
    assert sorted(theirs.meta.video_keys) == sorted(cameras)
    for episode in ours.episodes:
        for t in (0, episode.length // 2, episode.length - 1):
            index = episode.start + t
            item = theirs[index]
            assert item["task"] == ours.task_of_frame(index)
            assert int(item["episode_index"]) == episode.index and int(item["frame_index"]) == t
            for key in ("observation.state", "action"):
                np.testing.assert_array_equal(item[key].numpy(), ours.columns[key][index])
            for key in cameras:  # lossless video, decoded by lerobot and by enfold: the same pixels
                frame = ours.camera_frames(key, episode.index, [t])[0]
                np.testing.assert_array_equal(item[key].permute(1, 2, 0).numpy(), frame, err_msg=f"{key} {index}")


def test_enfold_reads_a_dataset_written_by_lerobot(tmp_path):
    from enfold.data.dataset_config import config_for_dataset
    from enfold.data.windows import EnfoldWindows
    from enfold.models.config import get_preset

    features = {
        "observation.images.cam": {"dtype": "video", "shape": (48, 64, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (3,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    root = tmp_path / "written"
    written = TheirDataset.create("local/written", fps=10, features=features, root=root, use_videos=True)
    rng = np.random.default_rng(0)
    rows = []
    for episode, (length, task) in enumerate([(12, "open the box"), (9, "close the box")]):
        for t in range(length):
            image = np.zeros((48, 64, 3), np.uint8)
            image[..., episode] = 20 + 15 * t  # brightness says the frame
            frame = {
                "observation.images.cam": image,
                "observation.state": rng.normal(size=3).astype(np.float32),
                "action": rng.normal(size=2).astype(np.float32),
                "task": task,
            }
            written.add_frame(dict(frame))  # (add_frame takes the task out of the dict it is given)
            rows.append(frame)
        written.save_episode()
    written.finalize()

    ours = OurDataset(root)
    assert (ours.num_frames, ours.num_episodes, ours.tasks) == (21, 2, ["open the box", "close the box"])
    assert [(e.start, e.length) for e in ours.episodes] == [(0, 12), (12, 9)]
    ours.check_videos()
    for key in ("observation.state", "action"):
        np.testing.assert_array_equal(ours.columns[key], np.stack([r[key] for r in rows]))
    theirs = TheirDataset("local/written", root=root, video_backend="pyav", return_uint8=True)
    for index in range(ours.num_frames):
        episode = int(ours.episode_of_frame[index])
        t = int(ours.frame_in_episode[index])
        frame = ours.camera_frames("observation.images.cam", episode, [t])[0]
        assert ours.task_of_frame(index) == rows[index]["task"]
        # the same pixels as lerobot decodes, and close to what was recorded (lerobot's encoding is lossy)
        np.testing.assert_array_equal(frame, theirs[index]["observation.images.cam"].permute(1, 2, 0).numpy())
        error = np.abs(frame.astype(int) - rows[index]["observation.images.cam"].astype(int)).mean()
        assert error < 4, (index, error)
    # and it trains: a config from it, and a training window
    config = config_for_dataset(ours, get_preset("tiny"))
    assert [(v.name, v.height, v.width) for v in config.views] == [("cam", 64, 80)]  # 48x64 at height 64: 85.3 -> 80
    window = EnfoldWindows(ours, config)[3]
    assert window["views"]["cam"].shape == (3, 64, 80) and window["instruction"] == "open the box"


@pytest.fixture(scope="module")
def control_dir(tmp_path_factory):
    """A tiny random control export whose stats make unnormalizing and clamping visible."""
    from enfold import Enfold, get_preset
    from enfold.data.stats import Normalizer

    config = get_preset("tiny")
    torch.manual_seed(0)
    directory = tmp_path_factory.mktemp("plugin") / "control"
    Enfold(config, components=("encoder", "action_head")).save_pretrained(directory)
    s, a = config.action_head.state_dim, config.action_head.action_dim
    stats = {
        config.data.state_key: {"mean": np.linspace(-1, 1, s), "std": np.full(s, 2.0)},
        config.data.action_key: {
            "mean": np.linspace(0.1, 0.4, a),
            "std": np.full(a, 0.5),
            "min": np.full(a, -0.2),
            "max": np.full(a, 0.6),
        },
    }
    Normalizer("mean_std", {k: {n: np.asarray(v, np.float32) for n, v in d.items()} for k, d in stats.items()}).save(
        directory / "norm_stats.json"
    )
    return directory


def test_lerobot_policy_plugin_gives_control_policys_actions(control_dir):
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    from enfold.policy import ControlPolicy

    register_third_party_plugins()  # what lerobot's scripts do: imports the installed lerobot_policy_* packages
    from lerobot.configs import PreTrainedConfig

    config = PreTrainedConfig.get_choice_class("enfold")(control_dir=str(control_dir), device="cpu", seed=5)
    policy = get_policy_class("enfold")(config)
    assert type(policy).__name__ == "EnfoldPolicy" and policy.n_action_steps == 8
    preprocessor, postprocessor = make_pre_post_processors(config)

    rng = np.random.default_rng(1)
    scene = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    gripper = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    state = rng.normal(size=4).astype(np.float32)
    task = "push the puck to the goal"
    # LeRobot's batch: images float in [0, 1], channels first; the task string; no batch dimension (added by the
    # preprocessor, as in lerobot's rollout loop)
    observation = {
        "observation.images.scene": torch.from_numpy(scene).permute(2, 0, 1).float() / 255.0,
        "observation.images.gripper": torch.from_numpy(gripper).permute(2, 0, 1).float() / 255.0,
        "observation.state": torch.from_numpy(state),
        "task": task,
    }
    policy.reset()
    actions = [postprocessor(policy.select_action(preprocessor(dict(observation)))) for _ in range(12)]
    assert policy.count_queued_actions() == 4  # the second chunk's 8 actions, 4 of them served

    reference = ControlPolicy.load(control_dir, seed=5)
    native = {"views": {"scene": scene, "gripper": gripper}, "state": state, "instruction": task}
    first, second = reference.infer(native), reference.infer(native)
    expected = np.concatenate([first[:8], second[:4]])
    np.testing.assert_array_equal(torch.cat(actions).numpy(), expected)
    assert expected.min() >= -0.2 and expected.max() <= 0.6  # clamped by the export's bounds
    assert not np.array_equal(first[:4], second[:4])  # the noise stream goes on between chunks
    policy.reset()  # a new episode restarts the stream
    np.testing.assert_array_equal(policy.select_action(preprocessor(dict(observation))).numpy()[0], first[0])
