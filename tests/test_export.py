"""`enfold export onnx` (checked here, independently of the export's own check, with onnxruntime on CPU) and the
TensorRT command's error where TensorRT is not installed."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import pytest
import torch

from enfold import Enfold
from enfold.data.stats import Normalizer
from enfold.serve.export import MIN_OPSET, add_command, build_tensorrt, export_onnx

ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")


@pytest.fixture(autouse=True)
def one_thread():
    """Small graphs run faster on one thread on a shared CPU (no OpenMP spinning against other jobs)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _control_export(tmp_path, config):
    torch.manual_seed(0)
    model = Enfold(config, components=("encoder", "action_head")).eval()
    directory = model.save_pretrained(tmp_path / "control")
    s, a = config.action_head.state_dim, config.action_head.action_dim
    stats = {
        "observation.state": {"mean": np.zeros(s), "std": np.ones(s), "min": -np.ones(s), "max": np.ones(s)},
        "action": {"mean": np.zeros(a), "std": np.ones(a), "min": -np.ones(a), "max": np.ones(a)},
    }
    Normalizer("mean_std", {k: {n: v.astype(np.float32) for n, v in d.items()} for k, d in stats.items()}).save(
        directory / "norm_stats.json"
    )
    return model, directory


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_command(parser.add_subparsers(dest="command"))
    return parser.parse_args(argv)


def test_onnx_graphs_give_the_pytorch_chunk(tmp_path, tiny_config):
    model, control = _control_export(tmp_path, tiny_config)
    out = tmp_path / "onnx"
    args = _parse(["export", "onnx", str(control), str(out), "--batch", "2", "--euler-steps", "2"])
    assert args.func(args) == 0
    manifest = json.loads((out / "export.json").read_text())
    assert manifest["batch"] == 2 and manifest["euler_steps"] == 2
    assert {p.name for p in out.iterdir()} >= {"encoder.onnx", "action_head.onnx", "config.json", "norm_stats.json"}
    for name in ("encoder.onnx", "action_head.onnx"):
        opsets = [o.version for o in onnx.load(str(out / name)).opset_import if o.domain in ("", "ai.onnx")]
        assert max(opsets) >= MIN_OPSET

    # fresh inputs: uint8 views tiled as the model tiles them, random pooled text features and state
    g = torch.Generator().manual_seed(3)
    views = {
        v.name: torch.randint(0, 256, (2, 3, v.height, v.width), dtype=torch.uint8, generator=g)
        for v in tiny_config.views
    }
    canvas = model.canvas(views)
    pooled = torch.randn(2, tiny_config.text.pooled_dim, generator=g)
    horizon = tiny_config.temporal.action_horizon
    state, noise = torch.randn(2, 4, generator=g), torch.randn(2, horizon, 4, generator=g)
    with torch.no_grad():
        z = model.encoder(canvas, pooled).z
        expected = model.action_head.sample(z, state, 2, noise=noise)

    encoder = ort.InferenceSession(str(out / "encoder.onnx"), providers=["CPUExecutionProvider"])
    head = ort.InferenceSession(str(out / "action_head.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in head.get_inputs()] == ["z", "state", "noise"]
    (z_onnx,) = encoder.run(None, {"canvas": canvas.numpy(), "text_pooled": pooled.numpy()})
    assert np.abs(z_onnx - z.numpy()).max() < 1e-4
    (chunk,) = head.run(None, {"z": z_onnx, "state": state.numpy(), "noise": noise.numpy()})
    assert chunk.shape == (2, horizon, 4)
    assert np.abs(chunk - expected.numpy()).max() < 1e-4
    # the graph really reads its inputs: other noise, other chunk
    (other,) = head.run(None, {"z": z_onnx, "state": state.numpy(), "noise": noise.numpy() + 1.0})
    assert np.abs(other - chunk).max() > 1e-2


def test_onnx_export_refuses_what_it_cannot_do(tmp_path):
    with pytest.raises(ValueError, match="opset >= 17"):
        export_onnx(tmp_path, tmp_path / "out", opset=16)
    with pytest.raises(FileNotFoundError, match=r"model\.safetensors"):
        export_onnx(tmp_path / "missing", tmp_path / "out")
    args = _parse(["export", "onnx", str(tmp_path)])
    with pytest.raises(ValueError, match="OUT_DIR is missing"):
        args.func(args)


def test_tensorrt_without_tensorrt_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorrt", None)  # import tensorrt raises ImportError, whatever is installed
    with pytest.raises(RuntimeError, match="needs NVIDIA TensorRT"):
        build_tensorrt(tmp_path)
    args = _parse(["export", "tensorrt", str(tmp_path)])
    with pytest.raises(RuntimeError, match="not importable here"):
        args.func(args)
