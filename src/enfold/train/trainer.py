"""`enfold train`: the whole model of the core issue on a LeRobot dataset, one process or many (Accelerate).

The step, in one place (`train`): draw a batch in a seeded, resumable order; run `model(batch)` (one encoder pass,
one generator pass, three losses, the paper's stop-gradients); stop on a non-finite loss; backward; clip; AdamW;
cosine schedule; EMA; log; checkpoint atomically. Noise and timesteps of each step come from a generator seeded by
(seed, step, micro-batch, rank), so a resumed run draws exactly what an uninterrupted one would.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from ..data.lerobot import DatasetError, LeRobotDataset
from ..data.stats import Normalizer
from ..data.windows import EnfoldWindows, FrameCache, check_dataset_fits, normalizer_from_dataset, windows_loader
from ..models.config import EnfoldConfig, get_preset
from ..models.enfold import CONTROL, Enfold
from .checkpoint import (
    CheckpointError,
    TrainingState,
    export_control,
    list_checkpoints,
    load_training_state,
    save_checkpoint,
)
from .metrics import LOSS_KEYS, MetricsLogger

STAGES = ("joint", "generator-warmup")


class NonFiniteLossError(RuntimeError):
    """A loss became NaN or infinite; training stopped before the update, the last checkpoint is untouched."""


@dataclass(frozen=True)
class TrainConfig:
    dataset: str
    output: str
    preset: str = "tiny"
    stage: str = "joint"  # or "generator-warmup": the generator alone, video-only, before joint training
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
    vae: str | None = None  # a trained VAE directory (the VAE stage's output)
    init_from: str | None = None  # load the generator (and VAE) from an Enfold checkpoint, e.g. the warm-up's
    latent_cache: str | None = None
    text_cache: str | None = None
    frame_cache: str | None = None
    distributed: str = "ddp"  # or "fsdp" (paper presets: shards encoder, generator and head blocks)
    resume: bool = False
    stop_after: int | None = None  # end this invocation after that many steps (time-limited jobs); --resume goes on
    wandb_project: str | None = None
    progress: bool = True


@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    first: dict[str, float]
    last: dict[str, float]
    wall_s: float
    checkpoint: Path | None
    control: Path | None


def model_config(cfg: TrainConfig) -> EnfoldConfig:
    config = get_preset(cfg.preset)
    loss = config.loss
    if cfg.variant:
        loss = dataclasses.replace(loss, variant=cfg.variant)
    if cfg.stage == "generator-warmup":
        loss = dataclasses.replace(loss, variant="video-only")
    vae = dataclasses.replace(config.vae, pretrained=cfg.vae) if cfg.vae else config.vae
    return config.replace(loss=loss, vae=vae)


def _accelerator(cfg: TrainConfig):
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    precision = cfg.precision
    if precision == "auto":
        precision = "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "fp32"
    kwargs = {"mixed_precision": "bf16" if precision == "bf16" else "no"}
    if cfg.distributed == "fsdp":
        from accelerate import FullyShardedDataParallelPlugin
        from diffusers.models.transformers.transformer_cosmos import CosmosTransformerBlock
        from transformers.models.dinov3_vit.modeling_dinov3_vit import DINOv3ViTLayer

        from ..models.layers import HeadBlock

        kwargs["fsdp_plugin"] = FullyShardedDataParallelPlugin(
            auto_wrap_policy="transformer_based_wrap",
            transformer_cls_names_to_wrap=[
                DINOv3ViTLayer.__name__,
                CosmosTransformerBlock.__name__,
                HeadBlock.__name__,
            ],
            use_orig_params=True,  # frozen VAE and trainable blocks in one model
        )
    elif cfg.distributed != "ddp":
        raise ValueError(f"distributed must be 'ddp' or 'fsdp', got {cfg.distributed!r}")
    # cpu=True lets torchrun/accelerate launch form a gloo process group on machines without CUDA
    return Accelerator(
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=False)],
        cpu=not torch.cuda.is_available(),
        **kwargs,
    )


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


def train(cfg: TrainConfig) -> TrainResult:
    if cfg.stage not in STAGES:
        raise ValueError(f"stage must be one of {STAGES}, got {cfg.stage!r}")
    accelerator = _accelerator(cfg)
    rank, world = accelerator.process_index, accelerator.num_processes
    run_dir = Path(cfg.output)
    checkpoints = list_checkpoints(run_dir)
    if checkpoints and not cfg.resume:
        raise FileExistsError(
            f"{run_dir} already holds checkpoints; pass --resume to continue it or choose another --output"
        )
    if cfg.resume and not checkpoints:
        raise CheckpointError(f"--resume: no checkpoint in {run_dir / 'checkpoints'}")
    config = model_config(cfg)
    training = config.training
    total_steps = cfg.steps or training.steps
    global_batch = cfg.batch_size or training.global_batch_size
    if global_batch % (world * cfg.grad_accum):
        raise ValueError(
            f"global batch {global_batch} is not divisible by {world} processes x {cfg.grad_accum} accumulation steps"
        )
    per_rank = global_batch // (world * cfg.grad_accum)
    torch.manual_seed(cfg.seed + rank)

    dataset = LeRobotDataset(cfg.dataset)
    check_dataset_fits(dataset, config)  # before building a model that may have billions of parameters
    normalizer = (
        Normalizer.load(checkpoints[-1] / "norm_stats.json") if cfg.resume else normalizer_from_dataset(dataset, config)
    )
    text_encoder = None
    if cfg.text_cache:
        from ..models.text_encoder import build_text_encoder

        text_encoder = build_text_encoder(config.text, accelerator.device, cache_dir=cfg.text_cache)
    with torch.device(accelerator.device):
        model = Enfold(config, text_encoder=text_encoder)
    if cfg.init_from:
        _init_generator_from(model, Path(cfg.init_from))
    if cfg.gradient_checkpointing:
        model.enable_gradient_checkpointing()
    frame_cache = FrameCache(dataset, config, cfg.frame_cache) if cfg.frame_cache else None
    latent_cache = _open_latent_cache(cfg, dataset, config, model)
    windows = EnfoldWindows(dataset, config, normalizer, frame_cache=frame_cache, **latent_cache)
    if EpochOrder.batches_per_epoch(len(windows), world, per_rank) == 0:
        raise DatasetError(f"{cfg.dataset}: {len(windows)} windows cannot fill one batch of {global_batch}")
    trained = model.generator if cfg.stage == "generator-warmup" else model
    parameters = [p for p in trained.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(
        parameters,
        lr=cfg.learning_rate or training.learning_rate,
        weight_decay=cfg.weight_decay if cfg.weight_decay is not None else training.weight_decay,
    )
    from transformers import get_cosine_schedule_with_warmup

    scheduler = get_cosine_schedule_with_warmup(optimizer, min(cfg.warmup_steps, total_steps // 10 + 1), total_steps)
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
        state, saved_ema = load_training_state(checkpoints[-1], model, optimizer, scheduler)
        if state.world_size != world:
            raise CheckpointError(
                f"{checkpoints[-1]} was written by {state.world_size} processes; resume it with "
                f"the same number (got {world}) so the data order continues exactly"
            )
        ema = saved_ema if saved_ema is not None else ema
    model.train()
    ddp_model, optimizer = accelerator.prepare(model, optimizer)
    main = accelerator.is_main_process
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "run_config.json").write_text(
            json.dumps({"train": dataclasses.asdict(cfg), "model": config.to_dict()}, indent=2) + "\n"
        )
    logger = MetricsLogger(run_dir, cfg.wandb_project, dataclasses.asdict(cfg), state.step) if main else None

    def batches():
        """Batches from the saved data position on, epoch after epoch."""
        while True:
            sampler = EpochOrder(len(windows), cfg.seed, state.epoch, rank, world, per_rank, state.batches_in_epoch)
            yield from windows_loader(windows, per_rank, sampler=sampler, num_workers=cfg.num_workers, drop_last=True)
            state.epoch, state.batches_in_epoch = state.epoch + 1, 0

    from tqdm.auto import tqdm

    bar = tqdm(
        total=total_steps,
        initial=state.step,
        desc=f"train {cfg.stage}",
        unit="step",
        disable=not (main and cfg.progress),
    )
    stream, window, first, last_checkpoint = batches(), [], None, checkpoints[-1] if checkpoints else None
    sums: dict[str, float] = {}  # the last step's losses (none when a finished run is resumed)
    started = last_log = time.perf_counter()
    samples_at_log = state.samples_seen
    try:
        stop_at = min(total_steps, state.step + cfg.stop_after) if cfg.stop_after else total_steps
        while state.step < stop_at:
            sums = dict.fromkeys(("total", *LOSS_KEYS), 0.0)
            for micro in range(cfg.grad_accum):
                batch = next(stream)
                sync = contextlib.nullcontext() if micro == cfg.grad_accum - 1 else accelerator.no_sync(ddp_model)
                with sync, accelerator.autocast():
                    losses = ddp_model(batch, generator=_step_generator(cfg.seed, state.step, micro, rank))
                    bad = _first_nonfinite(losses)
                    flag = torch.tensor([0.0 if bad else 1.0], device=accelerator.device)
                    if accelerator.reduce(flag, reduction="min").item() < 1.0:
                        where = (
                            f"the last good checkpoint is {last_checkpoint}"
                            if last_checkpoint
                            else "no checkpoint was written yet"
                        )
                        what = f"{bad[0]} loss is {bad[1]}" if bad else "a loss on another process is not finite"
                        raise NonFiniteLossError(f"{what} at step {state.step}; stopped before the update ({where})")
                    objective = losses.r2g if cfg.stage == "generator-warmup" else losses.total
                    accelerator.backward(objective / cfg.grad_accum)
                for key in sums:
                    sums[key] += float(getattr(losses, key).detach()) / cfg.grad_accum
                state.batches_in_epoch += 1
            accelerator.clip_grad_norm_(parameters, cfg.max_grad_norm)
            optimizer.step()
            scheduler.step()
            optimizer.zero_grad(set_to_none=True)
            state.step += 1
            state.samples_seen += global_batch
            if ema is not None:
                with torch.no_grad():
                    for key, value in model.state_dict().items():
                        if key in ema:
                            ema[key].lerp_(value.float(), 1.0 - cfg.ema_decay)
            window.append(sums)
            first = first or sums
            bar.update(1)
            if state.step % cfg.log_every == 0 or state.step == total_steps:
                now = time.perf_counter()
                rate = (state.samples_seen - samples_at_log) / max(now - last_log, 1e-9)
                mean = {k: sum(w[k] for w in window) / len(window) for k in sums}
                bar.set_postfix(
                    g2r=f"{mean['g2r']:.3f}", r2g=f"{mean['r2g']:.3f}", act=f"{mean['action']:.3f}", sps=f"{rate:.1f}"
                )
                if logger:
                    logger.log(
                        state.step,
                        {
                            **{f"loss/{k}": v for k, v in mean.items()},
                            "lr": scheduler.get_last_lr()[0],
                            "samples_per_s": rate,
                            "epoch": state.epoch,
                            "elapsed_s": now - started,
                        },
                    )
                window, last_log, samples_at_log = [], now, state.samples_seen
            if state.step % cfg.save_every == 0 or state.step == stop_at:
                accelerator.wait_for_everyone()
                if main:
                    unwrapped = accelerator.unwrap_model(ddp_model)
                    last_checkpoint = save_checkpoint(
                        run_dir,
                        unwrapped,
                        normalizer,
                        optimizer.optimizer if hasattr(optimizer, "optimizer") else optimizer,
                        scheduler,
                        state,
                        ema,
                        cfg.keep_last,
                    )
                accelerator.wait_for_everyone()
    finally:
        bar.close()
        if logger:
            logger.close()
    control = None
    if main:
        control = export_control(run_dir, accelerator.unwrap_model(ddp_model), normalizer, ema)
    accelerator.wait_for_everyone()
    return TrainResult(run_dir, state.step, first or {}, sums, time.perf_counter() - started, last_checkpoint, control)


def _open_latent_cache(cfg: TrainConfig, dataset: LeRobotDataset, config: EnfoldConfig, model: Enfold) -> dict:
    """The precomputed latents, refused if the dataset, the clip geometry or the VAE changed since."""
    if not cfg.latent_cache:
        return {}
    if not config.uses_generator:
        raise ValueError(f"variant {config.loss.variant!r} trains from pixels; --latent-cache does not apply")
    from .caches import LatentCache, vae_identity

    return {"latent_cache": LatentCache(cfg.latent_cache, dataset, config, vae_identity(model.vae))}


def _init_generator_from(model: Enfold, checkpoint: Path) -> None:
    """Start the generator (and the VAE) from an earlier run, e.g. the video-only warm-up."""
    from safetensors.torch import load_file

    path = checkpoint / "model.safetensors"
    if not path.is_file():
        raise CheckpointError(f"--init-from {checkpoint}: no model.safetensors there")
    weights = {k: v for k, v in load_file(path).items() if k.split(".")[0] in ("generator", "vae")}
    _, unexpected = model.load_state_dict(weights, strict=False)
    absent = [k for k in model.state_dict() if k.split(".")[0] in ("generator", "vae") and k not in weights]
    if absent or unexpected:
        raise CheckpointError(f"--init-from {checkpoint}: generator/VAE tensors do not match ({absent[:3]} missing)")
