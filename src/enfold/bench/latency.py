"""`enfold bench latency`: milliseconds per action chunk of a preset's control path and of the generator-in-the-loop
ways of getting actions, side by side in one process, with random weights of the preset's exact sizes.

Paths (each timed from uint8 camera views to an action chunk; per-stage times are kept):

1. ``enfold``: preprocessing, encoder U, action head D with the prefix KV cache (`Enfold.act`).
2. ``enfold-uncached``: the same, every Euler step recomputing the whole head sequence (`sample_uncached`).
3. ``generator-in-the-loop`` (Fast-WAM style): path 1 plus, per chunk, the VAE encoding of the current frame and one
   Cosmos transformer forward over its latent (text and z in the context, block taps returned).
4. ``imagine-then-act``: the future sampled as `Enfold.imagine` does (VAE encode, the generator's Euler sampler over
   the clip, VAE decode), then the action head. A real imagine-then-act policy would also read the imagined frames
   with an inverse-dynamics model; that is not timed (in this baseline's favour).

Also the action head alone, cached against uncached, on a fixed z.

Not timed, identical for every path: the text encoder (it runs once per instruction; random features of the
preset's sizes stand in, `text_tokens` tokens) and model building. A path whose sampler is too slow to run in full
can be timed on `sampler_steps` < the preset's steps: its sampler stage is then scaled by steps / sampler_steps and
the result is marked extrapolated everywhere it appears (table, ratios, JSON).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..models.config import PRESETS, get_preset
from .machine import cpu_name

PATHS: tuple[str, ...] = ("enfold", "enfold-uncached", "generator-in-the-loop", "imagine-then-act")
SLOW_PATHS: tuple[str, ...] = ("generator-in-the-loop", "imagine-then-act")
PATH_DESCRIPTIONS = {
    "enfold": "preprocess + encoder + action head (prefix KV cache)",
    "enfold-uncached": "preprocess + encoder + action head recomputing the whole sequence every Euler step",
    "generator-in-the-loop": "preprocess + encoder + VAE encode of the current frame + 1 generator forward over its "
    "latent + action head (cached)",
    "imagine-then-act": "preprocess + encoder + VAE encode + generator sampler over the clip + VAE decode + action "
    "head (cached)",
}


@dataclass(frozen=True)
class LatencyOptions:
    """What `run_latency` measures. None means: runs_slow = runs, warmup_slow = min(warmup, 1), the preset's steps."""

    preset: str = "tiny"
    device: str = "cpu"
    batch: int = 1
    dtype: str = "fp32"
    runs: int = 20
    runs_slow: int | None = None
    warmup: int = 2
    warmup_slow: int | None = None
    euler_steps: int | None = None
    sampler_steps: int | None = None
    text_tokens: int = 32
    threads: int | None = None
    compile: bool = False
    cuda_graph: bool = False
    paths: tuple[str, ...] = PATHS
    seed: int = 0


@dataclass
class _Stages:
    """Per-stage milliseconds of every timed run of one path."""

    device: torch.device
    times: dict[str, list[float]] = field(default_factory=dict)
    cpu: dict[str, list[float]] = field(default_factory=dict)  # process CPU time of the same stages
    recording: bool = True

    def __call__(self, name: str, fn: Callable[..., Any], *args: Any) -> Any:
        _synchronize(self.device)
        start, cpu_start = time.perf_counter(), time.process_time()
        out = fn(*args)
        _synchronize(self.device)
        if self.recording:
            self.times.setdefault(name, []).append((time.perf_counter() - start) * 1e3)
            self.cpu.setdefault(name, []).append((time.process_time() - cpu_start) * 1e3)
        return out


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _percentiles(values: list[float]) -> dict[str, float]:
    array = np.asarray(values, dtype=np.float64)
    return {
        "p50_ms": float(np.percentile(array, 50)),
        "p90_ms": float(np.percentile(array, 90)),
        "p99_ms": float(np.percentile(array, 99)),
        "mean_ms": float(array.mean()),
        "min_ms": float(array.min()),
    }


@contextlib.contextmanager
def _default_dtype(dtype: torch.dtype) -> Iterator[None]:
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(previous)


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return cpu_name()


def _check(options: LatencyOptions) -> None:
    get_preset(options.preset)
    if options.device not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {options.device!r}")
    if options.device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda: no CUDA device is visible to torch on this machine")
    if options.dtype not in ("fp32", "bf16"):
        raise ValueError(f"dtype must be 'fp32' or 'bf16', got {options.dtype!r}")
    unknown = set(options.paths) - set(PATHS)
    if unknown or not options.paths:
        raise ValueError(f"paths must be among {list(PATHS)}, got {list(options.paths)}")
    for name in ("batch", "runs", "text_tokens"):
        if getattr(options, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(options, name)}")
    if options.runs_slow is not None and options.runs_slow < 1:
        raise ValueError(f"runs_slow must be >= 1, got {options.runs_slow}")
    if options.warmup < 0 or (options.warmup_slow or 0) < 0:
        raise ValueError("warm-up counts must be >= 0")
    for name in ("euler_steps", "sampler_steps", "threads"):
        value = getattr(options, name)
        if value is not None and value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    full = get_preset(options.preset).generator.sampling_steps
    if options.sampler_steps is not None and options.sampler_steps > full:
        raise ValueError(f"sampler_steps {options.sampler_steps} exceeds the preset's {full} sampler steps")


def run_latency(options: LatencyOptions, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Build the preset with random weights in the target dtype, warm up, time every path; a JSON-ready result."""
    _check(options)
    threads = torch.get_num_threads()
    if options.threads:
        torch.set_num_threads(options.threads)
    try:
        return _run(options, log or (lambda _message: None))
    finally:
        torch.set_num_threads(threads)  # the caller's setting, whatever the bench did


def _run(options: LatencyOptions, log: Callable[[str], None]) -> dict[str, Any]:
    from ..models.enfold import CONTROL, Enfold
    from ..models.fast_path import FastControlPath, precision_dtype
    from ..models.text_encoder import TextFeatures
    from ..processor import Processor

    config = get_preset(options.preset)
    device, dtype = torch.device(options.device), precision_dtype(options.dtype)
    slow = [p for p in options.paths if p in SLOW_PATHS]
    components = (*CONTROL, "generator", "vae") if slow else CONTROL
    load_start = os.getloadavg()

    torch.manual_seed(options.seed)
    build_start = time.perf_counter()
    with torch.device(device), _default_dtype(dtype):  # every component is created in the target dtype
        model = Enfold(config, components).eval()
    build_s = time.perf_counter() - build_start
    log(f"built {', '.join(model.components)} in {options.dtype} on {device} in {build_s:.1f} s")

    cached = FastControlPath(
        model, dtype, compile=options.compile, cuda_graph=options.cuda_graph, num_steps=options.euler_steps
    )
    uncached = FastControlPath(  # the baseline gets the same execution options as the cached path
        model,
        dtype,
        compile=options.compile,
        cuda_graph=options.cuda_graph,
        cached=False,
        num_steps=options.euler_steps,
    )
    generator = torch.Generator().manual_seed(options.seed)
    b = options.batch
    views = {
        v.name: torch.randint(0, 256, (b, 3, v.height, v.width), dtype=torch.uint8, generator=generator)
        for v in config.views
    }
    state = torch.randn(b, config.state_input_dim, generator=generator)
    text = TextFeatures(
        pooled=torch.randn(b, config.text.pooled_dim, generator=generator),
        tokens=torch.randn(b, options.text_tokens, config.text.token_dim, generator=generator),
        mask=torch.ones(b, options.text_tokens, dtype=torch.bool),
    ).to(device, dtype)
    noise = cached.noise(b, generator)
    full_steps = config.generator.sampling_steps
    sampler_steps = options.sampler_steps or full_steps

    processor = Processor(config)  # the views to the canvas exactly as ControlPolicy and training make it

    def preprocess(views: dict[str, torch.Tensor]) -> torch.Tensor:
        return processor.canvas(views, device)

    def control(stages: _Stages, path: FastControlPath) -> torch.Tensor:
        canvas = stages("preprocess", preprocess, views)  # host uint8 -> device float canvas in [0, 1]
        z = stages("encoder", path.encode, canvas, text.pooled)
        return stages("action_head", path.chunk, z, state, noise)

    def generator_in_the_loop(stages: _Stages) -> torch.Tensor:
        canvas = stages("preprocess", preprocess, views)
        z = stages("encoder", cached.encode, canvas, text.pooled)
        latent = stages("vae_encode", model.vae.encode, canvas.unsqueeze(2))
        stages("generator_forward", current_frame_forward, model, latent, text, z)
        return stages("action_head", cached.chunk, z, state, noise)

    future_noise: dict[str, torch.Tensor] = {}

    def imagine_then_act(stages: _Stages) -> torch.Tensor:
        canvas = stages("preprocess", preprocess, views)
        z = stages("encoder", cached.encode, canvas, text.pooled)
        condition = stages("vae_encode", model.vae.encode, canvas.unsqueeze(2))
        if "x" not in future_noise:
            future_noise["x"] = future_latent_noise(model, condition, torch.Generator().manual_seed(options.seed))
        future = stages("sampler", sample_future, model, condition, text, z, future_noise["x"], sampler_steps)
        stages("vae_decode", model.vae.decode, torch.cat([condition, future], 2))
        return stages("action_head", cached.chunk, z, state, noise)

    runners: dict[str, Callable[[_Stages], torch.Tensor]] = {
        "enfold": lambda s: control(s, cached),
        "enfold-uncached": lambda s: control(s, uncached),
        "generator-in-the-loop": generator_in_the_loop,
        "imagine-then-act": imagine_then_act,
    }
    with torch.inference_mode():
        z_fixed = cached.encode(preprocess(views), text.pooled)
    head_runners: dict[str, Callable[[_Stages], torch.Tensor]] = {
        "cached": lambda s: s("action_head", cached.chunk, z_fixed, state, noise),
        "uncached": lambda s: s("action_head", uncached.chunk, z_fixed, state, noise),
    }

    stages = {name: _Stages(device) for name in options.paths}
    head_stages = {name: _Stages(device) for name in head_runners}
    fast = [p for p in options.paths if p not in SLOW_PATHS]
    runs_slow = options.runs_slow or options.runs
    warmup_slow = options.warmup_slow if options.warmup_slow is not None else min(options.warmup, 1)
    with torch.inference_mode():
        # fast paths and the head alone interleaved run by run, so a change of load on the machine hits all alike
        fast_runners = [(stages[p], runners[p]) for p in fast] + [
            (head_stages[h], head_runners[h]) for h in head_runners
        ]
        for i in range(options.warmup + options.runs):
            for record, runner in fast_runners:
                record.recording = i >= options.warmup
                runner(record)
        log(f"timed {', '.join(fast)} and the action head alone: {options.runs} runs each")
        for path in slow:
            for i in range(warmup_slow + runs_slow):
                stages[path].recording = i >= warmup_slow
                runners[path](stages[path])
                log(f"{path}: run {i + 1 - warmup_slow} of {runs_slow}" if i >= warmup_slow else f"{path}: warm-up")
    load_end = os.getloadavg()

    scale = full_steps / sampler_steps
    on_cpu = device.type == "cpu"

    def scaled(path: str, per_stage: dict[str, list[float]]) -> dict[str, list[float]]:
        if path == "imagine-then-act" and sampler_steps != full_steps:
            return {**per_stage, "sampler": [t * scale for t in per_stage["sampler"]]}
        return per_stage

    def run_totals(per_stage: dict[str, list[float]]) -> list[float]:
        return [sum(values) for values in zip(*per_stage.values(), strict=True)]

    results: dict[str, Any] = {}
    for path in options.paths:
        per_stage = scaled(path, stages[path].times)
        totals = run_totals(per_stage)
        results[path] = {
            "description": PATH_DESCRIPTIONS[path],
            "runs": len(totals),
            "warmup": warmup_slow if path in SLOW_PATHS else options.warmup,
            **_percentiles(totals),
            "stages_p50_ms": {k: float(np.median(v)) for k, v in per_stage.items()},
            "run_ms": totals,
            "stages_ms": per_stage,
            "extrapolated": None,
        }
        if on_cpu:
            cpu_totals = run_totals(scaled(path, stages[path].cpu))
            results[path] |= {"cpu_p50_ms": float(np.median(cpu_totals)), "cpu_run_ms": cpu_totals}
        if path == "imagine-then-act" and sampler_steps != full_steps:
            measured = float(np.median(stages[path].times["sampler"]))
            results[path]["extrapolated"] = {
                "stage": "sampler",
                "measured_steps": sampler_steps,
                "reported_steps": full_steps,
                "measured_sampler_p50_ms": measured,
                "per_step_p50_ms": measured / sampler_steps,
            }
    head: dict[str, Any] = {
        name: {"runs": options.runs, **_percentiles(s.times["action_head"]), "run_ms": s.times["action_head"]}
        for name, s in head_stages.items()
    }
    head["speedup_p50"] = head["uncached"]["p50_ms"] / head["cached"]["p50_ms"]
    if on_cpu:
        for name, s in head_stages.items():
            head[name]["cpu_p50_ms"] = float(np.median(s.cpu["action_head"]))
        head["speedup_cpu_p50"] = head["uncached"]["cpu_p50_ms"] / head["cached"]["cpu_p50_ms"]

    ratios: dict[str, float] = {}
    cpu_ratios: dict[str, float] = {}
    extrapolated_ratios = []
    if "enfold" in results:
        for path, key in (
            ("enfold-uncached", "enfold_uncached_vs_enfold"),
            ("generator-in-the-loop", "generator_in_the_loop_vs_enfold"),
            ("imagine-then-act", "imagine_then_act_vs_enfold"),
        ):
            if path in results:
                ratios[key] = results[path]["p50_ms"] / results["enfold"]["p50_ms"]
                if on_cpu:
                    cpu_ratios[key] = results[path]["cpu_p50_ms"] / results["enfold"]["cpu_p50_ms"]
                if results[path]["extrapolated"]:
                    extrapolated_ratios.append(key)

    h, w = config.canvas_size
    return {
        "benchmark": "latency",
        "options": asdict(options),
        "preset": config.name,
        "device": str(device),
        "device_name": device_name(device),
        "dtype": options.dtype,
        "batch": b,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "compile": options.compile,
        "cuda_graph": options.cuda_graph,
        "timed": {
            "preprocessing": "included: uint8 views (host) -> device, float in [0, 1], tiled on the canvas",
            "text_encoder": f"not timed (once per instruction); random features, {options.text_tokens} tokens",
            "canvas": [h, w],
            "views": {v.name: [v.height, v.width] for v in config.views},
            "euler_steps": cached.num_steps,
            "action_horizon": config.temporal.action_horizon,
            "sampler_steps": full_steps,
            "sampler_steps_measured": sampler_steps,
            "latent_frames": config.latent_frames,
            "statistic": "p50/p90/p99 over runs of the sum of the stage times of one chunk",
            "cpu_time": "CPU only: process CPU time per chunk (all threads); with 1 thread it is the latency the "
            "chunk would have without other jobs on the machine, with more it is not a latency",
        },
        "paths": results,
        "action_head": head,
        "ratios_p50": ratios,
        **({"ratios_cpu_p50": cpu_ratios} if on_cpu else {}),
        "ratios_extrapolated": extrapolated_ratios,
        "build_s": build_s,
        "parameters": {name: sum(p.numel() for p in getattr(model, name).parameters()) for name in model.components},
        "loadavg_start": list(load_start),
        "loadavg_end": list(load_end),
        "cpu_count": os.cpu_count(),
    }


def current_frame_forward(model: Any, latent: torch.Tensor, text: Any, z: torch.Tensor) -> torch.Tensor:
    """One generator forward over the current frame's latent alone (clean, at the conditioning noise level), as a
    generator-in-the-loop policy runs per chunk to read the video model's features; returns the last tap."""
    sigmas = latent.new_full((latent.shape[0],), model.config.generator.conditioning_sigma)
    frame_sigmas, mask = model.frame_conditioning(sigmas, latent)
    out = model.generator(latent, frame_sigmas, mask, text.tokens, text.mask, z, taps=model.config.teacher_taps)
    return out.taps[-1] if out.taps else out.velocity


def future_latent_noise(model: Any, condition: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """The initial noise of `Enfold.imagine` for the future latent frames (drawn on the CPU, as imagine draws it)."""
    b, c, _, h, w = condition.shape
    return torch.randn((b, c, model.config.latent_frames - 1, h, w), generator=generator).to(condition)


def sample_future(
    model: Any, condition: torch.Tensor, text: Any, z: torch.Tensor, noise: torch.Tensor, num_steps: int
) -> torch.Tensor:
    """`Enfold.imagine`'s sampler from precomputed text features: the future latents (B, C, F', h, w)."""
    from ..models.flow import euler_sample

    def velocity(future: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
        clip = torch.cat([condition, future], 2)
        frame_sigmas, mask = model.frame_conditioning(sigmas, clip)
        return model.generator(clip, frame_sigmas, mask, text.tokens, text.mask, z).velocity[:, :, 1:]

    sigmas = model.generator_schedule.inference_sigmas(num_steps, condition.device)
    return euler_sample(velocity, noise, sigmas)


def format_report(result: dict[str, Any]) -> str:
    """The human-readable table: what was timed, per-path percentiles and stages, the head alone, the ratios."""
    t = result["timed"]
    cpu = "ratios_cpu_p50" in result
    views = ", ".join(f"{k} {h}x{w}" for k, (h, w) in t["views"].items())
    lines = [
        f"enfold bench latency: preset {result['preset']}, {result['device']} ({result['device_name']}), "
        f"dtype {result['dtype']}, batch {result['batch']}, torch {result['torch']}, {result['threads']} threads, "
        f"compile {result['compile']}, cuda_graph {result['cuda_graph']}",
        f"  per action chunk; preprocessing {t['preprocessing']}",
        f"  canvas {t['canvas'][0]}x{t['canvas'][1]} ({views}); action head {t['euler_steps']} Euler steps, horizon "
        f"{t['action_horizon']}; generator sampler {t['sampler_steps']} steps over {t['latent_frames']} latent frames"
        + (
            f" (measured {t['sampler_steps_measured']}, the rest EXTRAPOLATED)"
            if t["sampler_steps_measured"] != t["sampler_steps"]
            else ""
        ),
        f"  text encoder {t['text_encoder']}; build {result['build_s']:.1f} s (not timed); load average "
        f"{result['loadavg_start'][0]:.2f} -> {result['loadavg_end'][0]:.2f} on {result['cpu_count']} CPUs",
        "",
        f"{'path':<24}{'runs':>5}{'p50 ms':>12}{'p90 ms':>12}{'p99 ms':>12}"
        + (f"{'cpu p50 ms':>12}" if cpu else "")
        + "  stages (p50 ms)",
    ]
    for name, path in result["paths"].items():
        stages = ", ".join(f"{k} {v:.1f}" for k, v in path["stages_p50_ms"].items())
        numbers = "".join(
            f"{path[k]:>12.1f}" for k in ("p50_ms", "p90_ms", "p99_ms", *(("cpu_p50_ms",) if cpu else ()))
        )
        lines.append(f"{name:<24}{path['runs']:>5}{numbers}  {stages}")
        if path["extrapolated"]:
            e = path["extrapolated"]
            lines.append(
                f"{'':<24}  EXTRAPOLATED: sampler measured over {e['measured_steps']} of {e['reported_steps']} steps "
                f"({e['per_step_p50_ms']:.1f} ms/step) and scaled x{e['reported_steps'] / e['measured_steps']:.2f}"
            )
    head = result["action_head"]
    lines += [
        "",
        f"action head alone ({t['euler_steps']} Euler steps, fixed z): cached p50 {head['cached']['p50_ms']:.2f} ms, "
        f"uncached p50 {head['uncached']['p50_ms']:.2f} ms, cache speed-up x{head['speedup_p50']:.2f}"
        + (
            f" (CPU time: {head['cached']['cpu_p50_ms']:.2f} vs {head['uncached']['cpu_p50_ms']:.2f} ms, "
            f"x{head['speedup_cpu_p50']:.2f})"
            if cpu
            else ""
        ),
    ]
    labels = {
        "enfold_uncached_vs_enfold": "enfold-uncached / enfold",
        "generator_in_the_loop_vs_enfold": "generator-in-the-loop / enfold (1 vs 3)",
        "imagine_then_act_vs_enfold": "imagine-then-act / enfold (1 vs 4)",
    }
    for key, value in result["ratios_p50"].items():
        mark = "  EXTRAPOLATED" if key in result["ratios_extrapolated"] else ""
        in_cpu = f" (CPU time x{result['ratios_cpu_p50'][key]:.2f})" if cpu else ""
        lines.append(f"ratio p50 {labels[key]}: x{value:.2f}{in_cpu}{mark}")
    if cpu:
        lines.append(f"cpu p50: {t['cpu_time']}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The latency options, shared by `enfold bench latency` and benchmarks/latency.py."""
    parser.add_argument("--preset", default="tiny", choices=list(PRESETS))
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--dtype", default="fp32", choices=["fp32", "bf16"])
    parser.add_argument("--runs", type=int, default=20, help="timed runs of the fast paths and the head alone")
    parser.add_argument("--runs-slow", type=int, help="timed runs of generator-in-the-loop and imagine-then-act")
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs before the fast paths")
    parser.add_argument("--warmup-slow", type=int, help="untimed runs before each slow path (default min(warmup, 1))")
    parser.add_argument("--euler-steps", type=int, help="action head Euler steps (default: the preset's)")
    parser.add_argument(
        "--sampler-steps",
        type=int,
        help="generator sampler steps actually run for imagine-then-act; fewer than the preset's are scaled up and "
        "reported as EXTRAPOLATED",
    )
    parser.add_argument("--text-tokens", type=int, default=32, help="instruction tokens in the generator's context")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the encoder and the action head chunk")
    parser.add_argument("--cuda-graph", action="store_true", help="replay the action head chunk as a CUDA graph")
    parser.add_argument("--paths", nargs="+", default=list(PATHS), choices=list(PATHS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write the result as JSON to this file")


def main(args: argparse.Namespace) -> int:
    """Run, print the table (progress to stderr), write JSON if asked."""
    import sys

    fields = set(LatencyOptions.__dataclass_fields__)
    values = {k: v for k, v in vars(args).items() if k in fields and v is not None}
    values["paths"] = tuple(values.get("paths", PATHS))
    result = run_latency(LatencyOptions(**values), log=lambda m: print(m, file=sys.stderr, flush=True))
    print(format_report(result))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


def add_command(sub: argparse._SubParsersAction) -> None:
    """`enfold bench latency ...`."""
    parser = sub.add_parser("bench", help="benchmarks: latency per action chunk (control path vs generator in loop)")
    parser.add_argument("benchmark", choices=["latency"])
    add_arguments(parser)
    parser.set_defaults(func=main)
