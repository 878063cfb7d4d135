"""Training throughput of a preset on this machine: samples/s, peak RSS and generator forward passes per step
(must be 1: one teacher-forced pass serves both G2R and R2G), for clips from pixels and from cached latents and for
each torch thread count, side by side in one run, with the share of the CPU the host took during each measurement
(steal: on a contended virtual machine a second thread can cost more than it gives). Random data of the preset's
geometry; the step is `model(batch)` + backward + AdamW.

    python benchmarks/train_throughput.py [--preset tiny] [--batch-size 8] [--steps 20] [--threads 1 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import resource

import torch

from enfold import Enfold, EnfoldBatch, get_preset
from enfold.bench.machine import Interval, cpu_name


def random_batch(config, batch_size: int, generator: torch.Generator) -> EnfoldBatch:
    frames = 1 + config.temporal.vae_future_frames
    return EnfoldBatch(
        views={
            v.name: torch.randint(0, 255, (batch_size, 3, v.height, v.width), dtype=torch.uint8, generator=generator)
            for v in config.views
        },
        video={
            v.name: torch.randint(
                0, 255, (batch_size, frames, 3, v.height, v.width), dtype=torch.uint8, generator=generator
            )
            for v in config.views
        },
        state=torch.randn(batch_size, config.action_head.state_dim, generator=generator),
        actions=torch.randn(
            batch_size, config.temporal.action_horizon, config.action_head.action_dim, generator=generator
        ),
        instruction=["push the puck to the green goal"] * batch_size,
    )


def measure(model: Enfold, batch: EnfoldBatch, steps: int) -> tuple[float, float, float | None]:
    """Samples/s, generator passes per step and the host's share of the CPU over the timed steps."""
    optimizer = torch.optim.AdamW(model.trainable_parameters(), lr=1e-4)
    calls = []
    hook = model.generator.register_forward_hook(lambda *_: calls.append(1))
    for step in range(steps + 2):
        if step == 2:  # two warm-up steps
            clock, calls[:] = Interval(), []
        losses = model(batch, generator=torch.Generator().manual_seed(step))
        optimizer.zero_grad(set_to_none=True)
        losses.total.backward()
        optimizer.step()
    elapsed, steal = clock.seconds(), clock.steal()
    hook.remove()
    return steps * batch.state.shape[0] / elapsed, len(calls) / steps, steal


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--threads", type=int, nargs="+", default=[torch.get_num_threads()])
    args = parser.parse_args()
    torch.manual_seed(0)
    config = get_preset(args.preset)
    model = Enfold(config)
    batch = random_batch(config, args.batch_size, torch.Generator().manual_seed(0))
    text = model.encode_text(batch.instruction, args.batch_size)
    with torch.no_grad():
        latents = model._future_latents(batch)
    cached = dataclasses.replace(batch, video=None, video_latents=latents, text=text)
    print(
        f"preset {config.name}, batch {args.batch_size}, {args.steps} timed steps, torch {torch.__version__}, "
        f"{cpu_name()}, fp32 CPU"
    )
    print(f"{'clip source':<28} {'threads':>7} {'samples/s':>10} {'generator passes/step':>22} {'host steal':>10}")
    for threads in args.threads:
        torch.set_num_threads(threads)
        for name, source in (
            ("pixels (VAE encodes)", dataclasses.replace(batch, text=text)),
            ("cached latents + text", cached),
        ):
            rate, passes, steal = measure(model, source, args.steps)
            stolen = "unknown" if steal is None else f"{100 * steal:.0f}%"
            print(f"{name:<28} {threads:>7} {rate:>10.1f} {passes:>22.2f} {stolen:>10}")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
