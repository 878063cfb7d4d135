"""What the encoders' z tells about the task-relevant positions (a measurement, not a test).

For each MT10 task, states from MetaWorld's scripted expert on fresh seeds (8,000,000+: neither collection nor
evaluation seeds), at a random step of its first 40, rendered as training renders them. Each control export encodes
them; a ridge regression from z (all patch tokens, flattened) to the object and goal positions (MetaWorld's 39-D
observation: hand 0:3, first object 4:7, goal 36:39) is fitted on 80% of the seeds and scored on the other 20% (R^2,
averaged over x, y, z and over tasks; the ridge strength picked on a split of the training part). A randomly
initialised encoder of the first export's config is the floor.

    .venv/bin/python benchmarks/position_probe.py runs/demo/enfold/control runs/demo/action-only/control
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from enfold.envs.metaworld import MT10_TASKS, MetaWorldConfig, MetaWorldEnv, expert_action
from enfold.models.enfold import CONTROL, Enfold
from enfold.policy import read_env_config

SEED_BASE = 8_000_000
TARGETS = {"object": slice(4, 7), "goal": slice(36, 39)}
LAMBDAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)


def collect_states(task: str, seeds: int, config: MetaWorldConfig, rng: np.random.Generator) -> dict[str, np.ndarray]:
    views, raws = {v: [] for v in config.views}, []
    with MetaWorldEnv(task, config) as env:
        for i in range(seeds):
            obs = env.reset(SEED_BASE + list(MT10_TASKS).index(task) * 10_000 + i)
            for _ in range(int(rng.integers(0, 41))):
                obs = env.step(expert_action(task, obs["raw"]), render=False)[0]
            obs["views"] = env.render()
            for v in config.views:
                views[v].append(obs["views"][v])
            raws.append(obs["raw"])
    return {"raw": np.stack(raws), **{f"view/{v}": np.stack(x) for v, x in views.items()}}


@torch.no_grad()
def encode(model: Enfold, states: dict[str, np.ndarray], instruction: str) -> np.ndarray:
    views = {
        name: torch.from_numpy(states[f"view/{name}"]).permute(0, 3, 1, 2) for name in model.config.view_names
    }
    canvas = model._canvas(views)
    text = model.encode_text(instruction, canvas.shape[0])
    return model.encoder(canvas, text.pooled).z.flatten(1).double().numpy()


def ridge_r2(x: np.ndarray, y: np.ndarray, train: np.ndarray, test: np.ndarray) -> float:
    """Held-out R^2 (mean over output columns) of kernel ridge regression, lambda chosen on a split of `train`."""

    def fit_predict(tr, te, lam):
        mu_x, mu_y = x[tr].mean(0), y[tr].mean(0)
        scale = x[tr].std(0).mean() + 1e-12
        a, b = (x[tr] - mu_x) / scale, (x[te] - mu_x) / scale
        gram = a @ a.T
        alpha = np.linalg.solve(gram + lam * len(tr) * np.eye(len(tr)), y[tr] - mu_y)
        return b @ a.T @ alpha + mu_y

    def r2(pred, truth):
        return float(np.mean(1.0 - ((pred - truth) ** 2).sum(0) / ((truth - truth.mean(0)) ** 2).sum(0).clip(1e-12)))

    inner = len(train) * 3 // 4
    best = max(LAMBDAS, key=lambda lam: r2(fit_predict(train[:inner], train[inner:], lam), y[train[inner:]]))
    return r2(fit_predict(train, test, best), y[test])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", nargs="+", help="control exports (RUN_DIR/control)")
    parser.add_argument("--seeds", type=int, default=100, help="states per task")
    parser.add_argument("--tasks", nargs="+", default=list(MT10_TASKS))
    parser.add_argument("--json", help="write the table here too")
    args = parser.parse_args()
    torch.set_num_threads(2)
    models = {path: Enfold.from_pretrained(path, components=CONTROL).eval() for path in args.checkpoints}
    first = next(iter(models.values()))
    torch.manual_seed(0)
    models["random init"] = Enfold(first.config, components=CONTROL).eval()
    recorded = read_env_config(args.checkpoints[0])
    rendering = {k: v for k, v in (recorded or {"config": {}})["config"].items() if k in ("scene_fovy", "render_scale")}
    size = (first.config.views[0].height, first.config.views[0].width)
    env_config = MetaWorldConfig(image_size=size, **rendering)
    rng = np.random.default_rng(0)
    table: dict[str, dict[str, dict[str, float]]] = {name: {} for name in models}
    for task in args.tasks:
        states = collect_states(task, args.seeds, env_config, rng)
        order = np.random.default_rng(1).permutation(args.seeds)
        train, test = order[: args.seeds * 4 // 5], order[args.seeds * 4 // 5 :]
        for name, model in models.items():
            z = encode(model, states, MT10_TASKS[task])
            table[name][task] = {t: ridge_r2(z, states["raw"][:, s], train, test) for t, s in TARGETS.items()}
        print(task, {Path(n).parent.name or n: {t: round(v, 3) for t, v in r[task].items()} for n, r in table.items()})
    print(f"\nheld-out R^2 of a ridge probe from z, {args.seeds} states per task ({env_config})")
    print("| encoder | " + " | ".join(f"{t} R^2" for t in TARGETS) + " |\n|---|" + "---:|" * len(TARGETS))
    for name, per_task in table.items():
        means = [np.mean([per_task[t][target] for t in args.tasks]) for target in TARGETS]
        print(f"| {name} | " + " | ".join(f"{m:.3f}" for m in means) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=2) + "\n")


if __name__ == "__main__":
    main()
