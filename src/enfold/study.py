"""`enfold study`: the paper's supervision ablation on the embedded MetaWorld MT10 benchmark, with training seeds and
paired intervals; and the scarce-label study (few labelled demonstrations, many action-free videos).

`ablation`: multi-level (Enfold), single-level, future-pixels and action-only trained on the same data with N
training seeds each and evaluated closed loop on the same episodes; video-only against Enfold's R2G on imagined-frame
PSNR over a fixed set of held-out clips. `scarce-labels`: Enfold trained with the action-free videos mixed in
(`--video-dataset`), Enfold on the labelled demonstrations alone, the same with its encoder frozen at random (the
control that says whether G2R's training of U is what helps), and action-only on them, the same way and with DrQ's
random shift (`action-only+shift`: the stronger baseline at one label).

Shared stages (data, held-out clips, video pool, VAE, caches) run once; every training run, evaluation and PSNR
measurement is its own stage under the output, so a re-run reuses what finished and resumes an interrupted training
run. report.md holds the table next to the paper's numbers, paired differences against action-only with 95%
bootstrap intervals (over training seeds and episodes), the orderings as measured, per-task success and plots.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .bench.machine import Interval
from .demo import (
    DemoBudget,
    _cache,
    _cache_dir,
    _evaluate,
    _finished,
    _StageLog,
    _train_config,
    _train_vae,
    policy_dir,
    resolve_budget,
    stage_seconds,
    steal_cell,
    steal_summary,
    stolen,
    train_head,
    with_head_stage,
    with_train_steps,
)
from .eval.compare import paired_bootstrap, success_rows
from .eval.report import EvalResult

KINDS = ("ablation", "recipe", "scarce-labels")
POLICY_VARIANTS = ("multi-level", "single-level", "future-pixels", "action-only")  # closed-loop success
# LIBERO average success (the paper's supervision ablation) and R2G imagined-frame PSNR (dB)
PAPER_SUCCESS = {"multi-level": 97.8, "single-level": 96.3, "future-pixels": 96.0, "action-only": 94.9}
PAPER_PSNR = {"multi-level": 27.27, "video-only": 25.92}
SIDE_BY_SIDE = "training side by side"  # the stage log's entry for the --parallel pool's own wall time
ORDERINGS = (
    ("multi-level", "single-level"),
    ("single-level", "future-pixels"),
    ("future-pixels", "action-only"),
    ("multi-level", "action-only"),
)
HELDOUT_SEED_OFFSET = 8_000  # held-out PSNR clips: past the demonstrations' and the demo pool's seeds of each task
VIDEO_SEED_OFFSET = 5_000  # the scarce-label study's action-free videos (as the demo's pool)


@dataclass(frozen=True)
class StudyRun:
    """One run of a study: the variant trained, whether the action-free videos are mixed in, and config overrides."""

    variant: str
    with_video: bool = False
    overrides: tuple[str, ...] = ()


# Enfold with G2R's weight 0: U stays at its random initialisation while the action head on sg(z) and R2G train as
# in Enfold, so a gain of Enfold over it is what G2R taught the encoder (not the detachment alone).
FROZEN_ENCODER = StudyRun("multi-level", overrides=("loss.lambda_g2r=0",))
# Action-only with DrQ's random shift (pad 4): with one label per task the shift keeps its action-trained encoder from
# memorising the one trajectory (+12 points over five seeds on the embedded benchmark): the baseline to beat there.
SHIFTED_ACTION_ONLY = StudyRun("action-only", overrides=("training.random_shift=4",))


@dataclass(frozen=True)
class StudyPlan:
    """What a study runs: the demo's budget for data, VAE, training and evaluation, and the study's own sizes."""

    kind: str
    budget: DemoBudget
    seeds: int = 3
    psnr_clips_per_task: int = 2  # held-out windows per task for the PSNR of imagined futures
    labelled_per_task: int | None = None  # scarce-labels: labelled demonstrations per task (else the budget's)
    video_per_task: int = 30  # scarce-labels: action-free videos per task
    video_ratio: float = 0.5  # scarce-labels: the share of each batch from the videos

    def runs(self) -> dict[str, StudyRun]:
        """Run name -> what it trains."""
        if self.kind == "ablation":
            return {v: StudyRun(v) for v in (*POLICY_VARIANTS, "video-only")}
        if self.kind == "recipe":  # the demo's two policies, over training seeds
            return {"enfold": StudyRun("multi-level"), "action-only": StudyRun("action-only")}
        return {
            "enfold+video": StudyRun("multi-level", with_video=True),
            "enfold": StudyRun("multi-level"),
            "frozen-encoder": FROZEN_ENCODER,
            "action-only+shift": SHIFTED_ACTION_ONLY,
            "action-only": StudyRun("action-only"),
        }

    def evaluated(self) -> tuple[str, ...]:
        return tuple(name for name, run in self.runs().items() if run.variant != "video-only")


def study_plan(
    kind: str = "ablation",
    budget: str | float | DemoBudget = "default",
    seeds: int | None = None,
    labelled_per_task: int | None = None,
    video_per_task: int | None = None,
    video_ratio: float | None = None,
    head_steps: int | None = None,
    train_steps: int | None = None,
) -> StudyPlan:
    """The plan of `enfold study --study KIND --budget B [--seeds N]` (smoke: 2 seeds, minutes, for tests).

    The scarce-label study's sizes (labelled demonstrations and action-free videos per task, the videos' share of a
    batch) default to 1, 30 and 0.5 (smoke: 1, 2); the other studies refuse the videos' two. One label per task,
    because at 3 the labels were not scarce at this budget (action-only 50% with 3, 52% with 10; README, "Studies").
    `labelled_per_task` also sets the demonstrations of the ablation and the recipe study (default: the budget's),
    so the supervision ablation can run where the representation decides success (one label per task).
    """
    if kind not in KINDS:
        raise ValueError(f"study must be one of {KINDS}, got {kind!r}")
    sizes = {"labelled_per_task": labelled_per_task, "video_per_task": video_per_task, "video_ratio": video_ratio}
    given = {k: v for k, v in sizes.items() if v is not None}
    videos = [k for k in given if k != "labelled_per_task"]
    if videos and kind != "scarce-labels":
        raise ValueError(f"{', '.join(videos)} belong to the scarce-labels study, not {kind!r}")
    for key in ("labelled_per_task", "video_per_task"):
        if key in given and given[key] < 1:
            raise ValueError(f"{key} must be at least 1, got {given[key]}")
    if "video_ratio" in given and not 0 < given["video_ratio"] < 1:
        raise ValueError(f"video_ratio must be in (0, 1), got {given['video_ratio']}")
    plan = resolve_budget(budget)
    smoke = plan.name == "smoke"
    plan = with_head_stage(with_train_steps(plan, train_steps), head_steps)
    if smoke:  # a study trains and evaluates many runs: one task keeps the smoke study to a minute or two
        plan = dataclasses.replace(plan, tasks=plan.tasks[:1])
    if seeds is None:
        seeds = 2 if smoke else 3
    if seeds < 1:
        raise ValueError(f"seeds must be at least 1, got {seeds}")
    if kind in ("ablation", "recipe"):
        return StudyPlan(kind, plan, seeds, psnr_clips_per_task=1 if smoke else 2, labelled_per_task=labelled_per_task)
    scarce_sizes = {"labelled_per_task": 1, "video_per_task": 2 if smoke else 30, **given}
    return StudyPlan(kind, plan, seeds, **scarce_sizes)


def run_study(
    output: str | Path,
    plan: StudyPlan,
    progress: bool = True,
    say: Callable[[str], None] = print,
    parallel: int = 1,
) -> Path:
    """Run (or finish) every stage of the study under `output`; returns the path of report.md.

    `parallel` > 1 trains that many runs side by side, each in a spawned process with one torch thread (on 2 cores,
    two such runs finish sooner than two 2-thread runs one after the other); the other stages run here as before.
    """
    from .io import lock_directory

    if parallel < 1:
        raise ValueError(f"parallel must be at least 1, got {parallel}")
    output = Path(output)
    with lock_directory(output):  # one study per output (a second is refused at once, naming the first)
        return _run_study(output, plan, progress, say, parallel)


def _run_study(output: Path, plan: StudyPlan, progress: bool, say: Callable[[str], None], parallel: int) -> Path:
    from .envs.collect import collect_metaworld

    settings = output / "study.json"
    wanted = json.loads(json.dumps(dataclasses.asdict(plan)))
    earlier = json.loads(settings.read_text()) if settings.is_file() else wanted
    if {**earlier, "seeds": plan.seeds} != wanted:  # the seeds may change: seed N's runs are the same either way
        raise ValueError(f"{output} holds a study with other settings ({settings}); use another --output or remove it")
    settings.write_text(json.dumps(wanted, indent=2) + "\n")
    log = _StageLog(output / "stages.json")
    budget = plan.budget
    grown = f" (was {earlier['seeds']}: its runs are reused)" if earlier["seeds"] != plan.seeds else ""
    say(f"enfold study {plan.kind}: budget {budget.name!r}, {plan.seeds} training seeds{grown} -> {output}")

    def collect(
        directory: Path, demos: int, offset: int, actions: bool = True, task_demos: Mapping[str, int] | None = None
    ) -> Callable[[], Any]:
        return lambda: collect_metaworld(
            directory,
            demos_per_task=demos,
            tasks=budget.tasks,
            task_demos=task_demos,
            seed=offset,
            workers=budget.workers,
            actions=actions,
            action_noise=budget.action_noise if actions else 0.0,
        )

    data, vae = output / "data", output / "vae"
    labelled = plan.labelled_per_task or budget.demos_per_task
    own = None if plan.labelled_per_task else dict(budget.task_demos)  # --labelled-per-task: one number for all
    log.run("collect", data.is_dir, collect(data, labelled, 0, task_demos=own), say)
    if plan.kind == "ablation":
        log.run("heldout", (output / "heldout").is_dir, collect(output / "heldout", 1, HELDOUT_SEED_OFFSET), say)
    elif plan.kind == "scarce-labels":
        pool = output / "pool"
        log.run("pool", pool.is_dir, collect(pool, plan.video_per_task, VIDEO_SEED_OFFSET, actions=False), say)
    # the frozen tokenizer learns from every frame there is (the videos' too: they need no labels)
    vae_data = output / "pool" if plan.kind == "scarce-labels" else data
    log.run("vae", vae.is_dir, lambda: _train_vae(vae_data, vae, budget, 0, progress), say)
    for dataset in ("data", "pool") if plan.kind == "scarce-labels" else ("data",):
        cache = output / _cache_dir(output / dataset)
        log.run(
            f"cache {dataset}",
            (cache / "latents" / "manifest.json").is_file,
            lambda d=output / dataset, c=cache: _cache(d, vae, c),
            say,
        )
    runs = [
        (f"train {name} seed {seed}", output / "runs" / f"{name}-seed{seed}", run, seed)
        for seed in range(plan.seeds)
        for name, run in plan.runs().items()
    ]
    trained = _train_side_by_side(log, output, plan, runs, parallel, say) if parallel > 1 else set()
    for stage, run_dir, run, seed in runs:
        if stage in trained:
            continue
        log.run(
            stage,
            lambda r=run_dir, w=run: _trained(r, w, budget),
            lambda r=run_dir, w=run, s=seed: _train(output, r, w, plan, s),
            say,
        )
    for seed in range(plan.seeds):
        for name in plan.evaluated():
            run_dir = output / "runs" / f"{name}-seed{seed}"
            result = output / "eval" / f"{name}-seed{seed}" / "results.json"
            log.run(
                f"eval {name} seed {seed}",
                lambda r=result: r.is_file() and EvalResult.load(r).complete,  # a rerun finishes failed episodes
                lambda r=run_dir: _evaluate(
                    policy_dir(r, budget) / "control", output / "eval" / r.name, budget, progress, videos=0
                ),
                say,
            )
    if plan.kind == "ablation":
        for seed in range(plan.seeds):
            for name in PAPER_PSNR:
                out = output / "psnr" / f"{name}-seed{seed}"
                log.run(
                    f"psnr {name} seed {seed}",
                    (out / "imagination.json").is_file,
                    lambda r=output / "runs" / f"{name}-seed{seed}", o=out: _psnr(output, r, o, plan),
                    say,
                )
    report = output / "report.md"
    log.run("report", lambda: False, lambda: write_study_report(output), say)
    say(f"report: {report}")
    return report


def _train_side_by_side(
    log: _StageLog,
    output: Path,
    plan: StudyPlan,
    runs: list[tuple[str, Path, StudyRun, int]],
    parallel: int,
    say: Callable[[str], None],
) -> set[str]:
    """The unfinished training runs, `parallel` at a time, each in a fresh spawned process with one torch thread;
    a run's stage time is logged when it ends (an interrupted study resumes each run from its last checkpoint).
    Returns the stage names it trained."""
    import multiprocessing

    todo = longest_first([run for run in runs if not _trained(run[1], run[2], plan.budget)])
    if not todo:
        return set()
    lanes = min(parallel, len(todo))  # what runs together: the log says so, not the flag
    say(f"[training] {len(todo)} runs, {lanes} side by side (one torch thread each; no progress bars)")
    jobs = [(str(output), str(run_dir), run, plan, seed) for _, run_dir, run, seed in todo]
    names = {str(run_dir): stage for stage, run_dir, *_ in todo}
    context = multiprocessing.get_context("spawn")
    clock = Interval()
    with context.Pool(lanes, maxtasksperchild=1) as pool:
        for run_dir, seconds, steal in pool.imap_unordered(_train_one_thread, jobs):
            entry = {"seconds": seconds, "reused": False, "alongside": f"{lanes} runs side by side", "cpu_steal": steal}
            log.record(names[run_dir], {**entry, "finished_at": time.strftime("%Y-%m-%d %H:%M:%S")})
            say(f"[{names[run_dir]}] done in {seconds:.0f} s (side by side{stolen(entry)})")
    log.record(SIDE_BY_SIDE, _add_wall(log.entries.get(SIDE_BY_SIDE), clock.seconds(), clock.steal()))
    return set(names.values())


def _add_wall(earlier: dict[str, Any] | None, seconds: float, steal: float | None) -> dict[str, Any]:
    """The side-by-side training's wall time, added up over the invocations that trained (a resumed or extended
    study trains in several), with the host's share of the CPU weighted by each one's time."""
    if earlier:
        before, total = earlier.get("cpu_steal"), earlier["seconds"] + seconds
        known = before is not None and steal is not None and total > 0
        steal = (before * earlier["seconds"] + steal * seconds) / total if known else None
        seconds = total
    return {"seconds": seconds, "reused": False, "cpu_steal": steal, "finished_at": time.strftime("%Y-%m-%d %H:%M:%S")}


def relative_cost(run: StudyRun) -> float:
    """A run's training time relative to Enfold's, as measured on 2 cores (1-label study, one thread each):
    mixed-in videos double the batch (about 1.7x), action-only runs no generator (about 0.5x)."""
    cost = 0.5 if run.variant == "action-only" else 1.0
    return 2 * cost if run.with_video else cost


def longest_first(runs: list[tuple[str, Path, StudyRun, int]]) -> list[tuple[str, Path, StudyRun, int]]:
    """The training stages in the order the side-by-side pool takes them: the longest first (in plan order among
    equals), so the last run to finish is a short one and no lane idles beside a long run at the end."""
    return sorted(runs, key=lambda entry: -relative_cost(entry[2]))


def _train_one_thread(job: tuple[str, str, StudyRun, StudyPlan, int]) -> tuple[str, float, float | None]:
    """In a spawned process: one training run with one torch thread (ending with the study's process). Returns
    the run's directory, its wall time and the host's share of the CPU meanwhile."""
    from .child import start_child

    start_child(threads=1)
    output, run_dir, run, plan, seed = job
    clock = Interval()
    _train(Path(output), Path(run_dir), run, plan, seed, progress=False)
    return run_dir, clock.seconds(), clock.steal()


def _train(output: Path, run_dir: Path, run: StudyRun, plan: StudyPlan, seed: int, progress: bool = True) -> None:
    from .io import lock_directory
    from .train.trainer import train

    budget = plan.budget
    latents = run.variant not in ("action-only", "future-pixels")  # those two read pixels (the frame cache)
    video = {}
    if run.with_video:
        video = {"video_datasets": (str(output / "pool"),), "video_ratio": plan.video_ratio}
        video["video_latent_caches"] = (str(output / _cache_dir(output / "pool") / "latents"),)
    config = _train_config(
        output,
        run_dir,
        "data",
        budget.train_steps,
        budget,
        seed,
        batch_size=mixed_batch_size(budget.batch_size, plan.video_ratio) if run.with_video else None,
        variant=run.variant,
        ema_decay=budget.ema_decay,
        latent_cache=str(output / "cache" / "latents") if latents else None,
        progress=progress,
        overrides=run.overrides,
        **video,
    )
    with lock_directory(run_dir):  # one writer per run directory, as `enfold train` holds it
        if not _finished(run_dir, budget.train_steps):
            train(config)
    if _has_head_stage(run, budget):  # the demo's action-head stage, over this run's frozen encoder
        train_head(output, policy_dir(run_dir, budget), run.variant, budget, seed, progress, overrides=run.overrides)


def _has_head_stage(run: StudyRun, budget: DemoBudget) -> bool:
    return bool(budget.head_steps) and run.variant != "video-only"  # video-only has no policy to evaluate


def _trained(run_dir: Path, run: StudyRun, budget: DemoBudget) -> bool:
    """The run's joint training is finished, and its action-head stage where the budget has one."""
    head = not _has_head_stage(run, budget) or _finished(policy_dir(run_dir, budget), budget.head_steps)
    return head and _finished(run_dir, budget.train_steps)


def mixed_batch_size(labelled: int, video_ratio: float) -> int:
    """The batch that holds `labelled` labelled windows when `video_ratio` of it is video: the videos are added to
    what the runs without them see, not swapped for it (with half of 16 swapped, the action head saw 8 a step)."""
    return round(labelled / (1.0 - video_ratio))


def psnr_rows(output: Path, plan: StudyPlan) -> list[int]:
    """The fixed held-out windows of the PSNR comparison: the same for every variant and seed."""
    from .analysis.imagination import pick_windows
    from .data.lerobot import LeRobotDataset

    heldout = LeRobotDataset(output / "heldout")
    tasks = len(heldout.tasks)
    return sorted({row for k in range(plan.psnr_clips_per_task) for row in pick_windows(heldout, tasks, seed=k)})


def _psnr(output: Path, run_dir: Path, out: Path, plan: StudyPlan) -> None:
    from .analysis.imagination import imagine_windows
    from .data.lerobot import LeRobotDataset
    from .models.enfold import Enfold
    from .train.checkpoint import list_checkpoints

    model = Enfold.from_pretrained(list_checkpoints(run_dir)[-1])
    summary = imagine_windows(model, LeRobotDataset(output / "heldout"), psnr_rows(output, plan), out, seed=0)
    record = {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(summary).items()}
    (out / "imagination.json").write_text(json.dumps(record, indent=2) + "\n")


# --- statistics ------------------------------------------------------------------------------------------------------


def success_matrix(output: Path, name: str, seeds: int) -> tuple[np.ndarray, list[tuple[str, int]]]:
    """(seeds, episodes) 0/1 success of one run over its training seeds, episodes in (task, episode seed) order."""
    paths = [output / "eval" / f"{name}-seed{seed}" / "results.json" for seed in range(seeds)]
    return success_rows([EvalResult.load(p) for p in paths], [f"{name} seed {seed}" for seed in range(seeds)])


def verdict(low: float, high: float) -> str:
    if low > 0:
        return "holds"
    if high < 0:
        return "reversed"
    return "not resolved (the interval spans 0)"


# --- report ----------------------------------------------------------------------------------------------------------


def write_study_report(output: str | Path) -> Path:
    """report.md (and plots/) from what the stages left under `output`."""
    output = Path(output)
    settings = json.loads((output / "study.json").read_text())
    plan = StudyPlan(**{**settings, "budget": DemoBudget(**_tuples(settings["budget"]))})
    stages = json.loads((output / "stages.json").read_text())
    names = plan.evaluated()
    success = {name: success_matrix(output, name, plan.seeds) for name in names}
    keys = success[names[0]][1]
    baseline = "action-only"
    budget = plan.budget
    labelled = plan.labelled_per_task or budget.demos_per_task
    lines = [f"# enfold study: {plan.kind}", ""]
    lines += [
        f"Budget `{budget.name}`: {labelled} labelled demonstration{'s' if labelled != 1 else ''} per task"
        + (
            f", {plan.video_per_task} action-free videos per task (ratio {plan.video_ratio}: the runs with them train"
            f" on batches of {mixed_batch_size(budget.batch_size, plan.video_ratio)}, the labelled windows of every"
            " run's batch plus the videos')"
            if plan.kind == "scarce-labels"
            else ""
        )
        + f", {budget.train_steps} training steps of {budget.batch_size} labelled windows per run, "
        + (
            f"the last {round(budget.head_tail * budget.train_steps)} of them the action head's alone, "
            if budget.head_tail
            else ""
        )
        + (
            f"then a fresh action head trained {budget.head_steps} steps over each run's frozen encoder (the heads "
            "are what is evaluated), "
            if budget.head_steps
            else ""
        )
        + f"{plan.seeds} training seeds, "
        f"{budget.episodes_per_task} evaluation episodes per task ({len(keys)} in all), the same episodes for every "
        "run. Intervals: 95%, bootstrap over training seeds and episodes (paired where a difference is shown).",
        "",
        "## Closed-loop success (MetaWorld MT10)",
        "",
    ]
    header = "| run | success | vs action-only (paired) |" + (" paper (LIBERO) |" if plan.kind == "ablation" else "")
    lines += [header, "|---|---|---|" + ("---|" if plan.kind == "ablation" else "")]
    summary: dict[str, tuple[float, float, float]] = {}
    for name in names:
        mean = paired_bootstrap(success[name][0])
        summary[name] = mean
        cell = f"{100 * mean[0]:.1f}% [{100 * mean[1]:.1f}, {100 * mean[2]:.1f}]"
        diff = "" if name == baseline else _signed(paired_bootstrap(success[name][0], success[baseline][0]))
        paper = f" {PAPER_SUCCESS[name]} |" if plan.kind == "ablation" else ""
        lines.append(f"| {name} | {cell} | {diff} |{paper}")
    lines.append("")
    if plan.kind == "ablation":
        lines += [
            "## The paper's orderings, as measured here",
            "",
            "| ordering | difference | verdict |",
            "|---|---|---|",
        ]
        for better, worse in ORDERINGS:
            d = paired_bootstrap(success[better][0], success[worse][0])
            lines.append(f"| {better} > {worse} | {_signed(d)} | {verdict(d[1], d[2])} |")
        lines += ["", *_psnr_section(output, plan), ""]
    elif plan.kind == "scarce-labels":
        shifted = "action-only+shift"
        ratio = {
            (n, b): _ratio(summary[n][0], summary[b][0])
            for n in ("enfold+video", "enfold")
            for b in (baseline, shifted)
        }
        lines += [
            f"Enfold with the videos / action-only: {ratio['enfold+video', baseline]} (aim: >= 2x); Enfold on"
            f" the labels alone / action-only: {ratio['enfold', baseline]}. Against action-only with random"
            f" shift: {ratio['enfold+video', shifted]} and {ratio['enfold', shifted]}.",
            "",
        ]
        pairs = [("enfold+video", "enfold"), ("enfold+video", "action-only"), ("enfold", "action-only")]
        pairs += [("enfold", "frozen-encoder"), ("frozen-encoder", "action-only")]
        pairs += [("enfold+video", shifted), ("enfold", shifted), (shifted, baseline)]
        for better, worse in pairs:
            d = paired_bootstrap(success[better][0], success[worse][0])
            lines.append(f"- {better} - {worse}: {_signed(d)}, {verdict(d[1], d[2])}")
        lines.append("")
    lines += ["## Per task (mean over training seeds)", "", "| task | " + " | ".join(names) + " |"]
    lines.append("|---|" + "---|" * len(names))
    tasks = sorted({task for task, _ in keys}, key=[task for task, _ in keys].index)
    for task in tasks:
        cols = [i for i, (t, _) in enumerate(keys) if t == task]
        cells = [f"{100 * success[n][0][:, cols].mean():.0f}%" for n in names]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    lines += ["", f"![success per run]({_plot(output, names, summary, success, tasks, keys)})", ""]
    lines += ["## Stages", "", "| stage | wall time (s) | CPU taken by the host |", "|---|---:|---:|"]
    # runs trained side by side overlap: the total counts the pool's wall time, once (an output from before the
    # pool was timed has only the runs' own times, which the total then adds up)
    overlap = SIDE_BY_SIDE in stages
    for name, entry in stages.items():
        if name != "report":
            aside = " (side by side, not in the total)" if overlap and entry.get("alongside") else ""
            lines.append(f"| {name} | {stage_seconds(entry)}{aside} | {steal_cell(entry)} |")
    counted = [e for n, e in stages.items() if n != "report" and not (overlap and e.get("alongside"))]
    total = sum(e.get("seconds", 0.0) for e in counted)
    lines += [f"| **total** | **{total:.0f}** | |", "", steal_summary(stages), ""]
    report = output / "report.md"
    report.write_text("\n".join(lines))
    return report


def _psnr_section(output: Path, plan: StudyPlan) -> list[str]:
    """Enfold's R2G (the generator conditioned on z) against the video-only generator, PSNR of imagined futures."""
    psnr = {}
    for name in PAPER_PSNR:
        runs = [
            json.loads((output / "psnr" / f"{name}-seed{s}" / "imagination.json").read_text())
            for s in range(plan.seeds)
        ]
        psnr[name] = np.asarray([r["psnr_imagined"] for r in runs])
    clips = psnr["multi-level"].shape[1]
    lines = [f"## Imagined futures: R2G with z vs video-only ({clips} held-out clips, PSNR dB)", ""]
    lines += ["| generator | PSNR | paper (LIBERO) |", "|---|---|---|"]
    for name in PAPER_PSNR:
        m, label = paired_bootstrap(psnr[name]), "R2G with z (multi-level)" if name == "multi-level" else name
        lines.append(f"| {label} | {m[0]:.2f} [{m[1]:.2f}, {m[2]:.2f}] | {PAPER_PSNR[name]} |")
    d = paired_bootstrap(psnr["multi-level"], psnr["video-only"])
    lines += ["", f"R2G with z - video-only: {d[0]:+.2f} dB [{d[1]:+.2f}, {d[2]:+.2f}], {verdict(d[1], d[2])}."]
    return lines


def _ratio(a: float, b: float) -> str:
    """a / b of two success rates, as the report writes it ("1.04x"; no number where b is 0)."""
    if b > 0:
        return f"{a / b:.2f}x"
    return "undefined (both 0%)" if a == 0 else "unbounded (the baseline 0%)"


def _signed(d: tuple[float, float, float]) -> str:
    return f"{100 * d[0]:+.1f} [{100 * d[1]:+.1f}, {100 * d[2]:+.1f}] points"


def _plot(output: Path, names, summary, success, tasks, keys) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (overall, per_task) = plt.subplots(1, 2, figsize=(13, 4), gridspec_kw={"width_ratios": [1, 3]})
    means = [100 * summary[n][0] for n in names]
    errors = [
        [100 * (summary[n][0] - summary[n][1]) for n in names],
        [100 * (summary[n][2] - summary[n][0]) for n in names],
    ]
    overall.bar(range(len(names)), means, yerr=errors, capsize=4, color=[f"C{i}" for i in range(len(names))])
    overall.set_xticks(range(len(names)), names, rotation=30, ha="right")
    overall.set_ylabel("MT10 success (%)")
    overall.set_title("overall, 95% interval")
    width = 0.8 / len(names)
    for i, name in enumerate(names):
        rates = [100 * success[name][0][:, [j for j, (t, _) in enumerate(keys) if t == task]].mean() for task in tasks]
        per_task.bar(np.arange(len(tasks)) + i * width, rates, width, label=name, color=f"C{i}")
    per_task.set_xticks(
        np.arange(len(tasks)) + 0.4 - width / 2, [t.removesuffix("-v3") for t in tasks], rotation=30, ha="right"
    )
    per_task.set_title("per task, mean over training seeds")
    per_task.legend(fontsize=8)
    fig.tight_layout()
    path = output / "plots" / "success.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path.relative_to(output))


def _tuples(budget: dict[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in budget.items()}


__all__ = ["KINDS", "StudyPlan", "StudyRun", "paired_bootstrap", "run_study", "study_plan", "write_study_report"]
