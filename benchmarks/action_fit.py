"""How closely does a policy reproduce its demonstrations' actions open loop? Per-task action error on recorded frames.

For every episode of a dataset, the policy reads the recorded observation every --every frames (views, state,
instruction: what it would have seen had it followed the demonstration exactly) and predicts a chunk; its first
--execute actions are compared with the demonstration's. Prints per task and policy the RMS error of the motion
(xyz) and gripper actions, and the motion error relative to the demonstration's RMS motion. A policy that fits its
demonstrations here and still fails them in closed loop (`enfold eval --demonstration-seeds`) loses them to
compounding error, not to the fit.

    .venv/bin/python benchmarks/action_fit.py --dataset runs/demo/data \\
        --checkpoint enfold=runs/demo/enfold/control --checkpoint action-only=runs/demo/action-only/control
"""

from __future__ import annotations

import argparse

import numpy as np
from tqdm.auto import tqdm

from enfold.data.lerobot import LeRobotDataset
from enfold.policy import ControlPolicy


def errors(policy: ControlPolicy, dataset: LeRobotDataset, every: int, execute: int) -> dict[str, np.ndarray]:
    """Task -> (N, 4) squared errors and (N, 4) squared demonstration actions, stacked as (2, N, 4)."""
    config = policy.config
    keys = {view.name: config.data.image_key(view.name) for view in config.views}
    missing = [key for key in keys.values() if key not in dataset.camera_keys]
    if missing:
        raise SystemExit(f"{dataset.root}: no camera {missing} for the policy's views (cameras {dataset.camera_keys})")
    state_key, action_key = config.data.state_key, config.data.action_key
    out: dict[str, list[np.ndarray]] = {}
    for episode in tqdm(dataset.episodes, desc=policy.source, leave=False):
        frames = list(range(0, episode.length, every))
        images = {view: dataset.camera_frames(key, episode.index, frames) for view, key in keys.items()}
        actions = dataset.columns[action_key][episode.start : episode.start + episode.length]
        states = dataset.columns[state_key][episode.start : episode.start + episode.length]
        policy.reset()
        for i, t in enumerate(frames):
            views = {view: images[view][i] for view in keys}
            observation = {"views": views, "state": states[t], "instruction": episode.tasks[0]}
            recorded = actions[t : t + execute]
            predicted = policy.infer(observation)[: len(recorded)]
            pair = np.stack([(predicted - recorded) ** 2, recorded**2])
            out.setdefault(episode.tasks[0], []).append(pair)
    return {task: np.concatenate(pairs, axis=1) for task, pairs in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", required=True, help="the LeRobot dataset the policies trained on")
    parser.add_argument("--checkpoint", action="append", required=True, metavar="NAME=DIR", help="a control export")
    parser.add_argument("--every", type=int, default=8, help="read an observation every this many frames")
    parser.add_argument("--execute", type=int, default=8, help="compare this many actions of each chunk")
    args = parser.parse_args()
    if args.every < 1 or args.execute < 1:
        parser.error("--every and --execute must be at least 1")
    dataset = LeRobotDataset(args.dataset)
    results = {}
    for spec in args.checkpoint:
        name, sep, directory = spec.partition("=")
        if not sep or not name or name in results:
            parser.error(f"--checkpoint takes a new NAME=DIR, got {spec!r}")
        results[name] = errors(ControlPolicy.load(directory), dataset, args.every, args.execute)
    names = list(results)
    print(f"{args.dataset}: every {args.every} frames, the first {args.execute} actions of each chunk")
    print("| task | " + " | ".join(f"{n}: xyz RMS / gripper RMS / xyz relative" for n in names) + " |")
    print("|---|" + "---|" * len(names))
    for task in results[names[0]]:
        cells = []
        for name in names:
            squared, demo = results[name][task]
            xyz, grip = np.sqrt(squared[:, :3].mean()), np.sqrt(squared[:, 3].mean())
            cells.append(f"{xyz:.3f} / {grip:.3f} / {xyz / np.sqrt(demo[:, :3].mean()):.2f}")
        print(f"| {task} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
