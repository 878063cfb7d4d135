"""Where a MetaWorld policy fails: how near its hand came to the object, whether the object moved, and how far from
the goal the episode ended (a measurement, not a test).

Rolls a control export out on the tasks whose object and goal MetaWorld randomises, on the evaluation seeds
(1,000,000 + index, as `enfold eval` uses them), and reads the simulator's own positions at every step: the hand,
the task's object (the 39-D observation's first object) and the goal. Per task it prints the success rate and, over
the failed episodes, the median closest approach of the hand to the object, the share whose object moved more than
--moved metres from where it started, and the median distance left to the goal at the end (the hand's for reach,
the object's otherwise). A first row per task gives the scripted expert's figures on the same seeds, over all its
episodes: the hand's reference point stops 2.5-4 cm from the object's when the expert grasps it, and
peg-insert-side's observed object position is the peg's centre, not the head that success measures, so its
distance to the goal stays near 20 cm even where the expert succeeds.

    .venv/bin/python benchmarks/failure_modes.py --checkpoint runs/demo/enfold/control
    .venv/bin/python benchmarks/failure_modes.py --checkpoint A/control B/control --tasks push-v3 --episodes 20
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import numpy as np

from enfold.envs.collect import COLLECTION_SEEDS
from enfold.envs.metaworld import GL_BACKEND, MetaWorldConfig, MetaWorldEnv, expert_action
from enfold.eval.rollout import load_policy, run_episode
from enfold.policy import read_env_config

HAND, OBJECT, GOAL = slice(0, 3), slice(4, 7), slice(36, 39)  # in MetaWorld's fully observable 39-D observation
GOAL_IS_THE_HANDS = frozenset({"reach-v3"})  # reach has no object to bring: its goal is for the hand


class RecordingEnv:
    """A MetaWorldEnv that keeps the raw observation of every reset and step."""

    def __init__(self, env: MetaWorldEnv) -> None:
        self.env, self.task, self.instruction = env, env.task, env.instruction
        self.raw: list[np.ndarray] = []

    @property
    def fps(self) -> int:
        return self.env.fps

    def reset(self, seed: int):
        observation = self.env.reset(seed)
        self.raw = [observation["raw"]]
        return observation

    def step(self, action: np.ndarray, render: bool = True):
        result = self.env.step(action, render)
        self.raw.append(result[0]["raw"])
        return result

    def close(self) -> None:
        self.env.close()


def episode_geometry(task: str, raw: np.ndarray) -> dict[str, float]:
    """Closest hand-object approach, the object's largest displacement and the distance to the goal at the end."""
    hand, obj, goal = raw[:, HAND], raw[:, OBJECT], raw[-1, GOAL]
    mover = hand if task in GOAL_IS_THE_HANDS else obj
    return {
        "near": float(np.linalg.norm(hand - obj, axis=1).min()),
        "moved": float(np.linalg.norm(obj - obj[0], axis=1).max()),
        "left": float(np.linalg.norm(mover[-1] - goal)),
    }


def expert_episode(env: MetaWorldEnv, seed: int) -> tuple[bool, dict[str, float]]:
    """The scripted expert from ``seed`` until success or the step limit: (success, its geometry)."""
    observation, raw, success, truncated = env.reset(seed), [], False, False
    raw.append(observation["raw"])
    while not (success or truncated):
        observation, _, _, truncated, info = env.step(expert_action(env.task, observation["raw"]), render=False)
        raw.append(observation["raw"])
        success = info["success"]
    return success, episode_geometry(env.task, np.stack(raw))


def row(name: str, task: str, outcomes: list[tuple[bool, dict]], described: list[dict], moved: float) -> str:
    """One table row: the success rate over ``outcomes``, the geometry medians over ``described``."""
    cells = [f"{100 * np.mean([success for success, _ in outcomes]):.0f}%"]
    if not described:
        return f"| {name} | {task} | {cells[0]} | - | - | - |"
    has_object = task not in GOAL_IS_THE_HANDS
    cells += [
        f"{100 * statistics.median(g['near'] for g in described):.1f} cm" if has_object else "n/a",
        f"{100 * np.mean([g['moved'] > moved for g in described]):.0f}%" if has_object else "n/a",
        f"{100 * statistics.median(g['left'] for g in described):.1f} cm",
    ]
    return f"| {name} | {task} | " + " | ".join(cells) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", nargs="+", required=True, help="RUN_DIR/control exports")
    parser.add_argument("--tasks", nargs="+", default=["reach-v3", "push-v3", "pick-place-v3", "peg-insert-side-v3"])
    parser.add_argument("--episodes", type=int, default=10, help="per task, seeds 1,000,000 + index")
    parser.add_argument("--max-steps", type=int, default=300)
    parser.add_argument("--moved", type=float, default=0.02, help="metres: the object was moved")
    args = parser.parse_args()

    print(f"MUJOCO_GL={GL_BACKEND}; {args.episodes} episodes per task from seed {COLLECTION_SEEDS.stop}")
    print(
        "| policy | task | success | closest hand-object approach (median over failures; expert: all) "
        f"| failures: object moved > {args.moved * 100:g} cm | failures: distance to the goal at the end (median) |"
    )
    print("|---|---|---:|---:|---:|---:|")
    seeds = [COLLECTION_SEEDS.stop + index for index in range(args.episodes)]
    for task in args.tasks:  # the scripted expert's figures over all its episodes, for scale
        with MetaWorldEnv(task, MetaWorldConfig(views=("scene",), max_episode_steps=args.max_steps)) as env:
            outcomes = [expert_episode(env, seed) for seed in seeds]
        print(row("scripted expert", task, outcomes, [geometry for _, geometry in outcomes], args.moved))
    for checkpoint in args.checkpoint:
        policy = load_policy(checkpoint)
        replan = policy.config.temporal.replan_steps  # as `enfold eval` executes it by default
        recorded = read_env_config(checkpoint)
        if recorded is None or recorded["benchmark"] != "metaworld-mt10":
            raise SystemExit(f"{checkpoint}: no MetaWorld env_config.json (not trained on `enfold collect` data)")
        config = MetaWorldConfig.from_dict({**recorded["config"], "max_episode_steps": args.max_steps})
        name = Path(checkpoint).resolve().parent.name
        for task in args.tasks:
            outcomes = []
            with MetaWorldEnv(task, config) as env:
                recording = RecordingEnv(env)
                for index, seed in enumerate(seeds):
                    record = run_episode(policy, recording, seed, replan, args.max_steps, index=index)
                    outcomes.append((record.success, episode_geometry(task, np.stack(recording.raw))))
            print(row(name, task, outcomes, [g for success, g in outcomes if not success], args.moved))


if __name__ == "__main__":
    main()
