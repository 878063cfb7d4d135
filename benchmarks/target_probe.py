"""Does z say where the targets are? Linear probes of each MT10 episode's randomised positions (a measurement).

MetaWorld draws each episode's object and goal positions at reset, and a policy has to read them from the pictures.
For every task this renders the first frame of --seeds initial states (seeds 3,000,000+: never collected, never
evaluated) with the cameras the checkpoints were trained on, takes z (the encoder's final patch tokens, flattened)
of each named checkpoint and of the same encoder at a random initialisation, and fits ridge regressions
(scikit-learn's RidgeCV, its penalty by leave-one-out on the fitting seeds) from z to the coordinates that vary
between seeds: MetaWorld's object position (observation[4:7]) and goal (observation[36:39]). Prints, per task and
encoder, the held-out R^2 and the error in centimetres against predicting the fitting seeds' mean; the pixels
themselves (the canvas, flattened) are the reference row.

    .venv/bin/python benchmarks/target_probe.py --checkpoint enfold=runs/demo/enfold/control \\
        --checkpoint action-only=runs/demo/action-only/control
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from sklearn.linear_model import RidgeCV
from sklearn.metrics import r2_score
from sklearn.preprocessing import StandardScaler

from enfold import Enfold
from enfold.analysis.features import encoder_tokens, text_features
from enfold.envs.metaworld import GL_BACKEND, MT10_TASKS, MetaWorldConfig, MetaWorldEnv
from enfold.models.enfold import CONTROL
from enfold.policy import read_env_config

PROBE_SEEDS = 3_000_000  # past the evaluation seeds (1,000,000+) and every collection range
TARGETS = {"object": slice(4, 7), "goal": slice(36, 39)}  # MetaWorld's observation vector
VARYING_M = 1e-3  # a coordinate whose spread over the seeds is below a millimetre is not randomised
ALPHAS = np.logspace(-2, 6, 17)


def load_encoders(specs: list[str], random_seed: int) -> tuple[dict[str, Enfold], MetaWorldConfig]:
    """NAME=DIR checkpoints, plus 'random' (the first one's architecture, torch seed `random_seed`), and the recorded
    cameras they share."""
    models, configs = {}, {}
    for spec in specs:
        name, sep, directory = spec.partition("=")
        if not sep or not name or name in models or name in ("random", "pixels"):
            raise SystemExit(f"--checkpoint takes a new NAME=DIR (not 'random' or 'pixels'), got {spec!r}")
        recorded = read_env_config(directory)
        if recorded is None or recorded["benchmark"] != "metaworld-mt10":
            raise SystemExit(f"{directory}: no MetaWorld env_config.json (an `enfold train` export records one)")
        models[name] = Enfold.from_pretrained(directory, CONTROL)
        configs[name] = recorded["config"]
    first = next(iter(configs.values()))
    differing = [name for name, config in configs.items() if config != first]
    if differing:
        raise SystemExit(f"checkpoints {differing} were trained on other cameras than {next(iter(configs))!r}")
    torch.manual_seed(random_seed)
    reference = next(iter(models.values()))
    models["random"] = Enfold(reference.config, CONTROL, text_encoder=reference.text_encoder).eval()
    return models, MetaWorldConfig.from_dict(first)


def first_frames(task: str, config: MetaWorldConfig, seeds: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """View -> uint8 (seeds, H, W, 3) first frames, and MetaWorld's raw observations (seeds, 39) at reset."""
    views: dict[str, list[np.ndarray]] = {view: [] for view in config.views}
    raws = []
    with MetaWorldEnv(task, config) as env:
        for seed in range(PROBE_SEEDS, PROBE_SEEDS + seeds):
            observation = env.reset(seed)
            for view, image in observation["views"].items():
                views[view].append(image)
            raws.append(observation["raw"])
    return {view: np.stack(images) for view, images in views.items()}, np.stack(raws)


def features(model: Enfold, views: dict[str, np.ndarray], instruction: str) -> tuple[np.ndarray, np.ndarray]:
    """(flattened z, flattened canvas) of the frames."""
    tensors = {view: torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0 for view, images in views.items()}
    canvas = model.canvas(tensors)
    text = text_features(model, [instruction] * canvas.shape[0], canvas.shape[0])
    z = encoder_tokens(model, canvas, text)
    return z.flatten(1).double().numpy(), canvas.flatten(1).double().numpy()


def probe(x: np.ndarray, y: np.ndarray, fit: int) -> tuple[float, float, float, list[float]]:
    """Held-out (R^2 averaged over y's columns, mean error in cm, the fitting mean's error in cm, R^2 per column)."""
    scaler = StandardScaler().fit(x[:fit])
    ridge = RidgeCV(alphas=ALPHAS).fit(scaler.transform(x[:fit]), y[:fit])
    predicted = ridge.predict(scaler.transform(x[fit:])).reshape(y[fit:].shape)
    error = np.linalg.norm(predicted - y[fit:], axis=1).mean() * 100
    mean_error = np.linalg.norm(y[:fit].mean(0) - y[fit:], axis=1).mean() * 100
    per_column = r2_score(y[fit:], predicted, multioutput="raw_values").tolist()
    return float(np.mean(per_column)), float(error), float(mean_error), per_column


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", action="append", required=True, metavar="NAME=DIR", help="a control export")
    parser.add_argument("--tasks", nargs="+", default=list(MT10_TASKS))
    parser.add_argument("--seeds", type=int, default=60, help="initial states per task")
    parser.add_argument("--fit", type=int, default=40, help="of them, the first FIT fit the probe; the rest score it")
    parser.add_argument("--random-seed", type=int, default=0, help="torch seed of the random encoder")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args()
    if not 2 <= args.fit < args.seeds:
        parser.error("--fit must be at least 2 and below --seeds (the held-out seeds score the probe)")
    unknown = sorted(set(args.tasks) - set(MT10_TASKS))
    if unknown:
        parser.error(f"unknown tasks {unknown}; MT10's are {list(MT10_TASKS)}")

    models, env_config = load_encoders(args.checkpoint, args.random_seed)
    print(f"MUJOCO_GL={GL_BACKEND}; {args.seeds} initial states per task (seeds {PROBE_SEEDS:,}+): the first")
    print(f"{args.fit} fit, {args.seeds - args.fit} held out; cameras {dict(env_config.__dict__)}")
    names = [*models, "pixels"]
    results: dict[str, dict[str, dict[str, list[float]]]] = {}
    print("| task | target | varies in | " + " | ".join(f"{n} R^2 / cm" for n in names) + " | mean's cm |")
    print("|---|---|---:|" + "---:|" * (len(names) + 1))
    for task in args.tasks:
        views, raw = first_frames(task, env_config, args.seeds)
        encoded = {name: features(model, views, MT10_TASKS[task]) for name, model in models.items()}
        inputs = {name: z for name, (z, _) in encoded.items()} | {"pixels": next(iter(encoded.values()))[1]}
        results[task] = {}
        for target, columns in TARGETS.items():
            y = raw[:, columns]
            varying = y.std(0) > VARYING_M
            if not varying.any():
                continue
            scores = {name: probe(x, y[:, varying], args.fit) for name, x in inputs.items()}
            results[task][target] = {name: list(score) for name, score in scores.items()}
            results[task][target]["coordinates"] = ["xyz"[i] for i in np.flatnonzero(varying)]
            cells = " | ".join(f"{scores[n][0]:.2f} / {scores[n][1]:.1f}" for n in names)
            mean_cm = next(iter(scores.values()))[2]
            axes = "".join(results[task][target]["coordinates"])
            print(f"| {task} | {target} | {axes} | {cells} | {mean_cm:.1f} |", flush=True)
    for target in TARGETS:
        rows = [results[t][target] for t in results if target in results[t]]
        if rows:
            cells = " | ".join(
                f"{np.mean([r[n][0] for r in rows]):.2f} / {np.mean([r[n][1] for r in rows]):.1f}" for n in names
            )
            mean_cm = np.mean([r[names[0]][2] for r in rows])
            print(f"| **mean** | {target} | {len(rows)} tasks | {cells} | {mean_cm:.1f} |")
    if args.json:
        args.json.write_text(json.dumps({"seeds": args.seeds, "fit": args.fit, "results": results}, indent=1))


if __name__ == "__main__":
    main()
