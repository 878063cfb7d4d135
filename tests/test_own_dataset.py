"""Bring your own LeRobot dataset: `enfold config init` -> `train --config` -> the control export -> `enfold serve`,
on a dataset whose names, cameras and sizes are none of the presets' (one 480x640 camera `image`, `state`/`actions`
of 34 values), and the one-line errors of bad configs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from enfold.cli import build_parser, main
from enfold.data.lerobot import LeRobotDataset, LeRobotWriter
from enfold.models.config import EnfoldConfig
from enfold.policy import ControlPolicy
from enfold.processor import crop_box, fit_frames
from enfold.serve.server import server_from_args

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

DIM = 34
TASK = "fold the towel"
FEATURES = {
    "image": {"dtype": "video", "shape": [480, 640, 3], "names": ["height", "width", "channels"]},
    "state": {"dtype": "float32", "shape": [DIM], "names": None},
    "actions": {"dtype": "float32", "shape": [DIM], "names": None},
}


def write_own_dataset(root, lengths=(20, 24), fps=15, task=TASK, seed=0, offset=0.0):
    rng = np.random.default_rng(seed)
    with LeRobotWriter(root, fps=fps, features=FEATURES, robot_type="towel-bot", crf=30, pix_fmt="yuv420p") as w:
        for length in lengths:
            image = np.zeros((length, 480, 640, 3), np.uint8)
            image[..., 0] = np.linspace(20, 230, length, dtype=np.uint8)[:, None, None]  # brightness: the frame
            image[:, :, :20] = 255  # a stripe that the centre crop cuts away
            w.add_episode(
                {
                    "image": image,
                    "state": (rng.normal(size=(length, DIM)) + offset).astype(np.float32),
                    "actions": (rng.normal(size=(length, DIM)) * (1 + offset)).astype(np.float32),
                },
                task,
            )
        w.finalize()
    return root


@pytest.fixture(scope="module")
def own_dataset(tmp_path_factory):
    return write_own_dataset(tmp_path_factory.mktemp("own") / "towels")


@pytest.fixture(scope="module")
def own_config(own_dataset, tmp_path_factory):
    path = tmp_path_factory.mktemp("config") / "towels.json"
    assert main(["config", "init", "--dataset", str(own_dataset), "--preset", "tiny", "--output", str(path)]) == 0
    return path


def test_config_init_reads_the_datasets_own_names(own_config, capsys):
    config = EnfoldConfig.load(own_config)
    # 480x640 at the tiny preset's height 64: 85.3 px wide, rounded to the canvas unit 16 -> 80
    assert [(v.name, v.height, v.width, v.top, v.left) for v in config.views] == [("image", 64, 80, 0, 0)]
    assert config.data.image_key("image") == "image" and config.data.image_fit == "crop"
    assert (config.data.state_key, config.data.action_key) == ("state", "actions")
    assert (config.action_head.state_dim, config.action_head.action_dim) == (DIM, DIM)
    assert (config.data.fps, config.data.instruction) == (15, TASK)
    # everything else is the preset's, in the format `enfold presets NAME` prints
    assert config.encoder == EnfoldConfig.load(own_config).encoder
    assert main(["presets", "tiny"]) == 0
    preset = json.loads(capsys.readouterr().out)
    assert set(preset) == set(json.loads(own_config.read_text()))
    assert preset["encoder"] == json.loads(own_config.read_text())["encoder"]


def test_crop_keeps_the_views_aspect():
    assert crop_box(480, 640, 64, 80) == (0, 20, 480, 600)
    assert crop_box(640, 480, 64, 64) == (80, 0, 480, 480)
    frames = np.zeros((1, 480, 640, 3), np.uint8)
    frames[:, :, :20] = 255  # cut away by the crop, kept (squeezed) by the resize
    assert fit_frames(frames, 64, 80, "crop").max() == 0
    assert fit_frames(frames, 64, 80, "resize")[0, :, 0].min() == 255


def test_own_dataset_trains_exports_and_serves(own_dataset, own_config, tmp_path):
    run = tmp_path / "run"
    args = ["train", "--config", str(own_config), "--dataset", str(own_dataset), "--output", str(run)]
    args += ["--steps", "2", "--batch-size", "2", "--warmup-steps", "1", "--frame-cache", str(tmp_path / "frames")]
    assert main(args) == 0
    policy = ControlPolicy.load(run / "control")
    assert policy.view_shapes == {"image": (64, 80)} and policy.state_dim == DIM
    observation = {"views": {"image": np.full((64, 80, 3), 90, np.uint8)}, "state": np.zeros(DIM, np.float32)}
    policy.reseed(3)
    chunk = policy.infer(observation)  # no instruction: the config's (the dataset's one task)
    policy.reseed(3)
    np.testing.assert_array_equal(chunk, policy.infer({**observation, "instruction": TASK}))
    assert chunk.shape == (policy.horizon, DIM)

    server = server_from_args(build_parser().parse_args(["serve", str(run / "control"), "--port", "0"]))
    with server.start():
        client = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        assert client.get_server_metadata()["views"] == {"image": [64, 80, 3]}
        assert client.get_server_metadata()["image_fit"] == "crop"
        request = {"observation/image": observation["views"]["image"], "observation/state": np.zeros(DIM)}
        reply = client.infer({**request, "prompt": TASK, "seed": 3})
        # a raw camera frame, as the robot sends it: fitted by the server as training fitted the dataset's frames
        camera = LeRobotDataset(own_dataset).camera_frames("image", 0, [7])[0]
        raw = client.infer({**request, "observation/image": camera, "prompt": TASK, "seed": 3})
    np.testing.assert_allclose(reply["actions"], chunk, atol=1e-6)
    policy.reseed(3)
    fitted = fit_frames(camera[None], 64, 80, "crop")[0]
    np.testing.assert_allclose(raw["actions"], policy.infer({**observation, "views": {"image": fitted}}), atol=1e-6)


def test_bad_configs_are_one_line_errors(own_dataset, own_config, tmp_path, capsys):
    from conftest import write_synthetic_dataset

    tiny = tmp_path / "tiny"
    write_synthetic_dataset(tiny, lengths=(20,))
    base = ["train", "--config", str(own_config), "--output", str(tmp_path / "r"), "--steps", "1"]
    bad_file = tmp_path / "bad.json"
    bad_file.write_text(own_config.read_text().replace('"hidden_size"', '"hiden_size"', 1))
    wrong_type = tmp_path / "wrong.json"
    wrong_type.write_text(own_config.read_text().replace('"num_heads": 4', '"num_heads": "four"', 1))
    cases = [
        ([*base, "--dataset", str(own_dataset), "--set", "encoder.hiden_size=8"], "did you mean encoder.hidden_size"),
        ([*base, "--dataset", str(own_dataset), "--set", "encoder.num_layers=two"], "'encoder.num_layers' takes int"),
        ([*base, "--dataset", str(own_dataset), "--set", "encoder.num_layers=2"], "encoder.tap_layers [0, 1, 2, 3]"),
        (["info", "--config", str(bad_file)], "unknown config key 'encoder.hiden_size'; did you mean encoder.hidden"),
        (["info", "--config", str(wrong_type)], "config key 'encoder.num_heads' takes int, got 'four'"),
        # a dataset without the configured camera, state and action
        ([*base, "--dataset", str(tiny)], "needs features ['state', 'actions', 'image'] that the dataset lacks"),
        (["config", "init", "--dataset", str(own_dataset), "--output", str(own_config)], "already exists"),
        (
            ["config", "init", "--dataset", str(tiny), "--output", str(tmp_path / "c.json"), "--state-key", "nope"],
            "--state-key 'nope': not a numeric vector feature",
        ),
    ]
    for argv, expected in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert expected in err and err.count("\n") == 1 and "Traceback" not in err, (argv, err)


def test_another_frame_rate_is_refused(own_config, tmp_path, capsys):
    other = write_own_dataset(tmp_path / "fast", lengths=(20,), fps=30)
    argv = ["train", "--config", str(own_config), "--dataset", str(other), "--output", str(tmp_path / "r")]
    assert main(argv) == 2
    assert "30 fps; config 'tiny-towels' is for data.fps 15" in capsys.readouterr().err
    assert LeRobotDataset(other).fps == 30


def test_several_datasets_train_together_with_combined_stats(own_dataset, own_config, tmp_path, capsys):
    """Two recording days under one config: every window of both is trained on, and the normalization saved with
    the checkpoint and the control export is that of both datasets together (not of either)."""
    from enfold.data.stats import Normalizer

    second = write_own_dataset(tmp_path / "day2", lengths=(16, 18), seed=1, offset=3.0)
    run = tmp_path / "run"
    argv = ["train", "--config", str(own_config), "--dataset", str(own_dataset), str(second), "--output", str(run)]
    assert main([*argv, "--steps", "2", "--batch-size", "2", "--warmup-steps", "1"]) == 0
    datasets = [LeRobotDataset(own_dataset), LeRobotDataset(second)]
    for key in ("state", "actions"):
        both = np.concatenate([d.columns[key] for d in datasets]).astype(np.float64)
        for saved in (run / "control" / "norm_stats.json", run / "checkpoints" / "step-000002" / "norm_stats.json"):
            stats = Normalizer.load(saved).stats[key]
            np.testing.assert_allclose(stats["mean"], both.mean(0), atol=1e-5)
            np.testing.assert_allclose(stats["std"], both.std(0), atol=1e-5)
            np.testing.assert_array_equal(stats["min"], both.min(0).astype(np.float32))
            np.testing.assert_array_equal(stats["max"], both.max(0).astype(np.float32))
        assert not np.allclose(both.mean(0), datasets[0].columns[key].mean(0), atol=0.1)
    recorded = json.loads((run / "run_config.json").read_text())["train"]["dataset"]
    assert recorded == [str(own_dataset), str(second)]
    # the run's windows are both datasets' (44 + 34), each window once per epoch
    head = ["train", "--config", str(own_config), "--dataset"]
    capsys.readouterr()
    assert main([*head, str(own_dataset), str(second), "--output", str(tmp_path / "r2"), "--batch-size", "80"]) == 2
    assert "78 windows cannot fill one batch of 80" in capsys.readouterr().err
    # every dataset is checked against the config, and named
    from conftest import write_synthetic_dataset

    write_synthetic_dataset(tmp_path / "tiny", lengths=(20,))
    for extra, expected in (
        ([str(tmp_path / "tiny")], f"{tmp_path / 'tiny'}: config 'tiny-towels' needs features"),
        ([str(write_own_dataset(tmp_path / "fast", lengths=(20,), fps=30))], "30 fps"),
        ([str(own_dataset)], "--dataset names a dataset twice"),
    ):
        assert main([*head, str(own_dataset), *extra, "--output", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err
        assert expected in err and err.count("\n") == 1, err


def test_cache_and_train_vae_take_the_config_file(own_dataset, own_config, tmp_path):
    """The other commands that build a model read the same file: the VAE stage trains on the config's 64x80 canvas,
    and the latent cache holds latents of that canvas, which training then reads."""
    vae = tmp_path / "vae"
    argv = ["train-vae", "--config", str(own_config), "--dataset", str(own_dataset), "--output", str(vae)]
    assert main([*argv, "--image-steps", "2", "--image-batch-size", "2", "--steps", "0"]) == 0
    cache = tmp_path / "cache"
    argv = ["cache", "--config", str(own_config), "--dataset", str(own_dataset), "--output", str(cache)]
    assert main([*argv, "--vae", str(vae), "--set", "training.random_shift=0"]) == 0
    manifest = json.loads(next((cache / "latents").glob("*.json")).read_text())
    assert manifest["latent_shape"][-2:] == [64 // 8, 80 // 8]
    run = tmp_path / "run"
    argv = ["train", "--config", str(own_config), "--dataset", str(own_dataset), "--output", str(run)]
    argv += ["--vae", str(vae), "--latent-cache", str(cache / "latents")]
    argv += ["--steps", "1", "--batch-size", "2", "--warmup-steps", "1"]
    assert main(argv) == 0
