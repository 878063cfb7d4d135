"""`enfold export onnx CKPT OUT_DIR` and `enfold export tensorrt SOURCE [OUT_DIR]`: the control path as ONNX graphs
(and TensorRT engines built from them), checked against PyTorch with onnxruntime before anything is reported done.

Two graphs of fixed batch, float32:

- ``encoder.onnx``: ``canvas`` (B, 3, H, W) in [0, 1] (the views tiled on the preset's canvas, see config.json
  ``views``; the ImageNet normalization is inside the graph) and ``text_pooled`` (B, pooled_dim) -> ``z``.
- ``action_head.onnx``: ``z``, ``state`` (B, state_dim x temporal.state_history: the normalized states of this call and
  the calls before it, oldest first, as `ControlPolicy` gives them; norm_stats.json) and ``noise``
  (B, horizon, action_dim) ~ N(0, I) times config.json's ``action_head.noise_scale`` -> ``actions`` (B, horizon,
  action_dim) in the normalized action space: the prefix context computed once and the Euler loop unrolled
  (`euler_steps` steps, sigmas baked in).

The text encoder stays in PyTorch (`enfold.models.text_encoder`, named by config.json ``text``): it runs once per
instruction, and its pooled output is what ``text_pooled`` takes. config.json and norm_stats.json are copied next to
the graphs, and export.json records shapes, opset, steps and the measured ONNX-vs-PyTorch differences.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path
from typing import Any

import torch
from torch import nn

MIN_OPSET = 17
ENCODER_FILE = "encoder.onnx"
ACTION_HEAD_FILE = "action_head.onnx"
MANIFEST_FILE = "export.json"
EXTERNAL_DATA_BYTES = 1 << 30  # graphs with more weights keep them in a .data file (protobuf's 2 GiB limit)
GRAPH_FILES = {"encoder": ENCODER_FILE, "action_head": ACTION_HEAD_FILE}


class EncoderGraph(nn.Module):
    """The encoder as ONNX sees it: (canvas, pooled instruction features) -> z."""

    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, canvas: torch.Tensor, text_pooled: torch.Tensor) -> torch.Tensor:
        return self.encoder(canvas, text_pooled).z


class ActionHeadGraph(nn.Module):
    """The action head's whole chunk, (z, state, noise) -> actions: the context once, then `num_steps` Euler steps
    with the schedule's sigmas as constants (what `ActionHead.sample` computes for the same noise)."""

    def __init__(self, head: nn.Module, num_steps: int) -> None:
        super().__init__()
        self.head = head
        self.num_steps = num_steps
        self.register_buffer("sigmas", head.schedule.inference_sigmas(num_steps), persistent=False)

    def forward(self, z: torch.Tensor, state: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        context = self.head.context(z, state)
        x = noise.float()
        for i in range(self.num_steps):
            sigma = self.sigmas[i].expand(x.shape[0])
            x = x + (self.sigmas[i + 1] - self.sigmas[i]) * self.head.velocity(x, sigma, context).float()
        return x


def _require_onnx() -> tuple[Any, Any]:
    try:
        import onnx
        import onnxruntime
    except ImportError as err:
        raise RuntimeError(
            f"ONNX export needs onnx, onnxscript and onnxruntime ({err.name} is missing): pip install 'enfold[export]'"
        ) from err
    return onnx, onnxruntime


def _export_graph(module: nn.Module, args: tuple[torch.Tensor, ...], path: Path, names: dict, opset: int) -> int:
    """torch.onnx (torch.export based) to `path`; returns the opset the file declares."""
    onnx, _ = _require_onnx()
    weight_bytes = sum(p.numel() * p.element_size() for p in module.parameters())
    torch.onnx.export(
        module,
        args,
        str(path),
        input_names=names["inputs"],
        output_names=names["outputs"],
        opset_version=opset,
        external_data=weight_bytes > EXTERNAL_DATA_BYTES,
        verbose=False,
    )
    model = onnx.load(str(path), load_external_data=False)
    return max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))


def _session(path: Path) -> Any:
    _, ort = _require_onnx()
    options = ort.SessionOptions()
    options.log_severity_level = 3
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def _max_error(ours: Any, reference: torch.Tensor) -> float:
    return float((torch.from_numpy(ours) - reference.detach().float().cpu()).abs().max())


def export_onnx(
    checkpoint: str | Path,
    output: str | Path,
    batch: int = 1,
    opset: int = MIN_OPSET,
    euler_steps: int | None = None,
    atol: float = 1e-3,
    seed: int = 0,
) -> dict[str, Any]:
    """Export the encoder and the action head of `checkpoint` to `output`, verify with onnxruntime (CPU) on fresh
    random inputs against PyTorch, fail if any output differs by more than `atol`; returns the manifest."""
    from ..models.enfold import CONFIG_NAME, CONTROL, Enfold
    from ..processor import Processor

    _require_onnx()
    if opset < MIN_OPSET:
        raise ValueError(f"--opset {opset}: the graphs need opset >= {MIN_OPSET} (LayerNormalization)")
    if batch < 1:
        raise ValueError(f"--batch must be >= 1, got {batch}")
    checkpoint, output = Path(checkpoint), Path(output)
    model = Enfold.from_pretrained(checkpoint, components=CONTROL).float().eval()
    config = model.config
    steps = euler_steps or config.action_head.sampling_steps
    if steps < 1:
        raise ValueError(f"--euler-steps must be >= 1, got {steps}")
    output.mkdir(parents=True, exist_ok=True)
    head = config.action_head
    h, w = config.canvas_size

    processor = Processor(config)

    def inputs(generator: torch.Generator) -> dict[str, torch.Tensor]:
        # the canvas as every consumer makes it: uint8 views through enfold.processor (what the graph will be fed)
        views = {
            v.name: torch.randint(0, 256, (batch, 3, v.height, v.width), dtype=torch.uint8, generator=generator)
            for v in config.views
        }
        return {
            "canvas": processor.canvas(views),
            "text_pooled": torch.randn(batch, config.text.pooled_dim, generator=generator),
            "state": torch.randn(batch, config.state_input_dim, generator=generator),
            "noise": torch.randn(batch, config.temporal.action_horizon, head.action_dim, generator=generator),
        }

    encoder, action_head = EncoderGraph(model.encoder).eval(), ActionHeadGraph(model.action_head, steps).eval()
    example = inputs(torch.Generator().manual_seed(seed))
    started = time.perf_counter()
    with torch.no_grad():
        z_example = encoder(example["canvas"], example["text_pooled"])
        opsets = {
            "encoder": _export_graph(
                encoder,
                (example["canvas"], example["text_pooled"]),
                output / ENCODER_FILE,
                {"inputs": ["canvas", "text_pooled"], "outputs": ["z"]},
                opset,
            ),
            "action_head": _export_graph(
                action_head,
                (z_example, example["state"], example["noise"]),
                output / ACTION_HEAD_FILE,
                {"inputs": ["z", "state", "noise"], "outputs": ["actions"]},
                opset,
            ),
        }
    export_s = time.perf_counter() - started
    low = {k: v for k, v in opsets.items() if v < MIN_OPSET}
    if low:
        raise RuntimeError(f"exported graphs declare opset {low}, below the required {MIN_OPSET}")

    # verification on inputs the export never saw
    check = inputs(torch.Generator().manual_seed(seed + 1))
    with torch.no_grad():
        z_ref = encoder(check["canvas"], check["text_pooled"])
        actions_ref = action_head(z_ref, check["state"], check["noise"])
        act_ref = model.action_head.sample(z_ref, check["state"], steps, noise=check["noise"])
    encoder_session, head_session = _session(output / ENCODER_FILE), _session(output / ACTION_HEAD_FILE)
    (z_onnx,) = encoder_session.run(None, {k: check[k].numpy() for k in ("canvas", "text_pooled")})
    head_feed = {"z": z_ref.numpy(), "state": check["state"].numpy(), "noise": check["noise"].numpy()}
    (actions_onnx,) = head_session.run(None, head_feed)
    (chained,) = head_session.run(None, {**head_feed, "z": z_onnx})
    errors = {
        "encoder_z": _max_error(z_onnx, z_ref),
        "action_head_actions": _max_error(actions_onnx, actions_ref),
        "chained_vs_action_head_sample": _max_error(chained, act_ref),
    }
    bad = {k: v for k, v in errors.items() if not v <= atol}  # NaN fails too
    if bad:
        raise RuntimeError(f"ONNX outputs differ from PyTorch by more than atol={atol}: {bad} (export in {output})")

    shutil.copyfile(checkpoint / CONFIG_NAME, output / CONFIG_NAME)
    stats = checkpoint / "norm_stats.json"
    if stats.is_file():
        shutil.copyfile(stats, output / stats.name)
    import onnxruntime

    manifest = {
        "format": "enfold-onnx-1",
        "source": str(checkpoint),
        "preset": config.name,
        "batch": batch,
        "opset": opsets,
        "euler_steps": steps,
        "sigmas": [float(s) for s in action_head.sigmas],
        "noise": f"N(0, I) times {config.action_head.noise_scale} (action_head.noise_scale), as ControlPolicy draws it",
        "graphs": {
            "encoder": {
                "file": ENCODER_FILE,
                "inputs": {"canvas": [batch, 3, h, w], "text_pooled": [batch, config.text.pooled_dim]},
                "outputs": {"z": list(z_ref.shape)},
            },
            "action_head": {
                "file": ACTION_HEAD_FILE,
                "inputs": {
                    "z": list(z_ref.shape),
                    "state": list(check["state"].shape),
                    "noise": list(check["noise"].shape),
                },
                "outputs": {"actions": list(actions_ref.shape)},
            },
        },
        "dtype": "float32",
        "canvas": {"views": [vars(v) for v in config.views], "range": "[0, 1], channels first"},
        "preprocessing": {**processor.describe(), "code": "enfold.processor.Processor (as ControlPolicy runs it)"},
        "text_encoder": f"not exported: run {config.text.source!r} in PyTorch (enfold.models.text_encoder) once per "
        "instruction and feed its pooled output as text_pooled",
        "state": f"normalized with norm_stats.json ({config.data.state_key}), as ControlPolicy does"
        + (f"; {config.temporal.state_history} states, oldest first" if config.temporal.state_history > 1 else ""),
        "actions": f"normalized action space: unnormalize with norm_stats.json ({config.data.action_key}) and clamp to "
        "its min/max (Processor.actions)",
        "verification": {
            "atol": atol,
            "max_abs_error": errors,
            "runtime": f"onnxruntime {onnxruntime.__version__} CPU",
        },
        "export_s": export_s,
        "torch": torch.__version__,
    }
    (output / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def build_tensorrt(
    source: str | Path,
    output: str | Path | None = None,
    precision: str = "fp16",
    workspace_gb: float = 8.0,
    batch: int = 1,
    opset: int = MIN_OPSET,
) -> dict[str, Any]:
    """TensorRT engines (`encoder.plan`, `action_head.plan`) from an ONNX export directory, or from a checkpoint
    (exported to ONNX in `output` first). Needs the `tensorrt` package and a CUDA GPU; says so otherwise."""
    try:
        import tensorrt as trt
    except ImportError as err:
        raise RuntimeError(
            "enfold export tensorrt needs NVIDIA TensorRT (the `tensorrt` Python package, on a machine with an NVIDIA "
            "GPU and driver); it is not importable here. The ONNX export (enfold export onnx) works without it."
        ) from err
    if not torch.cuda.is_available():
        raise RuntimeError("enfold export tensorrt: no CUDA GPU is visible; TensorRT engines are built on the GPU")
    if precision not in ("fp32", "fp16", "bf16"):
        raise ValueError(f"--precision must be fp32, fp16 or bf16, got {precision!r}")
    source = Path(source)
    output = Path(output) if output is not None else source
    if not (source / MANIFEST_FILE).is_file():
        if not (source / "model.safetensors").is_file():
            raise FileNotFoundError(f"{source} is neither an ONNX export ({MANIFEST_FILE}) nor an Enfold checkpoint")
        export_onnx(source, output, batch=batch, opset=opset)
        source = output
    manifest = json.loads((source / MANIFEST_FILE).read_text())
    output.mkdir(parents=True, exist_ok=True)
    logger = trt.Logger(trt.Logger.WARNING)
    engines = {}
    for name, file in GRAPH_FILES.items():
        builder = trt.Builder(logger)
        network = builder.create_network(0)  # explicit batch: the only mode of TensorRT 10
        parser = trt.OnnxParser(network, logger)
        if not parser.parse_from_file(str(source / file)):
            errors = "; ".join(str(parser.get_error(i)) for i in range(parser.num_errors))
            raise RuntimeError(f"TensorRT could not parse {source / file}: {errors}")
        config = builder.create_builder_config()
        config.set_memory_pool_limit(trt.MemoryPoolType.WORKSPACE, int(workspace_gb * (1 << 30)))
        if precision == "fp16":
            config.set_flag(trt.BuilderFlag.FP16)
        elif precision == "bf16":
            config.set_flag(trt.BuilderFlag.BF16)
        started = time.perf_counter()
        serialized = builder.build_serialized_network(network, config)
        if serialized is None:
            raise RuntimeError(f"TensorRT failed to build an engine from {source / file} (see the messages above)")
        engine = output / file.replace(".onnx", ".plan")
        engine.write_bytes(bytes(serialized))
        engines[name] = {"file": engine.name, "build_s": time.perf_counter() - started}
    manifest["tensorrt"] = {"version": trt.__version__, "precision": precision, "engines": engines}
    if output != source:
        for name in ("config.json", "norm_stats.json"):
            if (source / name).is_file():
                shutil.copyfile(source / name, output / name)
    (output / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def _export(args: argparse.Namespace) -> int:
    if args.format == "onnx":
        if args.output is None:
            raise ValueError("enfold export onnx CKPT OUT_DIR: OUT_DIR is missing")
        manifest = export_onnx(args.source, args.output, args.batch, args.opset, args.euler_steps, args.atol)
        errors = ", ".join(f"{k} {v:.2e}" for k, v in manifest["verification"]["max_abs_error"].items())
        print(
            f"wrote {args.output}: {ENCODER_FILE}, {ACTION_HEAD_FILE} (opset {manifest['opset']}, batch "
            f"{manifest['batch']}, {manifest['euler_steps']} Euler steps unrolled); onnxruntime vs PyTorch max abs "
            f"error: {errors}; the text encoder stays in PyTorch"
        )
        return 0
    manifest = build_tensorrt(args.source, args.output, args.precision, args.workspace_gb, args.batch, args.opset)
    engines = ", ".join(f"{v['file']} ({v['build_s']:.0f} s)" for v in manifest["tensorrt"]["engines"].values())
    print(f"wrote {args.output or args.source}: {engines}, TensorRT {manifest['tensorrt']['version']}")
    return 0


def add_command(sub: argparse._SubParsersAction) -> None:
    """`enfold export onnx CKPT OUT_DIR` / `enfold export tensorrt SOURCE [OUT_DIR]`."""
    parser = sub.add_parser("export", help="export the control path (encoder + action head) to ONNX or TensorRT")
    parser.add_argument("format", choices=["onnx", "tensorrt"])
    parser.add_argument(
        "source", help="onnx: an Enfold checkpoint (RUN_DIR/control); tensorrt: an ONNX export or a checkpoint"
    )
    parser.add_argument("output", nargs="?", help="the directory to write (tensorrt: default SOURCE)")
    parser.add_argument("--batch", type=int, default=1, help="the fixed batch size of the graphs")
    parser.add_argument("--opset", type=int, default=MIN_OPSET, help=f"ONNX opset (>= {MIN_OPSET})")
    parser.add_argument("--euler-steps", type=int, help="Euler steps unrolled in the action head (preset's default)")
    parser.add_argument("--atol", type=float, default=1e-3, help="largest ONNX-vs-PyTorch difference accepted")
    parser.add_argument("--precision", default="fp16", choices=["fp32", "fp16", "bf16"], help="TensorRT precision")
    parser.add_argument("--workspace-gb", type=float, default=8.0, help="TensorRT builder workspace")
    parser.set_defaults(func=_export)
