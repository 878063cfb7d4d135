"""Fast control path options (same chunk as `act`, cached head = uncached head) and `enfold bench latency`."""

from __future__ import annotations

import argparse
import copy
import json

import numpy as np
import pytest
import torch

from enfold import Enfold, get_preset
from enfold.bench.latency import (
    PATHS,
    LatencyOptions,
    add_command,
    format_report,
    future_latent_noise,
    run_latency,
    sample_future,
)
from enfold.models.action_head import ActionHead
from enfold.models.config import ActionHeadConfig
from enfold.models.fast_path import FastControlPath
from enfold.models.text_encoder import TextFeatures


@pytest.fixture(autouse=True)
def one_thread():
    """Small graphs run faster on one thread on a shared CPU (no OpenMP spinning against other jobs)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _observation(config, batch: int = 2, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    views = {
        v.name: torch.randint(0, 256, (batch, 3, v.height, v.width), dtype=torch.uint8, generator=g)
        for v in config.views
    }
    return {"views": views, "state": torch.randn(batch, config.action_head.state_dim, generator=g)}


def test_cached_action_head_gives_the_chunk_of_the_uncached_one():
    torch.manual_seed(0)
    head = ActionHead(
        ActionHeadConfig(num_layers=3, hidden_size=32, num_heads=4, time_embed_dim=16, action_dim=3, state_dim=2),
        z_dim=8,
        horizon=6,
    ).eval()
    z, state, noise = torch.randn(2, 7, 8), torch.randn(2, 2), torch.randn(2, 6, 3)
    for steps in (1, 10):
        cached = head.sample(z, state, steps, noise=noise)
        uncached = head.sample_uncached(z, state, steps, noise=noise)
        assert torch.allclose(cached, uncached, atol=1e-5), (steps, (cached - uncached).abs().max())
    # the reference is not trivially equal: the prefix does read z, and the uncached pass does mask the prefix
    other = head.sample_uncached(z + 1.0, state, 10, noise=noise)
    assert not torch.allclose(other, uncached, atol=1e-3)


def test_fast_control_path_is_act_in_fp32_close_in_bf16_and_traces_as_one_graph(tiny_config, text_encoder):
    torch.manual_seed(0)
    model = Enfold(tiny_config, components=("encoder", "action_head"), text_encoder=text_encoder).eval()
    observation, noise = _observation(tiny_config), torch.randn(2, tiny_config.temporal.action_horizon, 4)
    expected = model.act(observation, "open the drawer", noise=noise)

    fast = FastControlPath(copy.deepcopy(model))
    assert torch.equal(fast.act(observation, "open the drawer", noise=noise), expected)
    uncached = FastControlPath(copy.deepcopy(model), cached=False)
    assert torch.allclose(uncached.act(observation, "open the drawer", noise=noise), expected, atol=1e-5)

    bf16 = FastControlPath(copy.deepcopy(model), dtype="bf16")
    assert next(bf16.model.encoder.parameters()).dtype == torch.bfloat16
    chunk = bf16.act(observation, "open the drawer", noise=noise)
    assert chunk.dtype == torch.float32
    assert (chunk - expected).abs().max() < 0.05 * expected.abs().max()

    # fullgraph=True: torch.compile fails on any graph break (eager backend: tracing only, no C++ build in a test)
    compiled = FastControlPath(copy.deepcopy(model), compile=True, compile_backend="eager")
    assert torch.allclose(compiled.act(observation, "open the drawer", noise=noise), expected, atol=1e-6)


def test_cuda_graph_and_precision_options_are_checked(tiny_config):
    model = Enfold(tiny_config, components=("encoder", "action_head"))
    with pytest.raises(ValueError, match="CUDA device"):
        FastControlPath(model, cuda_graph=True)
    with pytest.raises(ValueError, match="fp16"):
        FastControlPath(model, dtype="fp16")


def test_timed_sampler_is_enfold_imagine(tiny_config):
    torch.manual_seed(0)
    model = Enfold(tiny_config, components=("encoder", "action_head", "generator", "vae")).eval()
    g = torch.Generator().manual_seed(1)
    text = TextFeatures(
        torch.randn(1, tiny_config.text.pooled_dim, generator=g),
        torch.randn(1, 5, tiny_config.text.token_dim, generator=g),
        torch.ones(1, 5, dtype=torch.bool),
    )

    class FixedText:  # stands in for the text encoder: imagine and the bench see the same features
        def encode(self, texts):
            return text

    model.text_encoder = FixedText()
    observation = _observation(tiny_config, batch=1)
    video = model.imagine(observation, "open the drawer", num_steps=3, generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        canvas = model.canvas(observation["views"])
        z = model.encoder(canvas, text.pooled).z
        condition = model.vae.encode(canvas.unsqueeze(2))
        noise = future_latent_noise(model, condition, torch.Generator().manual_seed(7))
        future = sample_future(model, condition, text, z, noise, 3)
        ours = model.vae.decode(torch.cat([condition, future], 2))
    assert torch.allclose(ours, video, atol=1e-5)


def test_bench_latency_on_tiny_reports_four_consistent_paths(tmp_path):
    parser = argparse.ArgumentParser()
    add_command(parser.add_subparsers(dest="command"))
    out = tmp_path / "latency.json"
    threads_before = torch.get_num_threads()
    argv = "bench latency --preset tiny --runs 2 --runs-slow 2 --warmup 0 --warmup-slow 0 --threads 1 --json"
    args = parser.parse_args([*argv.split(), str(out)])
    assert args.func(args) == 0
    result = json.loads(out.read_text())
    assert tuple(result["paths"]) == PATHS
    assert result["dtype"] == "fp32" and result["preset"] == "tiny" and result["threads"] == 1
    assert torch.get_num_threads() == threads_before  # the bench restores the caller's thread count
    tiny = get_preset("tiny")
    assert result["timed"]["euler_steps"] == tiny.action_head.sampling_steps == 3
    assert result["timed"]["sampler_steps"] == tiny.generator.sampling_steps == 10
    expected_stages = {
        "enfold": ["preprocess", "encoder", "action_head"],
        "enfold-uncached": ["preprocess", "encoder", "action_head"],
        "generator-in-the-loop": ["preprocess", "encoder", "vae_encode", "generator_forward", "action_head"],
        "imagine-then-act": ["preprocess", "encoder", "vae_encode", "sampler", "vae_decode", "action_head"],
    }
    for name, path in result["paths"].items():
        assert path["runs"] == 2 and len(path["run_ms"]) == 2
        assert list(path["stages_ms"]) == expected_stages[name]
        assert all(t > 0 for times in path["stages_ms"].values() for t in times)
        per_run = [sum(times) for times in zip(*path["stages_ms"].values(), strict=True)]
        assert np.allclose(per_run, path["run_ms"])
        assert np.isclose(path["p50_ms"], np.median(path["run_ms"]))
        assert path["p50_ms"] <= path["p90_ms"] <= path["p99_ms"] <= max(path["run_ms"]) + 1e-9
        assert path["extrapolated"] is None
        assert len(path["cpu_run_ms"]) == 2 and np.isclose(path["cpu_p50_ms"], np.median(path["cpu_run_ms"]))
    base = result["paths"]["enfold"]["p50_ms"]
    assert np.isclose(
        result["ratios_p50"]["generator_in_the_loop_vs_enfold"],
        result["paths"]["generator-in-the-loop"]["p50_ms"] / base,
    )
    assert np.isclose(
        result["ratios_p50"]["imagine_then_act_vs_enfold"], result["paths"]["imagine-then-act"]["p50_ms"] / base
    )
    head = result["action_head"]
    assert np.isclose(head["speedup_p50"], head["uncached"]["p50_ms"] / head["cached"]["p50_ms"])
    assert set(result["ratios_cpu_p50"]) == set(result["ratios_p50"])
    assert result["ratios_extrapolated"] == []
    assert "1 vs 3" in format_report(result) and "EXTRAPOLATED" not in format_report(result)


def test_fewer_sampler_steps_are_scaled_and_labelled_extrapolated():
    result = run_latency(
        LatencyOptions(
            preset="tiny",
            runs=1,
            warmup=0,
            warmup_slow=0,
            sampler_steps=2,
            threads=1,
            paths=("enfold", "imagine-then-act"),
        )
    )
    path = result["paths"]["imagine-then-act"]
    info = path["extrapolated"]
    assert info["measured_steps"] == 2 and info["reported_steps"] == get_preset("tiny").generator.sampling_steps == 10
    assert np.isclose(path["stages_ms"]["sampler"][0], info["measured_sampler_p50_ms"] * 5)
    assert result["ratios_extrapolated"] == ["imagine_then_act_vs_enfold"]
    report = format_report(result)
    assert "EXTRAPOLATED" in report and "2 of 10 steps" in report


def test_bench_options_are_checked():
    with pytest.raises(ValueError, match="sampler_steps 11 exceeds"):
        run_latency(LatencyOptions(sampler_steps=11))
    with pytest.raises(ValueError, match="paths"):
        run_latency(LatencyOptions(paths=("fast-wam",)))
    with pytest.raises(ValueError, match="unknown preset"):
        run_latency(LatencyOptions(preset="huge"))
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="no CUDA device"):
            run_latency(LatencyOptions(device="cuda"))
