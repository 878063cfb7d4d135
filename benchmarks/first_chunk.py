"""Does the policy's first chunk move with the scene? Per task, the spread of the first chunk over initial states.

At an episode's first step the hand starts at the same place in every MT10 episode; only the objects and goals
differ, so a policy that reads them predicts a different first chunk for each seed, and one that does not (a head
that fits its demonstrations from the hand's position alone) predicts the same. For every task this resets --seeds
initial states, takes the mean of the policy's first --execute actions and that of MetaWorld's scripted expert
from the same state, and prints per task the standard deviation of each over the seeds (xyz), the correlation of
the policy's x and y motion with the expert's, and the RMS gap between the two.

    .venv/bin/python benchmarks/first_chunk.py --checkpoint enfold=runs/demo/enfold/control \\
        --checkpoint action-only=runs/demo/action-only/control --seeds 20
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from tqdm.auto import tqdm

from enfold.envs.metaworld import MT10_TASKS, MetaWorldConfig, MetaWorldEnv, expert_action
from enfold.policy import ControlPolicy, read_env_config


def first_chunks(
    policy: ControlPolicy, env: MetaWorldEnv, seeds: list[int], execute: int
) -> tuple[np.ndarray, np.ndarray]:
    """(seeds, 4) mean first-chunk action of the policy, and of the expert over its own first `execute` steps."""
    predicted, expert = [], []
    for seed in seeds:
        obs = env.reset(seed)
        policy.reset()
        policy.reseed(seed)
        chunk = policy.infer({"views": obs["views"], "state": obs["state"], "instruction": env.instruction})
        predicted.append(chunk[:execute].mean(0))
        actions = []
        for _ in range(execute):
            actions.append(expert_action(env.task, obs["raw"]))
            obs, *_ = env.step(actions[-1], render=False)
        expert.append(np.mean(actions, 0))
    return np.array(predicted), np.array(expert)


def correlation(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 and b.std() > 0 else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", action="append", required=True, metavar="NAME=DIR", help="a control export")
    parser.add_argument("--tasks", nargs="+", default=list(MT10_TASKS), help="MetaWorld tasks (default: MT10)")
    parser.add_argument("--seeds", type=int, default=20, help="initial states per task")
    parser.add_argument("--first-seed", type=int, default=1_000_000, help="the evaluation range by default")
    parser.add_argument("--execute", type=int, default=8, help="actions of the first chunk to average")
    args = parser.parse_args()
    if args.seeds < 2 or args.execute < 1:
        parser.error("--seeds must be at least 2 and --execute at least 1")
    torch.set_num_threads(1)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    print(f"first {args.execute} actions at reset, seeds {seeds[0]}..{seeds[-1]}")
    print("| task | policy | std x / y / z (policy) | std x / y / z (expert) | corr x / y | RMS gap |")
    print("|---|---|---|---|---|---|")
    for spec in args.checkpoint:
        name, sep, directory = spec.partition("=")
        if not sep or not name:
            parser.error(f"--checkpoint takes NAME=DIR, got {spec!r}")
        recorded = read_env_config(directory)
        if recorded is None or recorded["benchmark"] != "metaworld-mt10":  # not its training cameras: no figure
            raise SystemExit(f"{directory}: no MetaWorld env_config.json (an `enfold train` export records one)")
        policy = ControlPolicy.load(directory)
        config = MetaWorldConfig.from_dict(recorded["config"])
        for task in tqdm(args.tasks, desc=name, leave=False):
            with MetaWorldEnv(task, config) as env:
                predicted, expert = first_chunks(policy, env, seeds, args.execute)
            spread = " / ".join(f"{v:.2f}" for v in predicted[:, :3].std(0))
            expert_spread = " / ".join(f"{v:.2f}" for v in expert[:, :3].std(0))
            corr = " / ".join(f"{correlation(predicted[:, i], expert[:, i]):.2f}" for i in (0, 1))
            gap = np.sqrt(((predicted[:, :3] - expert[:, :3]) ** 2).mean())
            tqdm.write(f"| {task} | {name} | {spread} | {expert_spread} | {corr} | {gap:.2f} |")


if __name__ == "__main__":
    main()
