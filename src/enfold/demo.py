"""`enfold demo`: the whole method end to end on the embedded MetaWorld MT10 benchmark, on a CPU.

Stages, each a library call that is also its own command, each written atomically to its own directory under the
output, so that re-running the demo reuses every finished stage (and resumes an interrupted training run):

  1. collect      scripted-expert demonstrations (``enfold collect``)                       -> data/
  2. pool         more seeds of the same tasks, used as video only (the teacher's data)      -> pool/
  3. vae          the tiny Wan VAE trained on the dataset's frames (``enfold train-vae``)    -> vae/
  4. cache        frozen-VAE clip latents and instruction embeddings (``enfold cache``)      -> cache/, pool-cache/
  5. warmup       the teacher's pretraining: the video-only generator on the pool's video     -> warmup/
                  (without a pool, the demonstrations') (``enfold train --stage generator-warmup``)
  6. enfold       tiny Enfold: G2R + R2G + detached action head, from the warmed-up teacher  -> enfold/
  7. action-only  the same budget and seeds, action loss training the encoder (``--variant``) -> action-only/
  8. eval         closed-loop MT10 evaluation of both control exports (``enfold eval``)      -> eval/<run>/
  9. imagine      imagined futures next to real ones, from the full Enfold checkpoint        -> imagination/
 10. report       report.md: stage times, success table, loss curves, imagination strip

Stages 2 and 5 run where the budget asks for them (``pool_demos_per_task``, ``warmup_steps_generator``). Stage 7
needs neither the VAE nor the caches: with ``DemoBudget.lane`` it trains and evaluates action-only in a spawned
process of its own (one torch thread, messages in lane.log) while stages 3-6 run on the other core, and the report
keeps its time out of the total; Enfold's training takes both cores once the lane has ended.

The budget (``DemoBudget``) sets the number of demonstrations, training steps and evaluation episodes; ``default`` is
sized for about 20 minutes on 2 CPU cores (measured: README), ``long`` for about 2 hours, ``smoke`` for tests.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .bench.machine import Interval, cpu_name
from .io import write_text_atomic

STAGES = ("collect", "pool", "vae", "cache", "warmup", "enfold", "action-only", "eval", "imagine", "report")
POOL_SEED_OFFSET = 5_000  # the pool's seeds of task i start at i * SEEDS_PER_TASK + 5000, past the demonstrations
RUNS = ("enfold", "action-only")  # the two policies trained and evaluated
STAGE_LOG = "stages.json"
LANE_LOG, LANE_OUT = "stages-action-only.json", "lane.log"  # the action-only lane's stage times and messages


@dataclass(frozen=True)
class DemoBudget:
    """How much work each stage does; the same steps, batch and seeds for both policies."""

    name: str
    tasks: tuple[str, ...] | None = None  # None: all ten MT10 tasks
    demos_per_task: int = 10
    task_demos: tuple[tuple[str, int], ...] = ()  # (task, n): these tasks get n demonstrations instead
    action_noise: float = 0.0  # the demonstrations' executed hand motion + this noise, the expert's action the label
    pool_demos_per_task: int = 0  # expert videos of other seeds for the teacher (their actions are never read)
    vae_image_steps: int = 300
    vae_clip_steps: int = 0
    vae_batch_size: int = 8
    vae_eval_clips: int = 8  # held-out clips of the PSNR check (before and after; 9 frames each, not cheap)
    vae_stats_clips: int = 64  # clips of the latent statistics
    train_steps: int = 1500
    batch_size: int = 16
    learning_rate: float = 1e-3
    warmup_steps: int = 100
    ema_decay: float | None = None  # EMA of the control weights (encoder + action head), exported for evaluation
    warmup_steps_generator: int = 0  # the teacher's pretraining before joint training (0: the teacher starts fresh)
    head_steps: int = 0  # then a fresh action head over each policy's frozen encoder (--stage action-head), evaluated
    head_tail: float = 0.0  # the last this share of train_steps trains the action head alone (training.head_tail)
    episodes_per_task: int = 10
    max_episode_steps: int = 300
    replan_steps: int | None = None  # actions executed per chunk (None: the preset's)
    imagine_windows: int = 4
    workers: int = 2
    lane: bool = True  # train and evaluate action-only in a process of its own beside the VAE, cache and Enfold

    def scaled(self, factor: float) -> DemoBudget:
        """Training steps and evaluation episodes times `factor` (at least 1 each)."""
        return dataclasses.replace(
            self,
            name=f"{self.name}x{factor:g}",
            train_steps=max(1, round(self.train_steps * factor)),
            head_steps=round(self.head_steps * factor),
            vae_image_steps=max(1, round(self.vae_image_steps * factor)),
            episodes_per_task=max(1, round(self.episodes_per_task * factor)),
        )


BUDGETS: dict[str, DemoBudget] = {
    "smoke": DemoBudget(
        name="smoke",
        tasks=("reach-v3", "button-press-topdown-v3"),
        demos_per_task=2,
        action_noise=0.2,  # noisy demonstrations, the teacher's pool and warm-up run too, so that the chain is tested
        pool_demos_per_task=1,
        warmup_steps_generator=2,
        head_steps=2,
        head_tail=0.25,  # the last of the 4 steps trains the head alone
        vae_image_steps=4,
        vae_batch_size=4,
        vae_eval_clips=2,
        vae_stats_clips=8,
        train_steps=4,
        batch_size=4,
        warmup_steps=1,
        episodes_per_task=1,
        max_episode_steps=20,
        imagine_windows=2,
    ),
    # VAE: 600 image steps of batch 4 reach 19.4 dB in ~2 min (300 of batch 8, the same frames: 16.6 dB); the teacher
    # is not warmed up (measured +4 points [-5, +13] for ~7 min of pool collection, caching and warm-up). 1200 joint
    # steps then 600 of the action head alone cost what 1500 joint steps did: over three training seeds Enfold
    # 49.3% -> 52.3%, action-only 50.3% -> 53.0% (README, "The recipe").
    "default": DemoBudget(name="default", vae_image_steps=600, vae_batch_size=4, train_steps=1800, head_tail=0.333),
    "long": DemoBudget(
        name="long",
        demos_per_task=30,
        # 80 of each hard task: over two training seeds Enfold 75.0 / 70.0%, action-only 69.0 / 83.5% (at 30: 71.0
        # and 68.5%, one seed); a hand run on other seeds gave 75.0 / 69.5% and 78.5%; on machine C with the VAE at
        # lr 1e-3, 72.5 / 73.0% (README, "The demo's numbers")
        task_demos=(("peg-insert-side-v3", 80), ("pick-place-v3", 80), ("push-v3", 80), ("reach-v3", 80)),
        vae_image_steps=1600,
        vae_batch_size=4,
        # Enfold ran at 2.3-3.2 steps/s here: 10,000 of both policies passed two hours; 12,000 with this tail took
        # ~107 min and moved action-only +5.5 points, Enfold +1.0 (README, "The demo's numbers")
        train_steps=8000,
        batch_size=16,
        ema_decay=0.999,  # a ~1000-step average: over 8,000 steps it smooths the last eighth of the cosine schedule
        head_tail=0.333,  # as the default: the last third trains the action head alone
        episodes_per_task=20,
    ),
}


def resolve_budget(budget: str | float | DemoBudget) -> DemoBudget:
    """A named budget, a factor of the default one (e.g. "0.5"), or a DemoBudget as it is."""
    if isinstance(budget, DemoBudget):
        return budget
    if isinstance(budget, str) and budget in BUDGETS:
        return BUDGETS[budget]
    try:
        factor = float(budget)
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"budget must be one of {list(BUDGETS)} or a positive factor of 'default', got {budget!r}"
        ) from err
    if factor <= 0:
        raise ValueError(f"a budget factor must be positive, got {factor}")
    return BUDGETS["default"].scaled(factor)


def with_head_stage(plan: DemoBudget, head_steps: int | None) -> DemoBudget:
    """`plan` with a fresh action head trained `head_steps` steps over each policy's frozen encoder (0: none; None:
    the budget's own). The name says so, so a run with another head stage is not taken for this one."""
    if head_steps is not None and head_steps < 0:
        raise ValueError(f"head_steps must be at least 0, got {head_steps}")
    if head_steps is None or head_steps == plan.head_steps:
        return plan
    return dataclasses.replace(plan, name=f"{plan.name}+head{head_steps}", head_steps=head_steps)


def with_train_steps(plan: DemoBudget, train_steps: int | None) -> DemoBudget:
    """`plan` with `train_steps` training steps for each policy (None: the budget's own); `head_tail` stays a share
    of them. The name says so, as `with_head_stage`'s does."""
    if train_steps is not None and train_steps < 1:
        raise ValueError(f"train_steps must be at least 1, got {train_steps}")
    if train_steps is None or train_steps == plan.train_steps:
        return plan
    return dataclasses.replace(plan, name=f"{plan.name}+steps{train_steps}", train_steps=train_steps)


def with_task_demos(plan: DemoBudget, task_demos: Mapping[str, int] | None) -> DemoBudget:
    """`plan` with these tasks' own numbers of demonstrations (the others keep `demos_per_task`); the name lists
    them, as `with_train_steps`'s does, so that an output of other data is refused."""
    if not task_demos:
        return plan
    from .envs.collect import demo_counts
    from .envs.metaworld import MT10_TASKS

    counts = tuple(sorted({**dict(plan.task_demos), **dict(task_demos)}.items()))
    demo_counts(plan.tasks or MT10_TASKS, plan.demos_per_task, dict(counts))  # unknown tasks, counts below 1
    if counts == plan.task_demos:
        return plan
    named = "+".join(f"{task.removesuffix('-v3')}{n}" for task, n in sorted(task_demos.items()))
    return dataclasses.replace(plan, name=f"{plan.name}+demos-{named}", task_demos=counts)


def stage_seconds(entry: dict[str, Any]) -> str:
    """A stage's wall time for a report table; a stage another process finished (a copied run) has none."""
    return f"{entry['seconds']:.0f}" if "seconds" in entry else "not timed (another process)"


def stolen(entry: dict[str, Any]) -> str:
    """ ", 40% of the CPU taken by the host" where the host took at least 5% meanwhile, else nothing."""
    share = entry.get("cpu_steal")
    return f", {100 * share:.0f}% of the CPU taken by the host" if share is not None and share >= 0.05 else ""


def steal_cell(entry: dict[str, Any]) -> str:
    """The host's share of the CPU during a stage, for a report table ("" where it was not measured)."""
    share = entry.get("cpu_steal")
    return "" if share is None else f"{100 * share:.0f}%"


def steal_summary(stages: dict[str, dict[str, Any]]) -> str:
    """The host's share of the CPU over the timed stages, weighted by wall time: what a wall time was measured
    under (a virtual machine whose host runs other guests on its cores is slower for that alone)."""
    timed = [e for e in stages.values() if e.get("cpu_steal") is not None and e.get("seconds")]
    if not timed:
        return "CPU steal: not measured (no /proc/stat, or stages written before it was recorded)."
    share = sum(e["cpu_steal"] * e["seconds"] for e in timed) / sum(e["seconds"] for e in timed)
    return (
        f"Machine: {cpu_name()}, {os.cpu_count()} CPUs. The host took {100 * share:.0f}% of the CPU time during "
        f"the {len(timed)} stages this machine timed (steal, /proc/stat): wall times scale with what is left."
    )


class _StageLog:
    """stages.json: per stage, its wall time and whether this invocation ran it or reused it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.entries: dict[str, dict[str, Any]] = json.loads(path.read_text()) if path.is_file() else {}
        for entry in self.entries.values():  # written by an earlier invocation: what this one runs is marked anew
            entry["reused"] = True

    def run(self, name: str, done: Callable[[], bool], work: Callable[[], Any], say: Callable[[str], None]) -> None:
        if done():
            entry = self.entries.get(name, {})
            entry["reused"] = True
            self.entries[name] = entry
            took = f" in {entry['seconds']:.0f} s" if "seconds" in entry else " by another process"  # e.g. a copied run
            say(f"[{name}] reused (finished earlier{took})")
            self._save()
            return
        say(f"[{name}] ...")
        clock = Interval()
        work()
        seconds = clock.seconds()
        self.entries[name] = {
            "seconds": seconds,
            "reused": False,
            "finished_at": time.strftime("%Y-%m-%d %H:%M:%S"),
            "cpu_steal": clock.steal(),  # the host's share of the CPU meanwhile (None: unknown)
        }
        self._save()
        say(f"[{name}] done in {seconds:.0f} s{stolen(self.entries[name])}")

    def record(self, name: str, entry: dict[str, Any]) -> None:
        """An entry written by another log (the lane's)."""
        self.entries[name] = entry
        self._save()

    def _save(self) -> None:
        write_text_atomic(self.path, json.dumps(self.entries, indent=2) + "\n")


def run_demo(
    output: str | Path = "runs/demo",
    budget: str | float | DemoBudget = "default",
    seed: int = 0,
    progress: bool = True,
    say: Callable[[str], None] = print,
    head_steps: int | None = None,
    reproducible: bool = False,
    train_steps: int | None = None,
    task_demos: Mapping[str, int] | None = None,
) -> Path:
    """Run (or finish) every stage under `output`; returns the path of report.md. `head_steps` adds (or, at 0,
    removes) the action-head stage over each policy's frozen encoder; `train_steps` replaces the budget's;
    `task_demos` gives tasks their own numbers of demonstrations.
    `reproducible` keeps Enfold's training on one torch thread after the action-only lane has ended (it otherwise
    widens then, at a step that depends on timing, and two threads sum in another order), so that a rerun on the
    same machine exports the same weights."""
    from .io import lock_directory

    plan = with_task_demos(with_train_steps(resolve_budget(budget), train_steps), task_demos)
    plan = with_head_stage(plan, head_steps)
    output = Path(output)
    with lock_directory(output):  # one demo per output (a second is refused at once, naming the first)
        return _run_demo(output, plan, seed, progress, say, reproducible)


def _run_demo(
    output: Path, plan: DemoBudget, seed: int, progress: bool, say: Callable[[str], None], reproducible: bool = False
) -> Path:
    from .envs.collect import collect_metaworld

    settings = output / "demo.json"
    wanted = json.loads(json.dumps({"budget": dataclasses.asdict(plan), "seed": seed}))  # as the file holds it
    if settings.is_file():
        earlier = json.loads(settings.read_text())
        # A budget field added since that run was written did not exist then: that run used its default.
        defaults = {f.name: f.default for f in dataclasses.fields(DemoBudget) if f.default is not dataclasses.MISSING}
        earlier["budget"] = {**json.loads(json.dumps(defaults)), **earlier.get("budget", {})}
        if earlier != wanted:
            raise ValueError(
                f"{output} holds a demo run with other settings ({earlier}); use another --output or remove it"
            )
    else:
        settings.write_text(json.dumps(wanted, indent=2) + "\n")
    log = _StageLog(output / STAGE_LOG)
    say(f"enfold demo: budget {plan.name!r} -> {output}")
    data, pool, vae = output / "data", output / "pool", output / "vae"

    def collect(directory: Path, demos: int, offset: int, actions: bool = True) -> Callable[[], Any]:
        return lambda: collect_metaworld(
            directory,
            demos_per_task=demos,
            tasks=plan.tasks,
            task_demos=dict(plan.task_demos) if actions else None,  # the pool keeps one number for every task
            seed=seed + offset,
            workers=plan.workers,
            actions=actions,
            action_noise=plan.action_noise if actions else 0.0,  # the pool's video needs no labels to correct
        )  # at MetaWorld's own step limit: the experts need up to 250 steps

    log.run("collect", data.is_dir, collect(data, plan.demos_per_task, 0), say)
    if plan.pool_demos_per_task:  # video alone: the teacher's warm-up reads no actions
        log.run("pool", pool.is_dir, collect(pool, plan.pool_demos_per_task, POOL_SEED_OFFSET, actions=False), say)
    # The action-only policy needs neither the VAE nor the caches: with a lane it trains and is evaluated in a process
    # of its own, one thread, beside the one-thread VAE, cache and Enfold stages (2 cores: one thread per core is
    # the most work per second); Enfold's training takes the demo's thread count back once the lane has ended.
    lane = _start_lane(output, plan, seed, say) if plan.lane else None
    try:
        import torch

        from .eval.rollout import torch_threads

        widen = _threads_back_after(lane, threads=torch.get_num_threads(), reproducible=reproducible)
        with torch_threads(1) if lane else contextlib.nullcontext():
            log.run("vae", vae.is_dir, lambda: _train_vae(data, vae, plan, seed, progress), say)
            for name, dataset in (("cache", data), ("pool cache", pool if plan.pool_demos_per_task else None)):
                if dataset is not None:
                    cache = output / _cache_dir(dataset)
                    done = cache / "latents" / "manifest.json"
                    log.run(name, done.is_file, lambda d=dataset, c=cache: _cache(d, vae, c), say)
            if plan.warmup_steps_generator:
                warm = output / "warmup"
                log.run(
                    "warmup",
                    lambda: _finished(warm, plan.warmup_steps_generator, control=False),
                    lambda: _warmup(output, plan, seed, before_step=widen),
                    say,
                )
            _train_stage(log, output, "enfold", plan, seed, say, before_step=widen)
        if lane:
            _join_lane(lane, output, log, say)
    finally:
        if lane and lane.is_alive():  # the demo stopped (an error, Ctrl-C): the lane stops with it, resumable
            lane.terminate()
            lane.join()
    if not lane:  # no lane, or its stages were finished already (then this only logs them as reused)
        _train_stage(log, output, "action-only", plan, seed, say)
        _evaluate_stage(log, output, "action-only", plan, progress, say)
    _evaluate_stage(log, output, "enfold", plan, progress, say)
    imagined = output / "imagination" / "imagination.json"
    log.run("imagine", imagined.is_file, lambda: _imagine(output, plan, seed), say)
    report = output / "report.md"
    log.run("report", lambda: False, lambda: write_report(output), say)
    say(f"report: {report}")
    return report


def _train_stage(log: _StageLog, output: Path, run: str, plan: DemoBudget, seed: int, say: Callable, **kw) -> None:
    run_dir = output / run
    log.run(run, lambda: _finished(run_dir, plan.train_steps), lambda: _train(run_dir, run, plan, seed, **kw), say)
    if plan.head_steps:
        head = policy_dir(run_dir, plan)
        work = lambda: train_head(output, head, _variant(run), plan, seed, **kw)  # noqa: E731
        log.run(f"{run} head", lambda: _finished(head, plan.head_steps), work, say)


def _variant(run: str) -> str:
    """The objective a demo run trains: Enfold is the multi-level variant, action-only its own."""
    return "multi-level" if run == "enfold" else run


def policy_dir(run_dir: Path, plan: DemoBudget) -> Path:
    """The run whose control export is the policy evaluated: RUN/head, the action-head stage's, where the budget
    has one; else RUN itself."""
    return run_dir / "head" if plan.head_steps else run_dir


def _evaluate_stage(
    log: _StageLog,
    output: Path,
    run: str,
    plan: DemoBudget,
    progress: bool,
    say: Callable[[str], None],
    workers: int | None = None,  # None: the budget's
) -> None:
    result = output / "eval" / run / "results.json"
    control = policy_dir(output / run, plan) / "control"
    work = lambda: _evaluate(control, output / "eval" / run, plan, progress, workers=workers)  # noqa: E731
    log.run(f"eval {run}", result.is_file, work, say)


def _start_lane(output: Path, plan: DemoBudget, seed: int, say: Callable[[str], None]) -> Any:
    """The action-only lane in a spawned process (None when its training and evaluation are finished already)."""
    evaluated = (output / "eval" / "action-only" / "results.json").is_file()
    if evaluated and _finished(output / "action-only", plan.train_steps):
        return None
    import multiprocessing

    say(f"[action-only lane] training and evaluating the action-only policy alongside (log: {output / LANE_OUT})")
    process = multiprocessing.get_context("spawn").Process(
        target=_lane_main, args=(str(output), plan, seed), name="enfold-demo-action-only"
    )
    process.start()
    return process


def _lane_main(output: str, plan: DemoBudget, seed: int) -> None:
    """In the lane's process: one torch thread; messages to lane.log, no progress bars; ends with the demo's process."""
    import sys

    from .child import start_child

    start_child(threads=1)
    out = Path(output)
    with open(out / LANE_OUT, "a", buffering=1) as stream:
        sys.stdout = sys.stderr = stream
        log = _StageLog(out / LANE_LOG)
        _train_stage(log, out, "action-only", plan, seed, print, progress=False)
        _evaluate_stage(log, out, "action-only", plan, False, print, workers=0)  # in this process, its one thread


def _threads_back_after(lane: Any, threads: int, reproducible: bool = False) -> Callable[[int], None] | None:
    """A training hook (`train(before_step=...)`): once the lane's process has ended, `threads` torch threads. None
    (one thread throughout) without a lane or where the run must be `reproducible`: the lane ends at a step that
    depends on timing, and two threads sum in another order than one."""
    if lane is None or reproducible:
        return None
    widened = False

    def before_step(step: int) -> None:
        nonlocal widened
        if not widened and not lane.is_alive():  # set in this (the training) thread: OpenMP's count is per thread
            import torch

            torch.set_num_threads(threads)
            widened = True

    return before_step


def _join_lane(lane: Any, output: Path, log: _StageLog, say: Callable[[str], None]) -> None:
    """Wait for the lane, then copy its stage times into the demo's log (marked as run alongside)."""
    if lane.is_alive():
        say("[action-only lane] waiting for it to finish ...")
    clock = Interval()
    lane.join()
    if lane.exitcode != 0:
        raise RuntimeError(
            f"the action-only lane failed (exit code {lane.exitcode}); its messages are in {output / LANE_OUT}. "
            "Run the demo again to resume from the finished stages"
        )
    for name, entry in json.loads((output / LANE_LOG).read_text()).items():
        log.record(name, {**entry, "alongside": "vae, cache, enfold"})
    log.record("wait for the lane", {"seconds": clock.seconds(), "reused": False, "cpu_steal": clock.steal()})
    say("[action-only lane] done")


def _train_vae(data: Path, vae: Path, plan: DemoBudget, seed: int, progress: bool) -> None:
    from .train.vae_stage import train_vae

    train_vae(
        data,
        vae,
        preset="tiny",
        image_steps=plan.vae_image_steps,
        steps=plan.vae_clip_steps,
        image_batch_size=plan.vae_batch_size,
        eval_clips=plan.vae_eval_clips,
        stats_clips=plan.vae_stats_clips,
        seed=seed,
        progress=progress,
    )


def _cache(data: Path, vae: Path, cache: Path) -> None:
    from .data.lerobot import LeRobotDataset
    from .models.config import get_preset
    from .train.caches import build_caches

    config = get_preset("tiny")
    build_caches(LeRobotDataset(data), config.replace(vae=dataclasses.replace(config.vae, pretrained=str(vae))), cache)


def _cache_dir(dataset: Path) -> str:
    """data/ -> cache/, pool/ -> pool-cache/ (relative to the demo's output)."""
    return "cache" if dataset.name == "data" else f"{dataset.name}-cache"


def _finished(run_dir: Path, steps: int, control: bool = True) -> bool:
    """A run is finished when its last checkpoint is at the budget's step and (`control`: all but the generator
    warm-up, which exports none) its control export exists."""
    from .train.checkpoint import list_checkpoints

    checkpoints = list_checkpoints(run_dir)
    exported = (run_dir / "control" / "norm_stats.json").is_file() or not control
    return exported and bool(checkpoints) and checkpoints[-1].name == f"step-{steps:06d}"


def _train_config(
    output: Path,
    run_dir: Path,
    dataset: str,
    steps: int,
    plan: DemoBudget,
    seed: int,
    batch_size: int | None = None,  # None: the budget's
    **extra: Any,
):
    from .train.checkpoint import list_checkpoints
    from .train.trainer import TrainConfig

    joint = extra.get("stage", "joint") == "joint" and extra.get("variant") != "video-only"  # video-only has no head
    if plan.head_tail and joint:
        extra["overrides"] = (f"training.head_tail={plan.head_tail}", *extra.get("overrides", ()))
    return TrainConfig(
        dataset=str(output / dataset),
        output=str(run_dir),
        preset="tiny",
        steps=steps,
        batch_size=batch_size or plan.batch_size,
        learning_rate=plan.learning_rate,
        warmup_steps=plan.warmup_steps,
        seed=seed,
        save_every=max(1, steps // 4),
        keep_last=1,
        log_every=max(1, min(25, steps // 10)),
        vae=str(output / "vae"),
        text_cache=str(output / "cache" / "text"),
        frame_cache=str(output / "frames"),  # decoded once, shared by both policies (decoding is ~8% of a step)
        resume=bool(list_checkpoints(run_dir)),  # an interrupted run continues where it stopped
        **extra,
    )


def _warmup(output: Path, plan: DemoBudget, seed: int, before_step: Callable[[int], None] | None = None) -> None:
    """The teacher's pretraining on the pool's video (the demonstrations' own video trains it in joint training)."""
    from .train.trainer import train

    dataset = "pool" if plan.pool_demos_per_task else "data"
    latents = output / _cache_dir(output / dataset) / "latents"
    steps = plan.warmup_steps_generator
    train(
        _train_config(
            output, output / "warmup", dataset, steps, plan, seed, stage="generator-warmup", latent_cache=str(latents)
        ),
        before_step=before_step,
    )


def _train(
    run_dir: Path,
    variant: str,
    plan: DemoBudget,
    seed: int,
    progress: bool = True,
    before_step: Callable[[int], None] | None = None,  # a hook before each step (the demo's thread count)
) -> None:
    from .io import lock_directory
    from .train.checkpoint import list_checkpoints
    from .train.trainer import train

    output = run_dir.parent
    generator = variant != "action-only"
    init_from = None
    if generator and plan.warmup_steps_generator:
        init_from = str(list_checkpoints(output / "warmup")[-1])
    with lock_directory(run_dir):  # one writer per run directory, as `enfold train` holds it
        train(
            _train_config(
                output,
                run_dir,
                "data",
                plan.train_steps,
                plan,
                seed,
                variant=_variant(variant),
                ema_decay=plan.ema_decay,
                latent_cache=str(output / "cache" / "latents") if generator else None,
                init_from=init_from,
                progress=progress,
            ),
            before_step=before_step,
        )


def train_head(
    output: Path,
    head_dir: Path,
    variant: str,
    plan: DemoBudget,
    seed: int,
    progress: bool = True,
    before_step: Callable[[int], None] | None = None,
    overrides: tuple[str, ...] = (),
) -> None:
    """A fresh action head alone over the frozen encoder of the run's export (head_dir's parent): the head fits a z
    that has settled (in joint training G2R moves z under the head; README, "The recipe")."""
    from .io import lock_directory
    from .train.trainer import train

    with lock_directory(head_dir):
        train(
            _train_config(
                output,
                head_dir,
                "data",
                plan.head_steps,
                plan,
                seed,
                stage="action-head",
                init_from=str(head_dir.parent / "control"),
                variant=variant,
                ema_decay=plan.ema_decay,
                progress=progress,
                overrides=overrides,
            ),
            before_step=before_step,
        )


def _evaluate(
    control: Path, results: Path, plan: DemoBudget, progress: bool, videos: int = 1, workers: int | None = None
) -> None:
    from .eval.closed_loop import evaluate

    evaluate(  # the default evaluation seeds: the same initial states for every policy
        control,
        env="metaworld-mt10",
        tasks=plan.tasks,
        episodes_per_task=plan.episodes_per_task,
        replan=plan.replan_steps,
        max_episode_steps=plan.max_episode_steps,
        workers=plan.workers if workers is None else workers,
        output=results,
        videos=videos,
        progress=progress,
    )


def _imagine(output: Path, plan: DemoBudget, seed: int) -> None:
    from .analysis.imagination import imagine_windows, pick_windows
    from .data.lerobot import LeRobotDataset
    from .models.enfold import Enfold
    from .train.checkpoint import list_checkpoints

    checkpoint = list_checkpoints(output / "enfold")[-1]
    model = Enfold.from_pretrained(checkpoint)
    dataset = LeRobotDataset(output / "data")
    rows = pick_windows(dataset, plan.imagine_windows, seed)
    summary = imagine_windows(model, dataset, rows, output / "imagination", seed=seed)
    record = {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(summary).items()}
    (output / "imagination" / "imagination.json").write_text(json.dumps(record, indent=2) + "\n")


def _chunking(settings: dict[str, Any]) -> str:
    """How the evaluation ran the action chunks, from its results.json settings."""
    noise = settings.get("noise_scale", 1.0)
    start = "from 0 (one chunk per observation)" if noise == 0 else f"from N(0, I) x {noise:g}"
    steps = settings.get("sampling_steps")  # None: an evaluation older than the record
    euler = f" in {steps} Euler steps" if steps else ""
    return f"{settings['replan']} of each {settings['horizon']}-action chunk executed, the flow sampled {start}{euler}"


def _demonstrations(budget: dict[str, Any]) -> str:
    """ "30 demonstrations per task" and, where some tasks have their own number, which."""
    text = f"{budget['demos_per_task']} demonstrations per task"
    own = budget.get("task_demos") or []
    return text + (f" ({', '.join(f'{task}: {n}' for task, n in own)})" if own else "")


def _action_draws(output: Path) -> str:
    """The action loss's flow draws per training window, from the Enfold export's config (an export older than the
    field reads its default, which is what it trained with)."""
    from .models.config import EnfoldConfig

    draws = EnfoldConfig.load(output / "enfold" / "control" / "config.json").loss.action_samples
    return f"{draws} flow draw{'s' if draws != 1 else ''} (t, noise) per window in the action loss"


def write_report(output: str | Path) -> Path:
    """report.md from what the stages left under `output`."""
    from .train.metrics import plot_run

    output = Path(output)
    stages = json.loads((output / STAGE_LOG).read_text())
    settings = json.loads((output / "demo.json").read_text())
    results = {run: json.loads((output / "eval" / run / "results.json").read_text()) for run in RUNS}
    imagination = json.loads((output / "imagination" / "imagination.json").read_text())
    plots = {}
    for run in (*RUNS, *(f"{r}/head" for r in RUNS)):
        if (output / run / "metrics.jsonl").is_file():  # the head stages where the budget has them
            name = run.replace("/", "-")
            plots[name] = Path(plot_run(output / run, output / "plots" / f"{name}-losses.png")).relative_to(output)

    lines = ["# enfold demo report", ""]
    budget = settings["budget"]
    ema = f"EMA {budget['ema_decay']}" if budget.get("ema_decay") else "no EMA"
    teacher = "the teacher (generator) starts fresh"
    if budget.get("warmup_steps_generator"):
        pool = budget.get("pool_demos_per_task", 0)
        source = f"a pool of {pool} more videos per task" if pool else "the demonstrations' video"
        teacher = f"the teacher (generator) is warmed up for {budget['warmup_steps_generator']} steps on {source}"
    if budget.get("head_tail"):
        tail = round(budget["head_tail"] * budget["train_steps"])
        steps = f"{tail} training step{'s' if tail != 1 else ''}"
        teacher += f"; the last {steps} of each policy train its action head alone over the then-still encoder"
    if budget.get("head_steps"):
        teacher += (
            f"; then a fresh action head trains {budget['head_steps']} steps over each policy's frozen encoder, and "
            "those heads are the policies evaluated"
        )
    lines += [
        f"Budget `{budget['name']}`, seed {settings['seed']}: {_demonstrations(budget)}, "
        f"{budget['train_steps']} training steps of batch {budget['batch_size']} (lr {budget['learning_rate']:g}, "
        f"{ema}, {_action_draws(output)}) for each policy, {teacher}; {budget['episodes_per_task']} evaluation "
        f"episodes per task, the same seeds for both policies, {_chunking(results[RUNS[0]]['settings'])}.",
        "",
    ]
    lines += ["## Stages", "", "| stage | wall time (s) | CPU taken by the host | this invocation |"]
    lines += ["|---|---:|---:|---|"]
    for name, entry in stages.items():
        if name == "report":
            continue
        how = "reused" if entry.get("reused") else "ran"
        if entry.get("alongside"):
            how += f", alongside {entry['alongside']} (not in the total)"
        lines.append(f"| {name} | {stage_seconds(entry)} | {steal_cell(entry)} | {how} |")
    total = sum(e.get("seconds", 0.0) for n, e in stages.items() if n != "report" and not e.get("alongside"))
    lines += [f"| **total** | **{total:.0f}** | | |", "", steal_summary(stages), ""]

    lines += ["## Closed-loop success (MetaWorld MT10)", ""]
    lines += [_success_table(results), ""]
    lines += ["Control latency per action chunk (encoder + action head, one CPU thread per worker), median ms:", ""]
    lines += ["| run | model | whole call |", "|---|---:|---:|"]
    for run in RUNS:
        latency = results[run]["latency_ms"]
        lines.append(f"| {run} | {latency['model']['median']:.1f} | {latency['wall']['median']:.1f} |")
    lines += [""]
    vae_report = output / "vae" / "vae_stage.json"
    if vae_report.is_file():
        vae = json.loads(vae_report.read_text())
        lines += [
            f"VAE stage: PSNR {vae['psnr_before']:.1f} -> {vae['psnr_after']:.1f} dB on {vae['eval_clips']} clips "
            f"of {vae['eval_split']} ({vae['image_steps']} image steps, {vae['steps']} clip steps)"
            + (
                f"; the training clips' mean frame scores {vae['psnr_mean_frame']:.1f} dB."
                if "psnr_mean_frame" in vae
                else "."
            ),
            "",
        ]
    lines += ["## Training losses", ""]
    for run, plot in plots.items():
        lines += [f"**{run}**", "", f"![{run} losses]({plot})", ""]
    lines += ["## Imagined futures (rows: real clip, VAE reconstruction, imagined from the current frame)", ""]
    strip = os.path.relpath(Path(imagination["strip"]).resolve(), output.resolve())
    lines += [f"![imagined vs real]({strip})", ""]
    psnr = ", ".join(
        f"{text}: {a:.1f} dB (VAE {b:.1f})"
        for text, a, b in zip(
            imagination["instructions"], imagination["psnr_imagined"], imagination["psnr_vae"], strict=True
        )
    )
    lines += [f"PSNR of imagined future frames vs real: {psnr}.", ""]
    report = output / "report.md"
    report.write_text("\n".join(lines))
    return report


def _success_table(results: dict[str, dict]) -> str:
    """Per task: success (95% Wilson interval) of each run, then the overall row."""

    def cell(entry: dict) -> str:
        if entry["success_rate"] is None:
            return "n/a"
        rate, low, high = (100 * entry[k] for k in ("success_rate", "ci_low", "ci_high"))
        return f"{rate:.0f}% [{low:.0f}, {high:.0f}] ({entry['successes']}/{entry['episodes']})"

    tasks = list(next(iter(results.values()))["per_task"])
    rows = ["| task | " + " | ".join(RUNS) + " |", "|---|" + "---|" * len(RUNS)]
    for task in tasks:
        rows.append(f"| {task} | " + " | ".join(cell(results[r]["per_task"][task]) for r in RUNS) + " |")
    rows.append("| **overall** | " + " | ".join(f"**{cell(results[r]['overall'])}**" for r in RUNS) + " |")
    return "\n".join(rows)
