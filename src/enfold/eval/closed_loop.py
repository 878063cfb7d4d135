"""`enfold eval` and `evaluate`: closed-loop success of a control export on an embedded simulated benchmark.

The protocol is the paper's: each episode starts from the initial state its seed fixes, the policy predicts a full
action chunk from the latest observation and instruction, the first ``replan`` actions run, and it replans until the
task succeeds or the step limit. Episode seeds are ``seed + index`` within each task (the same for every policy, and
for MetaWorld never below 1,000,000, so never an initial state that collection used), and they are written to
results.json so that another policy can be evaluated on exactly the same initial states (``--seeds-from``).

Only the control export (encoder + action head + normalization) is loaded; the environment renders the policy's own
views at the policy's resolution, and a checkpoint whose views, state or action sizes do not fit the benchmark is
refused before any worker starts, naming both sides.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import importlib.util
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..models.config import check_noise_scale, check_sampling_steps
from ..policy import read_env_config
from .pool import Fault
from .report import EvalResult
from .resume import EpisodeLog, checkpoint_digest
from .rollout import EpisodeJob, EvalError, EvalSetupError, RolloutSettings, load_policy, run_jobs, warm_up

ENVS = ("metaworld-mt10", "libero")
DEFAULT_SEED = 1_000_000  # == enfold.envs.collect.COLLECTION_SEEDS.stop, checked in _metaworld()
DEFAULT_EPISODES_PER_TASK = 10


@dataclass(frozen=True)
class SimulatorFactory:
    """Builds one benchmark environment per task in a worker.

    It holds the environment's config as its class path and field values, not as the object, so that unpickling it
    in a spawned worker imports nothing: a simulator whose import fails (an invalid MUJOCO_GL, say) then fails here,
    inside the worker's error handling, with the message below.
    """

    benchmark: str
    module: str  # holds env_class and config_class
    env_class: str
    config_class: str
    config_fields: tuple[tuple[str, Any], ...]

    @classmethod
    def of(cls, benchmark: str, module: str, env_class: str, config: Any) -> SimulatorFactory:
        fields = tuple((f.name, getattr(config, f.name)) for f in dataclasses.fields(config))
        return cls(benchmark, module, env_class, type(config).__name__, fields)

    @property
    def settings(self) -> dict[str, Any]:
        """The environment config's fields (JSON-friendly)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.config_fields}

    def config(self) -> Any:
        return getattr(importlib.import_module(self.module), self.config_class)(**dict(self.config_fields))

    def __call__(self, task: str) -> Any:
        try:
            module = importlib.import_module(self.module)
            return getattr(module, self.env_class)(task, self.config())
        except Exception as err:
            raise EvalSetupError(simulator_failure(self.benchmark, task, err)) from err


def simulator_failure(benchmark: str, task: str | None, err: BaseException) -> str:
    """The message for a simulator that does not start: the error, the rendering backend tried, how to fix it."""
    from ..envs.rendering import INSTALL_HINT

    backend = os.environ.get("MUJOCO_GL")
    chosen = getattr(sys.modules.get("enfold.envs.metaworld"), "GL_BACKEND", None)
    tried = (
        f"MuJoCo rendering backend MUJOCO_GL={backend!r}"
        if backend
        else "no MuJoCo rendering backend could be chosen (MUJOCO_GL unset)"
    )
    if chosen and chosen != backend:
        tried += f" (enfold chose {chosen!r})"
    where = f" for task {task!r}" if task else ""
    return f"the {benchmark} simulator failed to start{where} with {tried}: {type(err).__name__}: {err}; {INSTALL_HINT}"


@dataclass(frozen=True)
class _Benchmark:
    name: str
    tasks: Mapping[str, str]  # task -> instruction
    min_seed: int
    factory: SimulatorFactory
    groups: Mapping[str, Sequence[str]] = dataclasses.field(default_factory=dict)  # e.g. a LIBERO suite -> its tasks


def _benchmark(env: str, policy_config: Any, checkpoint: Path, max_steps: int | None, env_config: Any) -> _Benchmark:
    if env == "metaworld-mt10":
        return _metaworld(policy_config, checkpoint, max_steps, env_config)
    if env == "libero":
        return _libero(policy_config, checkpoint, max_steps, env_config)
    raise ValueError(f"unknown evaluation environment {env!r}; choose one of {list(ENVS)}")


def _policy_views(config: Any) -> dict[str, tuple[int, int]]:
    return {v.name: (v.height, v.width) for v in config.views}


def _check_fits(env: str, policy_config: Any, checkpoint: Path, module: Any) -> tuple[str, tuple[int, int]]:
    """Refuse a checkpoint whose views, state or action sizes are not the environment's, naming both sides.

    ``module`` is the environment module (VIEW_NAMES, STATE_DIM, ACTION_DIM). Returns the checkpoint's description
    and the one image size at which the environment renders every view.
    """
    views = _policy_views(policy_config)
    where = f"checkpoint {checkpoint} (preset {policy_config.name!r})"
    problems = []
    unknown = [name for name in views if name not in module.VIEW_NAMES]
    if unknown:
        problems.append(f"its views {list(views)} are not among the views {env} renders {list(module.VIEW_NAMES)}")
    sizes = sorted(set(views.values()))
    if len(sizes) > 1:
        problems.append(f"its views have different sizes {views}; {env} renders every view at one size")
    head = policy_config.action_head
    if head.state_dim != module.STATE_DIM:
        problems.append(f"state_dim {head.state_dim} vs {env}'s {module.STATE_DIM}")
    if head.action_dim != module.ACTION_DIM:
        problems.append(f"action_dim {head.action_dim} vs {env}'s {module.ACTION_DIM}")
    if problems:
        raise EvalSetupError(f"{where} does not fit {env}: " + "; ".join(problems))
    return where, sizes[0]


def _check_rendered(env_config: Any, views: Mapping[str, tuple[int, int]], where: str, env: str) -> None:
    rendered = {name: tuple(env_config.image_size) for name in env_config.views}
    if rendered != dict(views):
        raise EvalSetupError(
            f"the {env} config renders views {rendered} but {where} expects {dict(views)} (names and HxW must match)"
        )


def _metaworld(policy_config: Any, checkpoint: Path, max_steps: int | None, env_config: Any) -> _Benchmark:
    try:
        from ..envs import metaworld as mw
    except Exception as err:  # e.g. an invalid MUJOCO_GL makes `import mujoco` raise
        raise EvalSetupError(simulator_failure("metaworld-mt10", None, err)) from err
    from ..envs.collect import COLLECTION_SEEDS

    assert COLLECTION_SEEDS.stop == DEFAULT_SEED, "evaluation seeds must start where collection seeds end"
    where, size = _check_fits("metaworld-mt10", policy_config, checkpoint, mw)
    views = _policy_views(policy_config)
    recorded = read_env_config(checkpoint)
    if env_config is None and recorded is not None and recorded["benchmark"] == "metaworld-mt10":
        # render what the training data showed (camera, field of view); views, size and step limit are this run's
        per_run = ("views", "image_size", "max_episode_steps")
        rendering = {k: v for k, v in recorded["config"].items() if k not in per_run}
        env_config = mw.MetaWorldConfig.from_dict({"views": list(views), "image_size": list(size), **rendering})
    env_config = _env_config("metaworld-mt10", mw.MetaWorldConfig, env_config, views, size, where, max_steps)
    factory = SimulatorFactory.of("metaworld-mt10", mw.__name__, "MetaWorldEnv", env_config)
    return _Benchmark("metaworld-mt10", mw.MT10_TASKS, COLLECTION_SEEDS.stop, factory)


def _env_config(
    env: str,
    kind: type,
    env_config: Any,
    views: Mapping[str, tuple[int, int]],
    size: Any,
    where: str,
    max_steps: int | None,
) -> Any:
    """The benchmark's env config: built to render the policy's views at its size, or the caller's, checked."""
    if env_config is None:
        env_config = kind(views=tuple(views), image_size=size)
    elif not isinstance(env_config, kind):
        raise TypeError(f"env_config for {env} must be a {kind.__name__}, got {type(env_config).__name__}")
    _check_rendered(env_config, views, where, env)
    if max_steps is not None:
        env_config = dataclasses.replace(env_config, max_episode_steps=max_steps)
    return env_config


def _libero(policy_config: Any, checkpoint: Path, max_steps: int | None, env_config: Any) -> _Benchmark:
    """LIBERO through enfold.envs.libero (``LiberoEnv(task, LiberoConfig)``); a suite name stands for its tasks.

    Seeds pick the benchmark's fixed initial states (``seed % 50``), so 50 episodes from any base cover each once.
    """
    if importlib.util.find_spec("enfold.envs.libero") is None:
        raise EvalError(
            "--env libero is not available yet: this installation has no enfold.envs.libero (the LIBERO environment); "
            "evaluate on metaworld-mt10 meanwhile"
        )
    try:
        from ..envs import libero
    except Exception as err:
        raise EvalSetupError(simulator_failure("libero", None, err)) from err
    missing = libero.libero_missing()
    if missing:
        raise EvalSetupError(f"the LIBERO simulator is not installed: {missing}")
    where, size = _check_fits("libero", policy_config, checkpoint, libero)
    views = _policy_views(policy_config)
    env_config = _env_config("libero", libero.LiberoConfig, env_config, views, size, where, max_steps)
    factory = SimulatorFactory.of("libero", libero.__name__, "LiberoEnv", env_config)
    suites = {
        suite: [libero.task_key(suite, i) for i in range(len(names))] for suite, names in libero.SUITE_TASKS.items()
    }
    return _Benchmark("libero", libero.LIBERO_TASKS, 0, factory, suites)


def resolve_checkpoint(path: str | Path) -> Path:
    """The control export to load: PATH itself, or PATH/control when PATH is a run directory."""
    path = Path(path)
    if not (path / "config.json").is_file() and (path / "control" / "config.json").is_file():
        return path / "control"
    return path


def default_output(checkpoint: str | Path, env: str) -> Path:
    """RUN_DIR/eval/ENV for RUN_DIR/control (or CHECKPOINT/eval/ENV for any other directory)."""
    control = resolve_checkpoint(checkpoint)
    return (control.parent if control.name == "control" else control) / "eval" / env


def evaluate(
    checkpoint: str | Path,
    env: str = "metaworld-mt10",
    tasks: Sequence[str] | None = None,
    episodes_per_task: int = DEFAULT_EPISODES_PER_TASK,
    replan: int | None = None,
    workers: int = 2,
    seed: int = DEFAULT_SEED,
    max_episode_steps: int | None = None,
    output: str | Path | None = None,
    videos: int = 0,
    device: str = "cpu",
    progress: bool = True,
    seeds: Mapping[str, Sequence[int]] | None = None,
    env_config: Any | None = None,
    episode_timeout_s: float | None = None,
    faults: Sequence[Fault] = (),
    noise_scale: float | None = None,
    demonstration_seeds: bool = False,
    sampling_steps: int | None = None,
) -> EvalResult:
    """Evaluate a control export closed-loop; results.json, results.md and videos go to ``output`` if given.

    ``replan`` defaults to the checkpoint preset's ``temporal.replan_steps`` (the paper's 10); ``max_episode_steps``
    to the benchmark's (``MetaWorldConfig.max_episode_steps``), or ``env_config``'s. ``seeds`` (task -> episode
    seeds, e.g. ``EvalResult.seeds()`` of an earlier run) replaces ``tasks``, ``episodes_per_task`` and ``seed``.
    ``videos`` records the first N episodes of every task. ``workers=0`` runs the episodes in this process; with
    workers, a script must call this under ``if __name__ == "__main__":`` (they are spawned), and
    ``episode_timeout_s`` kills a worker whose episode hangs (the episode is retried once).

    With an ``output``, each finished episode is appended to OUTPUT/episodes.jsonl as it comes in
    (`enfold.eval.resume`): an evaluation that was interrupted and is run again into the same output keeps its
    finished episodes and runs only the others; one with another checkpoint or settings is refused. ``faults`` are
    the tests' injected failures (`enfold.eval.pool.Fault`). ``noise_scale`` overrides the export's
    `action_head.noise_scale` (the action flow's initial noise times this; 0: deterministic chunks), and
    ``sampling_steps`` its `action_head.sampling_steps` (Euler steps per chunk: fewer is faster, coarser).
    ``demonstration_seeds`` allows seeds below the evaluation range: the initial states demonstrations were
    collected from, to measure how well a policy reproduces its own training episodes (a fit, not a score).
    """
    started = time.perf_counter()
    if noise_scale is not None:
        check_noise_scale(noise_scale)  # before loading anything
    if sampling_steps is not None:
        check_sampling_steps(sampling_steps)
    checkpoint = resolve_checkpoint(checkpoint)
    policy = load_policy(checkpoint, device, noise_scale, sampling_steps)
    config = policy.config
    noise_scale, sampling_steps = policy.noise_scale, policy.sampling_steps
    bench = _benchmark(env, config, checkpoint, max_episode_steps, env_config)
    if seeds is not None:
        seeds = {task: [int(s) for s in task_seeds] for task, task_seeds in seeds.items()}
        tasks = list(seeds)
    tasks = [t for name in tasks for t in bench.groups.get(name, [name])] if tasks else list(bench.tasks)
    unknown = [task for task in tasks if task not in bench.tasks]
    if unknown:
        groups = f" (or groups {list(bench.groups)})" if bench.groups else ""
        raise ValueError(f"unknown {env} tasks {unknown}; valid tasks{groups}: {list(bench.tasks)}")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks {tasks} name a task twice")
    if seeds is None:
        if episodes_per_task < 1:
            raise ValueError(f"episodes_per_task must be at least 1, got {episodes_per_task}")
        seeds = {task: [seed + i for i in range(episodes_per_task)] for task in tasks}
    low = min(s for task_seeds in seeds.values() for s in task_seeds) if any(seeds.values()) else bench.min_seed
    if low < bench.min_seed and not demonstration_seeds:
        raise ValueError(
            f"evaluation seeds must be >= {bench.min_seed} on {env} (lower seeds are the initial states that "
            f"demonstrations were collected from), got {low}"
        )
    if any(len(set(s)) != len(s) or not s for s in seeds.values()):
        raise ValueError("every task needs at least one episode seed, none repeated")
    horizon = config.temporal.action_horizon  # the length of the chunks the action head predicts
    replan = config.temporal.replan_steps if replan is None else replan
    if not 1 <= replan <= horizon:
        raise ValueError(
            f"replan must be within [1, {horizon}] (the policy predicts {horizon}-step chunks), got {replan}"
        )
    if videos < 0:
        raise ValueError(f"videos must be >= 0, got {videos}")
    if videos and output is None:
        raise ValueError("videos need an output directory")
    max_steps = bench.factory.settings.get("max_episode_steps")  # None: each task's own limit (LIBERO's suites)
    output_dir = Path(output) if output is not None else None
    settings = RolloutSettings(
        checkpoint=str(checkpoint),
        env_factory=bench.factory,
        replan=replan,
        max_steps=max_steps,
        device=device,
        video_dir=str(output_dir / "videos") if output_dir is not None and videos else None,
        noise_scale=noise_scale,
        sampling_steps=sampling_steps,
    )
    jobs = [
        EpisodeJob(task, index, episode_seed, record_video=index < videos)
        for task in tasks
        for index, episode_seed in enumerate(seeds[task])
    ]
    log = None
    if output_dir is not None:
        identity = {
            "checkpoint_sha256": checkpoint_digest(checkpoint),
            "env": env,
            "env_config": bench.factory.settings,
            "replan": replan,
            "max_episode_steps": max_steps,
            "device": device,
            "videos_per_task": videos,
            "seeds": seeds,
            **({"noise_scale": noise_scale} if noise_scale != 1.0 else {}),  # earlier logs stay resumable
            **({"sampling_steps": sampling_steps} if sampling_steps != config.action_head.sampling_steps else {}),
        }
        log = EpisodeLog(output_dir, identity)  # refuses an output holding another evaluation's episodes
    finished = dict(log.records) if log is not None else {}
    todo = [job for job in jobs if job.key not in finished]
    if workers == 0:
        warm_up(policy)
    else:
        policy = None  # each worker loads its own copy; this one only checked that the checkpoint loads
    try:
        outcome = run_jobs(
            todo,
            settings,
            workers,
            progress,
            f"eval {env}",
            policy,
            episode_timeout_s,
            faults=faults,
            on_record=log.append if log is not None else None,
        )
    finally:
        if log is not None:
            log.close()
    ran = {(r.task, r.index): r for r in outcome.records}
    records = [finished.get(job.key) or ran[job.key] for job in jobs if job.key in finished or job.key in ran]
    described = {
        "checkpoint": str(checkpoint),
        "env": env,
        "preset": config.name,
        "tasks": tasks,
        "episodes_per_task": max(len(s) for s in seeds.values()),
        "seed": min(seeds[tasks[0]]),
        "seeds": seeds,
        "replan": replan,
        "noise_scale": noise_scale,
        "sampling_steps": sampling_steps,
        "horizon": horizon,
        "max_episode_steps": max_steps,
        "views": {v.name: [v.height, v.width] for v in config.views},
        "env_config": bench.factory.settings,
        "workers": workers,
        "torch_threads_per_worker": 1,
        "device": device,
        "gl_backend": os.environ.get("MUJOCO_GL"),
        "videos_per_task": videos,
        "resumed_episodes": len(finished),  # finished by an earlier, interrupted run into this output
    }
    result = EvalResult.build(
        described,
        tasks,
        records,
        outcome.retries,
        outcome.errors,
        time.perf_counter() - started,
        str(output_dir) if output_dir is not None else None,
    )
    if output_dir is not None:
        result.save(output_dir)
    return result


def demonstration_seeds(dataset: str | Path) -> dict[str, list[int]]:
    """Task -> the seeds of a collected dataset's demonstrations, in episode order (meta/enfold_collection.json)."""
    from ..data.lerobot import LeRobotDataset

    record = LeRobotDataset(dataset).extra_meta("enfold_collection.json")
    if record is None or not record.get("episodes"):
        raise ValueError(f"{dataset}: no meta/enfold_collection.json with episodes (written by `enfold collect`)")
    seeds: dict[str, list[int]] = {}
    for episode in record["episodes"]:
        seeds.setdefault(episode["task"], []).append(int(episode["seed"]))
    return seeds


# --- the command ------------------------------------------------------------------------------------------------------


def _handler(args: argparse.Namespace) -> int:
    seeds = None
    if args.seeds_from and args.demonstration_seeds:
        raise ValueError("--seeds-from and --demonstration-seeds each give the episodes' seeds: pass one")
    source = args.seeds_from or args.demonstration_seeds
    if args.demonstration_seeds:
        seeds = demonstration_seeds(args.demonstration_seeds)
    if args.seeds_from:
        seeds = EvalResult.load(args.seeds_from).seeds()
    if seeds is not None and args.tasks:
        missing = [t for t in args.tasks if t not in seeds]
        if missing:
            raise ValueError(f"{source} has no seeds for tasks {missing} (it has {list(seeds)})")
        seeds = {t: seeds[t] for t in args.tasks}
    output = args.output or default_output(args.checkpoint, args.env)
    from ..io import lock_directory

    with lock_directory(output):  # one evaluation per results directory (refused at once, naming the holder)
        return _evaluate_and_print(args, seeds, output)


def _evaluate_and_print(args: argparse.Namespace, seeds: Mapping[str, Sequence[int]] | None, output: Path) -> int:
    result = evaluate(
        args.checkpoint,
        env=args.env,
        tasks=args.tasks,
        episodes_per_task=args.episodes_per_task,
        replan=args.replan,
        workers=args.workers,
        seed=args.seed,
        max_episode_steps=args.max_steps,
        output=output,
        videos=args.videos,
        device=args.device,
        progress=not args.no_progress,
        seeds=seeds,
        episode_timeout_s=args.episode_timeout,
        noise_scale=args.noise_scale,
        demonstration_seeds=bool(args.demonstration_seeds),
        sampling_steps=args.sampling_steps,
    )
    for task, s in result.per_task.items():
        rate = "n/a" if s.success_rate is None else f"{100 * s.success_rate:5.1f}%"
        interval = "" if s.ci_low is None else f" [{100 * s.ci_low:.1f}, {100 * s.ci_high:.1f}]"
        print(f"{task:28s} {s.successes:3d}/{s.episodes:<3d} {rate}{interval}")
    o = result.overall
    overall = "n/a"
    if o.success_rate is not None:
        overall = f"{100 * o.success_rate:.1f}% [{100 * o.ci_low:.1f}, {100 * o.ci_high:.1f}]"
    model = "n/a" if result.model_ms.mean is None else f"{result.model_ms.mean:.1f}"
    wall = "n/a" if result.wall_ms.mean is None else f"{result.wall_ms.mean:.1f}"
    print(
        f"overall {o.successes}/{o.episodes} {overall}; {model} ms model / {wall} ms wall per chunk; "
        f"{result.steps_per_s:.1f} steps/s; results in {output}/results.md"
    )
    if result.retries:
        print(f"{len(result.retries)} episode runs failed and were retried (listed in results.md)")
    if not result.complete:
        print(f"INCOMPLETE: {len(result.errors)} episodes failed twice and are excluded from the rates (results.md)")
        return 1
    return 0


def add_command(sub: argparse._SubParsersAction) -> None:
    """Register ``enfold eval``."""
    parser = sub.add_parser(
        "eval",
        help="closed-loop success of a control export on a simulated benchmark",
        description=__doc__.split("\n\n")[0],
    )
    parser.add_argument("--checkpoint", required=True, help="RUN_DIR/control (or RUN_DIR) of a trained policy")
    parser.add_argument("--env", default="metaworld-mt10", choices=list(ENVS))
    parser.add_argument("--tasks", nargs="+", help="a subset of the benchmark's tasks (default: all)")
    parser.add_argument("--episodes-per-task", type=int, default=DEFAULT_EPISODES_PER_TASK)
    parser.add_argument(
        "--replan", type=int, help="actions executed per predicted chunk (default: the export's temporal.replan_steps)"
    )
    parser.add_argument(
        "--noise-scale",
        type=float,
        help="the action flow's initial noise times this, in [0, 1] (0: deterministic chunks; default: the "
        "export's action_head.noise_scale)",
    )
    parser.add_argument(
        "--sampling-steps",
        type=int,
        help="Euler steps of the action flow per chunk (default: the export's action_head.sampling_steps; fewer "
        "is faster)",
    )
    parser.add_argument("--workers", type=int, default=2, help="rollout processes (0: run in this process)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="episode seed = this + index within the task")
    parser.add_argument("--seeds-from", help="a results.json whose episode seeds to reuse (same initial states)")
    parser.add_argument(
        "--demonstration-seeds",
        metavar="DATASET",
        help="evaluate on the initial states this collected dataset's demonstrations started from (how well the "
        "policy reproduces its training episodes; not a score)",
    )
    parser.add_argument("--max-steps", type=int, help="episode step limit (default: the benchmark's)")
    parser.add_argument("--output", help="results directory (default: RUN_DIR/eval/ENV)")
    parser.add_argument("--videos", type=int, default=1, help="episodes per task recorded as mp4")
    parser.add_argument(
        "--episode-timeout", type=float, help="seconds after which a hung episode's worker is killed and it is retried"
    )
    parser.add_argument("--device", default="cpu", help="torch device of the policy in each worker")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_handler)
