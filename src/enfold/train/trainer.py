"""`enfold train`: the whole model of the core issue on a LeRobot dataset, one process or many (Accelerate).

`train` is the loop (step, log, checkpoint, export). `train_step` is one step: draw a batch in a seeded, resumable
order; augment it; run `model(batch)` (one encoder pass, one generator pass, three losses, the paper's
stop-gradients); stop on a non-finite loss; backward; clip; AdamW; cosine schedule; EMA. Noise and timesteps of
each step come from a generator seeded by (seed, step, micro-batch, rank), so a resumed run draws exactly what an
uninterrupted one would.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..data.augment import random_shift, task_shift
from ..data.lerobot import DatasetError, LeRobotDataset
from ..data.stats import Normalizer
from ..data.windows import (
    EnfoldWindows,
    FrameCache,
    MixedOrder,
    check_dataset_fits,
    normalizer_from_datasets,
    windows_loader,
)
from ..io import write_text_atomic
from ..models.config import EnfoldConfig, resolve_config
from ..models.enfold import CONTROL, WEIGHTS_NAME, Enfold, EnfoldBatch, check_checkpoint_format
from .checkpoint import (
    CheckpointError,
    TrainingState,
    export_control,
    list_checkpoints,
    load_training_state,
    recorded_env_config,
    save_checkpoint,
)
from .metrics import LOSS_KEYS, MetricsLogger

STAGES = ("joint", "generator-warmup", "action-head")


class NonFiniteLossError(RuntimeError):
    """A loss became NaN or infinite; training stopped before the update, the last checkpoint is untouched."""


@dataclass(frozen=True)
class TrainConfig:
    dataset: str | tuple[str, ...]  # one LeRobot dataset, or several trained together (one config, combined stats)
    output: str
    preset: str | None = None  # a named preset (default "tiny"), or
    config: str | None = None  # a config file (`enfold config init`), not both
    stage: str = "joint"  # or "generator-warmup": the generator alone, video-only, before joint training; or
    # "action-head": a fresh action head alone over the frozen encoder of an earlier run (--init-from), after it
    steps: int | None = None  # default: the preset's
    batch_size: int | None = None  # global batch (all processes x accumulation); default: the preset's
    grad_accum: int = 1
    learning_rate: float | None = None
    weight_decay: float | None = None
    warmup_steps: int = 100
    max_grad_norm: float = 1.0
    seed: int = 0
    save_every: int = 500
    keep_last: int = 3
    log_every: int = 10
    num_workers: int = 0
    precision: str = "auto"  # "auto" (bf16 where the hardware has it), "bf16" or "fp32"
    gradient_checkpointing: bool = False
    ema_decay: float | None = None  # EMA of the encoder and action head, used by the control export
    variant: str | None = None  # an ablation of LossConfig.variant
    overrides: tuple[str, ...] = ()  # "dotted.key=value" changes to the preset (models.config.apply_overrides)
    vae: str | None = None  # a VAE directory (diffusers AutoencoderKLWan: the VAE stage's output, or Wan 2.1's)
    encoder_weights: str | None = None  # a DINOv3ViTModel directory (transformers) for the encoder
    generator_weights: str | None = None  # a CosmosTransformer3DModel directory (diffusers; or a pipeline's)
    text_encoder: str | None = None  # a transformers or sentence-transformers text model directory
    init_from: str | None = None  # an Enfold checkpoint: joint training starts its generator (and VAE) from it
    # (e.g. the warm-up's); the action-head stage its encoder (a joint run's checkpoint or control export)
    continue_head: bool = False  # the action-head stage starts from the run's own head instead of a fresh one
    latent_cache: str | tuple[str, ...] | None = None  # one per dataset, in the same order
    text_cache: str | None = None
    frame_cache: str | None = None
    video_datasets: tuple[str, ...] = ()  # action-free video (G2R and R2G only), mixed into every batch
    video_latent_caches: tuple[str, ...] = ()  # one per video dataset (`enfold cache`), when latent_cache is given
    video_ratio: float = 0.5  # the share of each batch drawn from video_datasets
    distributed: str = "ddp"  # or "fsdp" (paper presets: shards encoder, generator and head blocks)
    resume: bool = False
    stop_after: int | None = None  # end this invocation after that many steps (time-limited jobs); --resume goes on
    wandb_project: str | None = None
    progress: bool = True

    @property
    def generator_warmup(self) -> bool:
        """The generator warm-up: the generator alone, video-only; nothing reads a state or an action."""
        return self.stage == "generator-warmup"

    @property
    def head_only(self) -> bool:
        """The action-head stage: the task loss alone over an encoder loaded from `init_from` and frozen."""
        return self.stage == "action-head"


@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    first: dict[str, float]
    last: dict[str, float]
    wall_s: float
    checkpoint: Path | None
    control: Path | None
    passes: float = 0.0  # labelled windows seen / labelled windows held: a head that generalises needs many (README)
    windows: int = 0  # labelled windows of the dataset(s)
    tail_from: int | None = None  # the head tail's first step (training.head_tail; None: none), G2R and R2G 0 after


def model_config(cfg: TrainConfig) -> EnfoldConfig:
    config = resolve_config(
        cfg.preset,
        cfg.config,
        cfg.overrides,
        encoder_weights=cfg.encoder_weights,
        generator_weights=cfg.generator_weights,
        vae=cfg.vae,
        text_encoder=cfg.text_encoder,
    )
    loss = config.loss
    if cfg.variant:
        loss = dataclasses.replace(loss, variant=cfg.variant)
    if cfg.generator_warmup:
        loss = dataclasses.replace(loss, variant="video-only")
    return config.replace(loss=loss)


def _accelerator(cfg: TrainConfig, unused_parameters: bool = False):
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    precision = cfg.precision
    if precision == "auto":
        precision = "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "fp32"
    kwargs = {"mixed_precision": "bf16" if precision == "bf16" else "no"}
    if cfg.distributed not in ("ddp", "fsdp"):
        raise ValueError(f"distributed must be 'ddp' or 'fsdp', got {cfg.distributed!r}")
    # cpu=True lets torchrun/accelerate launch form a gloo process group on machines without CUDA. FSDP is not
    # accelerate's plugin (1.16 shards only across GPUs; on CPU it would silently train DDP) but FSDP2 applied by
    # the trainer (train/fsdp.py) on CPU and GPU alike; accelerate keeps the process group, autocast and backward.
    accelerator = Accelerator(
        # a head tail (training.head_tail) leaves the encoder, F and G without gradients in its steps
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=unused_parameters)],
        cpu=not torch.cuda.is_available(),
        **kwargs,
    )
    if cfg.distributed == "fsdp" and accelerator.num_processes < 2:
        # FSDP shards the weights across processes: in one there is nothing to shard (and no process group)
        raise ValueError(
            "--distributed fsdp shards across processes: launch several (torchrun --nproc_per_node N ...), "
            "or use --distributed ddp in one process"
        )
    return accelerator


class EpochOrder(torch.utils.data.Sampler[int]):
    """This rank's share of epoch `epoch`'s permutation (seeded by seed and epoch), from batch `skip_batches` on."""

    def __init__(self, size: int, seed: int, epoch: int, rank: int, world: int, batch: int, skip_batches: int = 0):
        self.size, self.seed, self.epoch, self.rank, self.world = size, seed, epoch, rank, world
        self.batch, self.skip = batch, skip_batches

    @staticmethod
    def batches_per_epoch(size: int, world: int, batch: int) -> int:
        return size // (world * batch)

    def __iter__(self):
        order = torch.randperm(self.size, generator=torch.Generator().manual_seed(self.seed * 7919 + self.epoch))
        usable = self.batches_per_epoch(self.size, self.world, self.batch) * self.world * self.batch
        mine = order[:usable][self.rank :: self.world]
        return iter(mine[self.skip * self.batch :].tolist())

    def __len__(self) -> int:
        return (self.batches_per_epoch(self.size, self.world, self.batch) - self.skip) * self.batch


def _step_generator(seed: int, step: int, micro: int, rank: int) -> torch.Generator:
    return torch.Generator().manual_seed(((seed * 1_000_003 + step) * 64 + micro) * 4096 + rank)


def _first_nonfinite(losses) -> tuple[str, float] | None:
    for name in (*LOSS_KEYS, "total"):  # name the loss that went bad, not only their sum
        value = float(getattr(losses, name).detach())
        if not math.isfinite(value):
            return name, value
    return None


@dataclass
class _Run:
    """What one training invocation holds between steps (built by `_prepare`)."""

    cfg: TrainConfig
    config: EnfoldConfig
    accelerator: Any
    run_dir: Path
    datasets: list[LeRobotDataset]
    normalizer: Normalizer | None  # None in the generator warm-up (no states or actions are read)
    windows: torch.utils.data.Dataset  # the labelled windows of every dataset, one after the other
    video_windows: list[EnfoldWindows]  # action-free video, `video_per_batch` windows of each batch
    video_per_batch: int
    model: Enfold  # the unwrapped model (EMA, checkpoints, export)
    ddp_model: Any  # what accelerate prepared (DDP wrapper, or the model itself; FSDP: the sharded model itself)
    parameters: list[torch.nn.Parameter]
    optimizer: Any
    scheduler: Any
    ema: dict[str, torch.Tensor] | None
    state: TrainingState
    total_steps: int
    global_batch: int
    per_rank: int
    last_checkpoint: Path | None
    tail_from: int  # joint training's head tail starts at this step (total_steps: no tail)

    @property
    def main(self) -> bool:
        return self.accelerator.is_main_process

    @property
    def fsdp(self) -> bool:
        return self.cfg.distributed == "fsdp"


def train(cfg: TrainConfig, before_step: Callable[[int], None] | None = None) -> TrainResult:
    """Train until the step budget (or `stop_after` more steps), checkpointing; export the control weights.

    `before_step(step)` runs in the training thread before each step (the demo raises the torch thread count there
    once the run beside it has ended)."""
    run = _prepare(cfg)
    state = run.state
    logger = MetricsLogger(run.run_dir, cfg.wandb_project, dataclasses.asdict(cfg), state.step) if run.main else None
    from tqdm.auto import tqdm

    bar = tqdm(total=run.total_steps, initial=state.step, desc=f"train {cfg.stage}", unit="step",
               disable=not (run.main and cfg.progress))  # fmt: skip
    stream, window, first, last = _batches(run), [], None, {}
    clock = {"started": time.perf_counter(), "logged": time.perf_counter(), "samples": state.samples_seen}
    stop_at = min(run.total_steps, state.step + cfg.stop_after) if cfg.stop_after else run.total_steps
    try:
        while state.step < stop_at:
            if before_step is not None:
                before_step(state.step)
            last = train_step(run, stream)
            window.append(last)
            first = first or last
            bar.update(1)
            if state.step % cfg.log_every == 0 or state.step == run.total_steps:
                _log(run, window, clock, bar, logger)
                window = []
            if state.step % cfg.save_every == 0 or state.step == stop_at:
                _save(run)
    finally:
        bar.close()
        if logger:
            logger.close()
    control = None if cfg.generator_warmup else _export(run)  # the warm-up's encoder and head never trained
    run.accelerator.wait_for_everyone()
    wall = time.perf_counter() - clock["started"]
    tail_from = run.tail_from if run.tail_from < run.total_steps else None
    result = TrainResult(
        run.run_dir, state.step, first or {}, last, wall, run.last_checkpoint, control, _passes(run), len(run.windows),
        tail_from,
    )  # fmt: skip
    if run.accelerator.num_processes > 1:
        # Free what holds the process group (sharded weights, optimizer, the batch stream's loaders), then destroy
        # it. Left to the interpreter's exit, gloo's threads can touch those objects mid-teardown and abort a rank
        # that has finished ("terminate called without an active exception", SIGABRT; seen once in CI).
        accelerator = run.accelerator
        stream.close()
        del run, stream
        accelerator.free_memory()  # accelerate's own references to the prepared model and optimizer; collects
        accelerator.wait_for_everyone()  # every rank has freed its shards before any rank shuts the group down
        accelerator.end_training()
    return result


def _export(run: _Run) -> Path | None:
    """The control export (the main process writes it; FSDP: every process takes part in gathering the weights)."""
    full = _gathered(run, optimizer=False)
    if not run.main:
        return None
    ema, weights = (full["ema"], full["model"]) if full else (run.ema, None)
    records = [recorded_env_config(d) for d in run.datasets]
    env_config = records[0] if all(r == records[0] for r in records) else None  # simulators differ: none
    unwrapped = run.accelerator.unwrap_model(run.ddp_model)
    return export_control(run.run_dir, unwrapped, run.normalizer, ema, env_config, state_dict=weights)


def _passes(run: _Run) -> float:
    """Passes over the labelled windows so far: whole epochs plus the share of the current one."""
    per_epoch = EpochOrder.batches_per_epoch(
        len(run.windows), run.accelerator.num_processes, run.per_rank - run.video_per_batch
    )
    return run.state.epoch + run.state.batches_in_epoch / per_epoch


def train_step(run: _Run, stream: Iterator[EnfoldBatch]) -> dict[str, float]:
    """One optimizer step: per micro-batch augment, forward (one encoder and one generator pass, the three losses;
    in a head tail the encoder's pass and the action loss alone), stop on a non-finite loss, backward; then clip,
    AdamW, schedule, EMA. Returns the step's mean losses."""
    cfg, state, accelerator = run.cfg, run.state, run.accelerator
    stage = _step_stage(run)
    sums = dict.fromkeys(("total", *LOSS_KEYS), 0.0)
    for micro in range(cfg.grad_accum):
        batch = next(stream)
        if run.fsdp:  # FSDP2: gradients of earlier micro-batches accumulate unsharded, reduced with the last one's
            run.ddp_model.set_requires_gradient_sync(micro == cfg.grad_accum - 1)
            sync = contextlib.nullcontext()
        else:
            sync = contextlib.nullcontext() if micro == cfg.grad_accum - 1 else accelerator.no_sync(run.ddp_model)
        with sync, accelerator.autocast():
            noise = _step_generator(cfg.seed, state.step, micro, accelerator.process_index)
            batch = random_shift(batch, run.config.training.random_shift, noise)
            batch = task_shift(batch, run.config.training.task_shift, noise)
            losses = run.ddp_model(batch, generator=noise, stage=stage)
            _stop_if_not_finite(run, losses)
            accelerator.backward(losses.total / cfg.grad_accum)
        for key in sums:
            sums[key] += float(getattr(losses, key).detach()) / cfg.grad_accum
        state.batches_in_epoch += 1
    accelerator.clip_grad_norm_(run.parameters, cfg.max_grad_norm)  # FSDP: DTensor grads, the norm of the whole
    run.optimizer.step()
    run.scheduler.step()
    run.optimizer.zero_grad(set_to_none=True)
    state.step += 1
    state.samples_seen += run.global_batch
    if run.ema is not None:
        with torch.no_grad():
            for key, value in run.model.state_dict().items():  # FSDP: this rank's shards of both
                if key in run.ema:
                    run.ema[key].lerp_(value.float(), 1.0 - cfg.ema_decay)
    return sums


def _step_stage(run: _Run) -> str:
    """The stage this step trains: the run's own, except in joint training's head tail (training.head_tail), where
    the action head alone fits a z that no longer moves (the encoder, F and G get no gradient, so AdamW leaves them
    exactly as they are, and no generator runs)."""
    if run.state.step < run.tail_from:
        return run.cfg.stage
    run.model.encoder.eval()  # still from here on, as in the action-head stage
    return "action-head"


def _prepare(cfg: TrainConfig) -> _Run:
    """Check the arguments and the dataset, build the model, data, optimizer and schedule; restore a resumed run."""
    _check_arguments(cfg)
    config = model_config(cfg)
    training = config.training
    total_steps = cfg.steps or training.steps
    tail_steps = round(training.head_tail * total_steps) if cfg.stage == "joint" else 0
    accelerator = _accelerator(cfg, unused_parameters=tail_steps > 0)
    rank, world = accelerator.process_index, accelerator.num_processes
    run_dir = Path(cfg.output)
    checkpoints = list_checkpoints(run_dir)
    if checkpoints and not cfg.resume:
        raise FileExistsError(
            f"{run_dir} already holds checkpoints; pass --resume to continue it or choose another --output"
        )
    if cfg.resume and not checkpoints:
        raise CheckpointError(f"--resume: no checkpoint in {run_dir / 'checkpoints'}")
    global_batch = cfg.batch_size or training.global_batch_size
    if global_batch % (world * cfg.grad_accum):
        raise ValueError(
            f"global batch {global_batch} is not divisible by {world} processes x {cfg.grad_accum} accumulation steps"
        )
    per_rank = global_batch // (world * cfg.grad_accum)
    torch.manual_seed(cfg.seed + rank)

    roots = dataset_roots(cfg)
    datasets = [LeRobotDataset(root) for root in roots]
    labelled = not cfg.generator_warmup  # the warm-up reads video alone: an action-free pool is enough
    for dataset in datasets:
        check_dataset_fits(dataset, config, labelled)  # before building a model that may have billions of parameters
    rates = {str(d.root): d.fps for d in datasets}
    if len(set(rates.values())) > 1:
        raise DatasetError(f"datasets of different frame rates {rates}: horizons and strides count frames")
    dataset = datasets[0]
    latent_caches = _as_tuple(cfg.latent_cache)
    if latent_caches and len(latent_caches) != len(datasets):
        raise ValueError(f"--latent-cache: {len(latent_caches)} caches for {len(datasets)} datasets (one each)")
    if not labelled:
        normalizer = None  # nothing the warm-up trains reads a state or an action
    elif cfg.resume:
        normalizer = Normalizer.load(checkpoints[-1] / "norm_stats.json")
    else:
        normalizer = normalizer_from_datasets(datasets, config)  # combined over every dataset of the run
    from ..models.text_encoder import build_text_encoder, check_text_source

    check_text_source(config.text)  # before the model is built: a text model of other widths is named now
    text_encoder = None
    if cfg.text_cache:
        text_encoder = build_text_encoder(config.text, accelerator.device, cache_dir=cfg.text_cache)
    components = CONTROL if cfg.head_only else None  # the action-head stage builds no generator, VAE or F
    with torch.device(accelerator.device):
        model = Enfold(config, components=components, text_encoder=text_encoder)
    if cfg.init_from and cfg.head_only:
        _init_head_stage_from(model, Path(cfg.init_from), with_head=cfg.continue_head)
    elif cfg.init_from:
        _init_generator_from(model, Path(cfg.init_from))
    if cfg.gradient_checkpointing:
        model.enable_gradient_checkpointing()
    parts = []
    for i, each in enumerate(datasets):
        frame_cache = FrameCache(each, config, cfg.frame_cache) if cfg.frame_cache else None
        latent_cache = _open_latent_cache(cfg, each, config, model, latent_caches[i] if latent_caches else None)
        parts.append(EnfoldWindows(each, config, normalizer, frame_cache, labelled=labelled, **latent_cache))
    windows = parts[0] if len(parts) == 1 else torch.utils.data.ConcatDataset(parts)
    if latent_caches and config.training.random_shift:
        warnings.warn(
            "training.random_shift over a latent cache shifts only the encoder's frames: the teacher's clip stays "
            "unshifted (on the embedded benchmark this cost Enfold 9 points; README, 'The recipe'); "
            "training.task_shift shifts the task head's input alone",
            stacklevel=2,
        )
    video_windows, video_per_batch = _video_windows(cfg, config, dataset, model, per_rank)
    if EpochOrder.batches_per_epoch(len(windows), world, per_rank - video_per_batch) == 0:
        where = " + ".join(map(str, roots))
        raise DatasetError(f"{where}: {len(windows)} windows cannot fill one batch of {global_batch}")
    # a stage trains one part alone; nothing else runs a backward (DDP sees no idle weights, no weight decay)
    trained_alone = "generator" if cfg.generator_warmup else "action_head" if cfg.head_only else None
    if trained_alone:
        for name, module in model.named_children():
            module.requires_grad_(name == trained_alone)
    if cfg.distributed == "fsdp":
        from . import fsdp

        fsdp.shard(model, accelerator.device)  # before the optimizer: the parameters become DTensor shards
    parameters = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(
        parameters,
        lr=cfg.learning_rate if cfg.learning_rate is not None else training.learning_rate,
        weight_decay=cfg.weight_decay if cfg.weight_decay is not None else training.weight_decay,
    )
    restart_at = total_steps - tail_steps if training.tail_restart else None
    scheduler = _schedule(optimizer, cfg.warmup_steps, total_steps, restart_at)
    ema = (
        {
            k: v.detach().clone().float()
            for k, v in model.state_dict().items()
            if k.split(".")[0] in CONTROL and v.is_floating_point()
        }
        if cfg.ema_decay
        else None
    )

    state = TrainingState(step=0, epoch=0, batches_in_epoch=0, samples_seen=0, seed=cfg.seed, world_size=world)
    if cfg.resume:
        loaders = {}
        if cfg.distributed == "fsdp":  # the full saved states on every rank, each keeping its shard
            loaders = dict(
                load_model=lambda weights: fsdp.load_model_state(model, weights),
                load_optimizer=lambda saved: fsdp.load_optimizer_state(model, optimizer, saved),
            )
        state, saved_ema = load_training_state(checkpoints[-1], model, optimizer, scheduler, **loaders)
        if state.world_size != world:
            raise CheckpointError(
                f"{checkpoints[-1]} was written by {state.world_size} processes; resume it with "
                f"the same number (got {world}) so the data order continues exactly"
            )
        if saved_ema is not None:
            ema = fsdp.like(ema, saved_ema) if cfg.distributed == "fsdp" else saved_ema
    model.train()
    if cfg.head_only:
        model.encoder.eval()  # frozen: z is the same function of the views at every step
    if cfg.distributed == "fsdp":
        ddp_model = model  # sharded in place; accelerate wraps neither the model nor the optimizer
    else:
        ddp_model, optimizer = accelerator.prepare(model, optimizer)
    if accelerator.is_main_process:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(
            run_dir / "run_config.json",
            json.dumps({"train": dataclasses.asdict(cfg), "model": config.to_dict()}, indent=2) + "\n",
        )
    return _Run(
        cfg, config, accelerator, run_dir, datasets, normalizer, windows, video_windows, video_per_batch, model,
        ddp_model, parameters, optimizer, scheduler, ema, state, total_steps, global_batch, per_rank,
        checkpoints[-1] if checkpoints else None, total_steps - tail_steps,
    )  # fmt: skip


def _schedule(optimizer: torch.optim.Optimizer, warmup_steps: int, total_steps: int, restart_at: int | None) -> Any:
    """Linear warm-up then cosine to 0 over the run; with `restart_at` (training.tail_restart), that over the steps
    before it and again over the steps from it, so the head tail starts at the peak rate."""
    from transformers import get_cosine_schedule_with_warmup

    if restart_at is None:
        return get_cosine_schedule_with_warmup(optimizer, min(warmup_steps, total_steps // 10 + 1), total_steps)

    def factor(step: int, steps: int) -> float:  # transformers' warm-up and half cosine, over `steps`
        warmup = min(warmup_steps, steps // 10 + 1)
        if step < warmup:
            return step / max(1, warmup)
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * (step - warmup) / max(1, steps - warmup))))

    def rate(step: int) -> float:
        return factor(step, restart_at) if step < restart_at else factor(step - restart_at, total_steps - restart_at)

    return torch.optim.lr_scheduler.LambdaLR(optimizer, rate)


def _batches(run: _Run) -> Iterator[EnfoldBatch]:
    """Batches from the saved data position on, epoch after epoch (an epoch: every labelled window once)."""
    cfg, state, accelerator = run.cfg, run.state, run.accelerator
    rank, world = accelerator.process_index, accelerator.num_processes
    labelled_per_batch = run.per_rank - run.video_per_batch
    data = torch.utils.data.ConcatDataset([run.windows, *run.video_windows])
    while True:
        skip = state.batches_in_epoch
        order = EpochOrder(len(run.windows), cfg.seed, state.epoch, rank, world, labelled_per_batch, skip)
        if run.video_windows:
            video = len(data) - len(run.windows)
            batches = MixedOrder(order, len(run.windows), video, labelled_per_batch, run.video_per_batch, cfg.seed,
                                 state.epoch, rank, skip)  # fmt: skip
            yield from windows_loader(data, run.per_rank, batch_sampler=batches, num_workers=cfg.num_workers)
        else:
            yield from windows_loader(run.windows, run.per_rank, sampler=order, num_workers=cfg.num_workers,
                                      drop_last=True)  # fmt: skip
        state.epoch, state.batches_in_epoch = state.epoch + 1, 0


def _stop_if_not_finite(run: _Run, losses: Any) -> None:
    """Raise NonFiniteLossError on every process when any process has a NaN/inf loss (before the update)."""
    bad = _first_nonfinite(losses)
    flag = torch.tensor([0.0 if bad else 1.0], device=run.accelerator.device)
    if run.accelerator.reduce(flag, reduction="min").item() < 1.0:
        last = run.last_checkpoint
        where = f"the last good checkpoint is {last}" if last else "no checkpoint was written yet"
        what = f"{bad[0]} loss is {bad[1]}" if bad else "a loss on another process is not finite"
        raise NonFiniteLossError(f"{what} at step {run.state.step}; stopped before the update ({where})")


def _log(run: _Run, window: list[dict[str, float]], clock: dict[str, float], bar: Any, logger: Any) -> None:
    """Mean losses of the steps since the last log, samples/s, lr: to the progress bar and the metrics files."""
    now, state = time.perf_counter(), run.state
    rate = (state.samples_seen - clock["samples"]) / max(now - clock["logged"], 1e-9)
    mean = {k: sum(w[k] for w in window) / len(window) for k in window[0]}
    bar.set_postfix(g2r=f"{mean['g2r']:.3f}", r2g=f"{mean['r2g']:.3f}", act=f"{mean['action']:.3f}", sps=f"{rate:.1f}")
    if logger:
        logger.log(
            state.step,
            {
                **{f"loss/{k}": v for k, v in mean.items()},
                "lr": run.scheduler.get_last_lr()[0],
                "samples_per_s": rate,
                "epoch": state.epoch,
                "elapsed_s": now - clock["started"],
            },
        )
    clock["logged"], clock["samples"] = now, state.samples_seen


def _gathered(run: _Run, optimizer: bool = True) -> dict[str, Any] | None:
    """FSDP: the full weights (and optimizer state) on the main process, the full EMA; None without FSDP.
    A collective: every process must call it."""
    if not run.fsdp:
        return None
    from . import fsdp

    return {
        "model": fsdp.full_model_state(run.model),
        "optimizer": fsdp.full_optimizer_state(run.model, run.optimizer) if optimizer else None,
        "ema": fsdp.full_tensors(run.ema) if run.ema is not None else None,
    }


def _save(run: _Run) -> None:
    """An atomic checkpoint of the main process (every process waits for it; FSDP: gathers the shards first)."""
    accelerator = run.accelerator
    accelerator.wait_for_everyone()
    full = _gathered(run)
    if run.main:
        optimizer = run.optimizer.optimizer if hasattr(run.optimizer, "optimizer") else run.optimizer
        extra = dict(model_state=full["model"], optimizer_state=full["optimizer"]) if full else {}
        run.last_checkpoint = save_checkpoint(
            run.run_dir, accelerator.unwrap_model(run.ddp_model), run.normalizer, optimizer, run.scheduler, run.state,
            full["ema"] if full else run.ema, run.cfg.keep_last, **extra,
        )  # fmt: skip
    accelerator.wait_for_everyone()


def _open_latent_cache(
    cfg: TrainConfig, dataset: LeRobotDataset, config: EnfoldConfig, model: Enfold, path: str | None = None
) -> dict:
    """The precomputed latents, refused if the dataset, the clip geometry or the VAE changed since."""
    if not path:
        return {}
    if not config.uses_generator:  # so one command trains every variant side by side, a flag apart
        warnings.warn(f"variant {config.loss.variant!r} trains from pixels: the latent cache {path} is not read",
                      stacklevel=2)  # fmt: skip
        return {}
    from .caches import LatentCache, vae_identity

    return {"latent_cache": LatentCache(path, dataset, config, vae_identity(model.vae))}


def _video_windows(
    cfg: TrainConfig, config: EnfoldConfig, dataset: LeRobotDataset, model: Enfold, per_rank: int
) -> tuple[list[EnfoldWindows], int]:
    """The action-free video datasets' windows and how many of each rank's batch they fill (checked first)."""
    if not cfg.video_datasets:
        if cfg.video_latent_caches:
            raise ValueError("--video-latent-cache is given without --video-dataset")
        return [], 0
    if config.loss.variant == "action-only":
        raise ValueError(
            "--video-dataset: variant 'action-only' trains the encoder from actions alone, so action-free video has "
            "nothing to train; drop --video-dataset, or train a variant with G2R (e.g. multi-level)"
        )
    if not 0.0 < cfg.video_ratio < 1.0:
        raise ValueError(f"--video-ratio must be in (0, 1), got {cfg.video_ratio}")
    video_per_batch = round(cfg.video_ratio * per_rank)
    if not 0 < video_per_batch < per_rank:
        raise ValueError(
            f"--video-ratio {cfg.video_ratio} of a per-process batch of {per_rank} leaves {video_per_batch} video "
            "windows: both kinds need at least one (raise the batch size or change the ratio)"
        )
    if cfg.latent_cache and len(cfg.video_latent_caches) != len(cfg.video_datasets):
        raise ValueError(
            f"with --latent-cache every video dataset needs its own cache: {len(cfg.video_datasets)} "
            f"--video-dataset, {len(cfg.video_latent_caches)} --video-latent-cache (enfold cache --dataset DIR)"
        )
    if cfg.video_latent_caches and not cfg.latent_cache:
        raise ValueError("--video-latent-cache needs --latent-cache for the labelled dataset too")
    windows = []
    for i, root in enumerate(cfg.video_datasets):
        video = LeRobotDataset(root)
        check_dataset_fits(video, config, labelled=False)
        if video.info.get("fps") != dataset.info.get("fps"):
            raise DatasetError(
                f"{root}: {video.info.get('fps')} fps, the labelled dataset {dataset.root} {dataset.info.get('fps')}: "
                "the future clip's stride counts frames, so both must have the same rate"
            )
        frame_cache = FrameCache(video, config, cfg.frame_cache) if cfg.frame_cache else None
        caches = cfg.video_latent_caches[i] if cfg.video_latent_caches else None
        latent_cache = _open_latent_cache(cfg, video, config, model, caches) if caches else {}
        windows.append(EnfoldWindows(video, config, frame_cache=frame_cache, labelled=False, **latent_cache))
    return windows, video_per_batch


def _as_tuple(value: str | tuple[str, ...] | list[str] | None) -> tuple[str, ...]:
    if value is None:
        return ()
    return (value,) if isinstance(value, str) else tuple(value)


def dataset_roots(cfg: TrainConfig) -> tuple[str, ...]:
    """The labelled datasets of a run (`--dataset A [B ...]`), each once."""
    roots = _as_tuple(cfg.dataset)
    if not roots:
        raise ValueError("--dataset: at least one dataset is needed")
    if len(set(roots)) != len(roots):
        raise ValueError(f"--dataset names a dataset twice: {list(roots)}")
    return roots


def _check_head_stage(cfg: TrainConfig) -> None:
    """The action-head stage reads labelled windows through a loaded encoder: no generator, no video."""
    if not cfg.init_from:
        raise ValueError(
            "--stage action-head trains a head over a trained encoder: --init-from a joint run's checkpoint "
            "(RUN/checkpoints/step-N) or control export (RUN/control)"
        )
    if cfg.latent_cache or cfg.video_datasets:
        raise ValueError(
            "--stage action-head runs no generator: --latent-cache and --video-dataset do not apply (drop them)"
        )
    if cfg.encoder_weights:
        raise ValueError("--stage action-head loads its encoder from --init-from; drop --encoder-weights")


def _check_arguments(cfg: TrainConfig) -> None:
    """Before anything is built or read: the stage and its flags; a given step count or batch positive, a rate not
    negative (0 is a rate: nothing moves)."""
    if cfg.stage not in STAGES:
        raise ValueError(f"stage must be one of {STAGES}, got {cfg.stage!r}")
    if cfg.head_only:
        _check_head_stage(cfg)
    elif cfg.continue_head:
        raise ValueError("--continue-head belongs to --stage action-head (it names the head that stage starts from)")
    for name in ("steps", "batch_size"):
        value = getattr(cfg, name)
        if value is not None and value < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {value}")
    for name in ("learning_rate", "weight_decay"):
        value = getattr(cfg, name)
        if value is not None and not value >= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {value}")


def _checkpoint_weights(checkpoint: Path, parts: tuple[str, ...]) -> dict[str, torch.Tensor]:
    """The tensors of `parts` (top-level components) in an Enfold checkpoint's weights, format checked."""
    from safetensors.torch import load_file

    path = checkpoint / WEIGHTS_NAME
    if not path.is_file():
        raise CheckpointError(f"--init-from {checkpoint}: no {WEIGHTS_NAME} there")
    try:
        check_checkpoint_format(path)
    except ValueError as err:
        raise CheckpointError(f"--init-from: {err}") from err
    return {k: v for k, v in load_file(path).items() if k.split(".")[0] in parts}


def _init_head_stage_from(model: Enfold, checkpoint: Path, with_head: bool = False) -> None:
    """The action-head stage's encoder (and, `with_head`, its head): every tensor of an earlier run, exactly."""
    parts = ("encoder", "action_head") if with_head else ("encoder",)
    weights = _checkpoint_weights(checkpoint, parts)
    saved = checkpoint / "config.json"
    if saved.is_file():  # name the likeliest mismatch first: the objective decides the encoder's parts
        variant = EnfoldConfig.load(saved).loss.variant
        if variant != model.config.loss.variant:
            raise CheckpointError(
                f"--init-from {checkpoint}: that run trained variant {variant!r}, this one is "
                f"{model.config.loss.variant!r}; pass --variant {variant}"
            )
    wanted = {k: v.shape for k, v in model.state_dict().items() if k.split(".")[0] in parts}
    absent = sorted(set(wanted) - set(weights))
    unexpected = sorted(set(weights) - set(wanted))
    reshaped = sorted(k for k in set(wanted) & set(weights) if weights[k].shape != wanted[k])
    if absent or unexpected or reshaped:
        raise CheckpointError(
            f"--init-from {checkpoint}: its {' or '.join(parts)} does not match this config's (missing {absent[:3]}, "
            f"unexpected {unexpected[:3]}, other shapes {reshaped[:3]}); give the stage the run's preset, --set and "
            "--variant"
        )
    model.load_state_dict(weights, strict=False)


def _init_generator_from(model: Enfold, checkpoint: Path) -> None:
    """Start the generator (and the VAE) from an earlier run, e.g. the video-only warm-up."""
    weights = _checkpoint_weights(checkpoint, ("generator", "vae"))
    wanted = [k for k in model.state_dict() if k.split(".")[0] in ("generator", "vae")]
    # a video-only warm-up has no z projection: R2G trains it from its initialisation, as after a pretrained Cosmos
    absent = [k for k in wanted if k not in weights and not k.startswith("generator.z_proj.")]
    unexpected = sorted(set(weights) - set(wanted))
    if absent or unexpected:
        raise CheckpointError(
            f"--init-from {checkpoint}: generator/VAE tensors do not match (missing {absent[:3]}, "
            f"unexpected {unexpected[:3]})"
        )
    model.load_state_dict(weights, strict=False)
