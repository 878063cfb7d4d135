"""How many pixels of each view carry what an MT10 episode randomises (a measurement, not a test).

MetaWorld draws each episode's object and goal positions at reset; everything else in the first frame is the same
from seed to seed. So the pixels that differ between the first frames of two seeds are the ones a policy must read
to know where to go. Prints, for each task and render setting, the median over seed pairs of that count (a pixel
differs when any channel moves by more than --threshold of 255) for the scene and gripper views, and its share of
the image.

    .venv/bin/python benchmarks/target_visibility.py                       # 64x64 at 40 and 60 degrees, scale 1 and 2
    .venv/bin/python benchmarks/target_visibility.py --sizes 64 96 --fovy 40 --seeds 12
    .venv/bin/python benchmarks/target_visibility.py --fovy 40 32 --scales 1 --lookat 0 0.7 0.1   # camera re-aimed
"""

from __future__ import annotations

import argparse
import itertools
import statistics

import numpy as np

from enfold.envs.metaworld import GL_BACKEND, MT10_TASKS, MetaWorldConfig, MetaWorldEnv


def first_frames(task: str, config: MetaWorldConfig, seeds: int) -> dict[str, list[np.ndarray]]:
    """View name -> the first frame of seeds 0..seeds-1, as int16 (H, W, 3)."""
    frames: dict[str, list[np.ndarray]] = {view: [] for view in config.views}
    with MetaWorldEnv(task, config) as env:
        for seed in range(seeds):
            for view, image in env.reset(seed)["views"].items():
                frames[view].append(image.astype(np.int16))
    return frames


def differing_pixels(frames: list[np.ndarray], threshold: int) -> int:
    """Median over all pairs of frames of the number of pixels where some channel differs by more than threshold."""
    counts = [int((np.abs(a - b).max(axis=-1) > threshold).sum()) for a, b in itertools.combinations(frames, 2)]
    return int(statistics.median(counts))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(MT10_TASKS))
    parser.add_argument("--sizes", nargs="+", type=int, default=[64], help="square image sizes")
    parser.add_argument("--fovy", nargs="+", type=float, default=[40.0, 60.0], help="scene camera fields of view")
    parser.add_argument("--scales", nargs="+", type=int, default=[1, 2], help="render_scale values")
    parser.add_argument(
        "--lookat", nargs=3, type=float, metavar=("X", "Y", "Z"), help="aim the scene camera here (default: corner4's)"
    )
    parser.add_argument("--seeds", type=int, default=8, help="initial states per task (pairs: seeds*(seeds-1)/2)")
    parser.add_argument("--threshold", type=int, default=30, help="a pixel differs above this (0-255)")
    args = parser.parse_args()
    if args.seeds < 2:
        parser.error("--seeds must be at least 2 (pixels are counted between pairs of initial states)")

    lookat = None if args.lookat is None else tuple(args.lookat)
    aim = "corner4's orientation" if lookat is None else f"scene camera aimed at {lookat}"
    print(f"MUJOCO_GL={GL_BACKEND}; {args.seeds} seeds per task; threshold {args.threshold}; {aim}")
    print("| task | size | scene fovy | render scale | scene pixels (share) | gripper pixels (share) |")
    print("|---|---:|---:|---:|---:|---:|")
    for task, size, fovy, scale in itertools.product(args.tasks, args.sizes, args.fovy, args.scales):
        config = MetaWorldConfig(image_size=(size, size), scene_fovy=fovy, scene_lookat=lookat, render_scale=scale)
        frames = first_frames(task, config, args.seeds)
        cells = []
        for view in ("scene", "gripper"):
            count = differing_pixels(frames[view], args.threshold)
            cells.append(f"{count} ({100 * count / (size * size):.1f}%)")
        print(f"| {task} | {size} | {fovy:g} | {scale} | {cells[0]} | {cells[1]} |")


if __name__ == "__main__":
    main()
