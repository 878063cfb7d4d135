"""How fast the embedded MetaWorld MT10 renders expert demonstrations on this machine (a measurement, not a test).

Prints, for each image size: steps/s of expert rollouts with the default two views, renders/s of the views alone,
the experts' success rate and episode lengths per task, and the serial wall time to record 10 tasks x N demos (one
environment per task, built once; the time includes building it).

    .venv/bin/python benchmarks/metaworld_rollout_speed.py              # 3 seeds x 10 tasks at 64x64 and 128x128
    .venv/bin/python benchmarks/metaworld_rollout_speed.py --seeds 10 --sizes 64
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from dataclasses import dataclass, field

from enfold.envs.metaworld import GL_BACKEND, MT10_TASKS, MetaWorldConfig, MetaWorldEnv, rollout_expert

RENDER_REPEATS = 50
EXTRAPOLATE_DEMOS = (10, 50, 100)


@dataclass
class TaskRun:
    """One task's demonstrations: build time, then per-seed length, first success and wall time."""

    build_s: float
    lengths: list[int] = field(default_factory=list)
    first_success: list[int | None] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)


def run_task(task: str, config: MetaWorldConfig, seeds: int) -> tuple[TaskRun, float]:
    """Roll out the expert for seeds 0..seeds-1; also returns the renders/s of the configured views."""
    start = time.perf_counter()
    with MetaWorldEnv(task, config) as env:
        run = TaskRun(build_s=time.perf_counter() - start)
        for seed in range(seeds):
            start = time.perf_counter()
            episode = rollout_expert(task, seed, config, env=env)
            run.seconds.append(time.perf_counter() - start)
            run.lengths.append(len(episode))
            run.first_success.append(episode.first_success)
        start = time.perf_counter()
        for _ in range(RENDER_REPEATS):
            env.render()
        renders_per_s = RENDER_REPEATS / (time.perf_counter() - start)
    return run, renders_per_s


def report(size: int, seeds: int) -> None:
    config = MetaWorldConfig(image_size=(size, size))
    views = "+".join(config.views)
    print(f"\n== {len(config.views)} views {views} at {size}x{size}, max {config.max_episode_steps} steps")
    header = f"{'len med [min-max]':>18s} {'1st success med':>15s} {'steps/s':>8s} {'build s':>7s}"
    print(f"{'task':26s} {'ok':>5s} {header}")
    runs: dict[str, TaskRun] = {}
    render_rates = []
    for task in MT10_TASKS:
        run, renders_per_s = run_task(task, config, seeds)
        runs[task] = run
        render_rates.append(renders_per_s)
        successes = [step for step in run.first_success if step is not None]
        first = f"{statistics.median(successes) + 1:.0f}" if successes else "-"
        print(
            f"{task:26s} {len(successes):2d}/{seeds:<2d} {statistics.median(run.lengths):7.0f} "
            f"[{min(run.lengths):3d}-{max(run.lengths):3d}]  {first:>15s} "
            f"{sum(run.lengths) / sum(run.seconds):8.1f} {run.build_s:7.2f}"
        )
    steps = sum(sum(run.lengths) for run in runs.values())
    seconds = sum(sum(run.seconds) for run in runs.values())
    ok = sum(step is not None for run in runs.values() for step in run.first_success)
    print(f"overall: success {ok}/{seeds * len(runs)} = {ok / (seeds * len(runs)):.1%}, {steps / seconds:.1f} steps/s")
    print(f"render only ({views}): {statistics.mean(render_rates):.1f} renders/s")
    for demos in range(1, seeds + 1):
        wall = sum(run.build_s + sum(run.seconds[:demos]) for run in runs.values())
        print(f"measured wall time, 10 tasks x {demos} demos: {wall:6.1f} s")
    per_demo = seconds / (seeds * len(runs))
    builds = sum(run.build_s for run in runs.values())
    for demos in EXTRAPOLATE_DEMOS:
        minutes = (builds + per_demo * demos * len(runs)) / 60
        print(f"extrapolated, 10 tasks x {demos} demos: {minutes:6.1f} min (one process)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="demos per task (seeds 0..N-1)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128], help="square image sizes")
    args = parser.parse_args()
    print(f"MUJOCO_GL={GL_BACKEND}, {os.cpu_count()} CPUs")
    for size in args.sizes:
        report(size, args.seeds)


if __name__ == "__main__":
    main()
