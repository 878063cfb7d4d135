"""`enfold collect --benchmark metaworld-mt10`: scripted-expert demonstrations of MT10 as a LeRobot v3.0 dataset.

Episodes are rolled out in worker processes (rendering is the cost), the next task's first round queued before this
process reads and encodes the current one's, so that the workers keep rolling meanwhile, and written in (task, seed)
order, so the same arguments give the same dataset. Failed demonstrations are dropped, counted and replaced by the
next seed. Seeds are recorded in meta/enfold_collection.json; evaluation draws from a disjoint range.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm.auto import tqdm

from ..data.lerobot import LeRobotWriter
from .metaworld import (
    ALL_TASKS,
    DEFAULT_SCENE_FOVY,
    MT10_TASKS,
    NOISE_HOLD_STEPS,
    MetaWorldConfig,
    check_action_noise,
)

COLLECTION_SEEDS = range(0, 1_000_000)  # evaluation seeds start at 1_000_000: never an initial state seen in training
SEEDS_PER_TASK = 10_000  # task i (of ALL_TASKS, MT10 first) draws its seeds from [i * SEEDS_PER_TASK, (i + 1) * ...)
MAX_ATTEMPTS_FACTOR = 3  # give up on a task after this many times the requested demos
LOSSLESS_CRF, LOSSLESS_PIX_FMT = 0, "yuv444p"


@dataclass
class CollectionReport:
    output: str
    demos_kept: int = 0
    demos_dropped: int = 0
    frames: int = 0
    wall_s: float = 0.0
    per_task: dict[str, dict[str, int]] = field(default_factory=dict)
    dropped: list[dict] = field(default_factory=list)


def _worker_rollout(job: tuple[str, int, MetaWorldConfig, float]):
    """Runs in a worker process: one expert episode (the env of the last task is kept for the next job)."""
    from .metaworld import MetaWorldEnv, rollout_expert

    task, seed, config, action_noise = job
    cached = getattr(_worker_rollout, "env", None)
    if cached is None or cached.task != task or cached.config != config:
        if cached is not None:
            cached.close()
        cached = _worker_rollout.env = MetaWorldEnv(task, config)
    return rollout_expert(task, seed, config, env=cached, action_noise=action_noise), cached.fps


def collect_metaworld(
    output: str | Path,
    demos_per_task: int = 10,
    tasks: Sequence[str] | None = None,
    views: Sequence[str] = ("scene", "gripper"),
    image_size: tuple[int, int] = (64, 64),
    max_episode_steps: int = 300,
    seed: int = 0,
    workers: int = 2,
    vcodec: str = "h264",
    crf: int = LOSSLESS_CRF,
    pix_fmt: str = LOSSLESS_PIX_FMT,
    scene_fovy: float | None = DEFAULT_SCENE_FOVY,
    scene_lookat: tuple[float, float, float] | None = None,
    side_fovy: float | None = None,
    side_lookat: tuple[float, float, float] | None = None,
    render_scale: int = 1,
    action_repeat: int = 1,
    actions: bool = True,
    action_noise: float = 0.0,
    task_demos: Mapping[str, int] | None = None,
) -> CollectionReport:
    """``crf``/``pix_fmt`` default to lossless H.264: evaluation feeds the policy raw renders, so training frames
    that keep the 1-3 pixel targets are the same images (LeRobot's crf 30 4:2:0 loses them at 64x64); the files stay
    small (~0.1 MB per demonstration). The cameras' settings (``scene_fovy``, ``scene_lookat``, ``side_*``),
    ``render_scale`` and ``action_repeat`` (the dataset's rate is then 80 / k fps) go to `MetaWorldConfig` and are
    recorded in meta/enfold_collection.json, from which training copies them to the control export for evaluation.
    ``actions=False`` leaves the action feature out: a pool of action-free video (`enfold train --video-dataset`).
    ``action_noise`` > 0 perturbs the executed hand motion while recording the expert's action (`rollout_expert`);
    a noisy demonstration that fails is dropped and replaced like any other. ``task_demos`` gives some tasks
    another number of demonstrations than ``demos_per_task`` (task i's seeds stay i * SEEDS_PER_TASK + seed + k,
    so a task's first n demonstrations are the same whatever its count)."""
    tasks = list(tasks or MT10_TASKS)
    unknown = [t for t in tasks if t not in ALL_TASKS]
    if unknown:
        raise ValueError(
            f"unknown MetaWorld tasks {unknown}; MT10's are {list(MT10_TASKS)} "
            "(all 50: enfold.envs.metaworld.ALL_TASKS)"
        )
    if demos_per_task < 1:
        raise ValueError("demos_per_task must be at least 1")
    counts = demo_counts(tasks, demos_per_task, task_demos)
    check_action_noise(action_noise)  # before any worker starts
    if not 0 <= seed < SEEDS_PER_TASK - MAX_ATTEMPTS_FACTOR * max(counts.values()):
        raise ValueError(f"seed must leave room in [0, {SEEDS_PER_TASK}) for the task's attempts")
    height, width = image_size
    env_config = MetaWorldConfig(
        views=tuple(views),
        image_size=(height, width),
        max_episode_steps=max_episode_steps,
        scene_fovy=scene_fovy,
        scene_lookat=None if scene_lookat is None else tuple(scene_lookat),
        side_fovy=side_fovy,
        side_lookat=None if side_lookat is None else tuple(side_lookat),
        render_scale=render_scale,
        action_repeat=action_repeat,
    )
    features = {
        **{f"observation.images.{view}": {"dtype": "video", "shape": [height, width, 3]} for view in views},
        "observation.state": {"dtype": "float32", "shape": [4], "names": ["hand_x", "hand_y", "hand_z", "gripper"]},
        "action": {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "gripper"]},
    }
    if not actions:
        del features["action"]
    report = CollectionReport(output=str(output))
    start = time.perf_counter()
    writer: LeRobotWriter | None = None
    episodes_meta = []
    context = multiprocessing.get_context("spawn")  # a fresh GL context per worker, nothing inherited by fork()
    try:
        with (
            context.Pool(workers) as pool,
            tqdm(total=sum(counts.values()), desc="collect MetaWorld", unit="demo") as bar,
        ):
            rollout = (env_config, action_noise)
            queued = _first_round(pool, tasks[0], counts[tasks[0]], seed, rollout)
            for index, task in enumerate(tasks):
                first_round = queued
                if index + 1 < len(tasks):  # one task ahead: enough to keep the workers busy, at most its results held
                    queued = _first_round(pool, tasks[index + 1], counts[tasks[index + 1]], seed, rollout)
                kept, attempts = _collect_task(pool, bar, task, counts[task], seed, rollout, report, first_round)
                if kept and writer is None:
                    writer = LeRobotWriter(
                        output,
                        fps=kept[0][1],
                        features=features,
                        robot_type="sawyer",
                        vcodec=vcodec,
                        crf=crf,
                        pix_fmt=pix_fmt,
                    )
                for episode, _ in kept:
                    frames = {f"observation.images.{v}": episode.views[v] for v in views}
                    frames["observation.state"] = episode.state
                    if actions:
                        frames["action"] = episode.action
                    index = writer.add_episode(frames, episode.instruction)
                    episodes_meta.append(
                        {
                            "episode_index": index,
                            "task": task,
                            "seed": episode.seed,
                            "length": len(episode),
                            "first_success": episode.first_success,
                        }
                    )
                    report.frames += len(episode)
                report.per_task[task] = {"kept": len(kept), "attempts": attempts}
                report.demos_kept += len(kept)
    except BaseException as err:
        if writer is not None:
            writer.abort(f"{type(err).__name__}: {err}")
        raise
    report.wall_s = time.perf_counter() - start
    if writer is None or report.demos_kept == 0:
        raise RuntimeError("no demonstration succeeded; nothing was written")
    sidecar = {
        "benchmark": "metaworld-mt10",
        "views": list(views),
        "image_size": [height, width],
        "max_episode_steps": max_episode_steps,
        "env_config": asdict(env_config),  # what evaluation must render to show the policy the same images
        "video": {"vcodec": vcodec, "crf": crf, "pix_fmt": pix_fmt},
        "actions": actions,
        "action_noise": {"std": action_noise, "hold_steps": NOISE_HOLD_STEPS},
        "episodes": episodes_meta,
        **asdict(report),
    }
    writer.finalize(extra_meta={"enfold_collection.json": sidecar})
    return report


def demo_counts(tasks: Sequence[str], demos_per_task: int, task_demos: Mapping[str, int] | None) -> dict[str, int]:
    """Demonstrations to collect per task: ``demos_per_task``, or a task's own number in ``task_demos``."""
    task_demos = dict(task_demos or {})
    stray = sorted(set(task_demos) - set(tasks))
    if stray:
        raise ValueError(f"task_demos names tasks {stray} that are not collected (tasks: {list(tasks)})")
    low = {task: n for task, n in task_demos.items() if not isinstance(n, int) or n < 1}
    if low:
        raise ValueError(f"task_demos must give each task at least 1 demonstration, got {low}")
    return {task: task_demos.get(task, demos_per_task) for task in tasks}


def _first_seed(task: str, seed: int) -> int:
    return list(ALL_TASKS).index(task) * SEEDS_PER_TASK + seed  # MT10 tasks keep indices 0..9


def _first_round(pool, task: str, demos: int, seed: int, rollout: tuple[MetaWorldConfig, float]) -> Iterator:
    """The task's first `demos` seeds, queued now (`imap` dispatches at once; results come in seed order)."""
    start = _first_seed(task, seed)
    return pool.imap(_worker_rollout, [(task, start + i, *rollout) for i in range(demos)])


def _collect_task(
    pool,
    bar,
    task: str,
    demos: int,
    seed: int,
    rollout: tuple[MetaWorldConfig, float],
    report: CollectionReport,
    first_round: Iterator,
) -> tuple[list, int]:
    """`demos` successful episodes of one task, sorted by seed; failures are counted and replaced by later seeds."""
    next_seed, attempts = _first_seed(task, seed) + demos, demos
    kept, results = [], first_round
    while True:
        for episode, fps in results:
            if episode.success:
                kept.append((episode, fps))
                bar.update(1)
            else:
                report.demos_dropped += 1
                report.dropped.append({"task": task, "seed": episode.seed, "length": len(episode)})
            bar.set_postfix(task=task, kept=report.demos_kept + len(kept), dropped=report.demos_dropped)
        wanted = min(demos - len(kept), MAX_ATTEMPTS_FACTOR * demos - attempts)
        if wanted <= 0:
            break
        results = pool.imap(_worker_rollout, [(task, next_seed + i, *rollout) for i in range(wanted)])
        next_seed, attempts = next_seed + wanted, attempts + wanted
    return sorted(kept, key=lambda item: item[0].seed), attempts
