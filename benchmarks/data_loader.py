"""Samples/s of the Enfold training data loader on a LeRobot dataset, with 0 and 2 workers, decoding from mp4 and
from the frame cache, side by side in one run.

    python benchmarks/data_loader.py --dataset runs/metaworld-mt10 [--preset tiny] [--batches 30]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch

from enfold.data.lerobot import LeRobotDataset
from enfold.data.windows import EnfoldWindows, FrameCache, windows_loader
from enfold.models.config import get_preset


def measure(windows: EnfoldWindows, workers: int, batch_size: int, batches: int) -> float:
    loader = windows_loader(
        windows, batch_size, shuffle=True, num_workers=workers, generator=torch.Generator().manual_seed(0)
    )
    iterator = iter(loader)
    next(iterator)  # worker start-up and first decode are not throughput
    start = time.perf_counter()
    for _ in range(batches):
        next(iterator)
    return batches * batch_size / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--batches", type=int, default=30)
    args = parser.parse_args()
    config = get_preset(args.preset)
    dataset = LeRobotDataset(args.dataset)
    print(
        f"dataset {args.dataset}: {dataset.num_episodes} episodes, {dataset.num_frames} frames, "
        f"cameras {dataset.camera_keys}; preset {config.name}; batch {args.batch_size}; "
        f"torch threads {torch.get_num_threads()}"
    )
    print(
        f"each sample: {len(config.views)} views x (1 + {config.temporal.vae_future_frames}) frames, "
        f"{config.temporal.action_horizon}-step action chunk"
    )
    with tempfile.TemporaryDirectory() as cache_dir:
        start = time.perf_counter()
        cache = FrameCache(dataset, config, cache_dir)
        build = time.perf_counter() - start
        print(f"frame cache built in {build:.1f} s")
        print(f"{'source':<12} {'workers':>7} {'samples/s':>10}")
        for name, frame_cache in (("mp4 decode", None), ("frame cache", cache)):
            windows = EnfoldWindows(dataset, config, frame_cache=frame_cache)
            for workers in (0, 2):
                rate = measure(windows, workers, args.batch_size, args.batches)
                print(f"{name:<12} {workers:>7} {rate:>10.1f}")


if __name__ == "__main__":
    main()
