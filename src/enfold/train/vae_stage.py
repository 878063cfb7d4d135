"""`train_vae`: a short training stage of the preset's Wan video VAE on a dataset's clips (for presets without one).

At paper size the VAE is Wan 2.1's pretrained tokenizer. The CPU preset (`tiny`) has no pretrained VAE of its size,
so this stage trains one on the very clips Enfold later encodes: the current frame and the strided future of every
view, tiled on the preset's canvas (`EnfoldWindows` + `compose_canvas`), in [-1, 1], shape (B, 3, 1 + F, H, W).

A fresh VAE is trained the way Wan's was, images first:
  1. it is *inflated*: every causal 3D convolution starts with zero weights on the previous frames and the temporal
     down/up-sampling convolutions start as frame subsampling/duplication, so a clip is at first coded frame by frame
     exactly as an image (`inflate_temporal`); its posterior starts near-deterministic (`start_near_deterministic`);
  2. `image_steps` steps on single current frames (the whole canvas, so that a static camera's background sits at
     fixed places the decoder can learn): ~5x cheaper than clips, this is where it learns to use its latents at all
     (trained on clips from scratch, a CPU-sized run stays at the mean frame);
  3. optionally (`steps`, 0 by default) steps on the full clips, which train the temporal mixing; until then the VAE
     stays frame-separable and `enfold cache` encodes each frame once (train/caches.frame_separable_positions).
Loss: L1 + MSE between input and the reconstruction of a posterior sample, plus `kl_weight` times the KL of the
posterior to N(0, I) (mean over latent elements), plus, when `hard_pixel_weight` > 0, that weight times the same error
averaged over each clip's worst `hard_pixel_fraction` of pixels (`hard_pixel_error`): a mean over the whole canvas
lets a VAE drop a 1-3 px goal marker for almost nothing. One AdamW over both phases, gradient clipping at 1.0, linear
warm-up then cosine decay.

After training, the per-channel mean and std of the posterior means over `stats_clips` clips are stored in the VAE's
config (`latents_mean` / `latents_std`), so that `VideoVAE.encode` gives latents of ~zero mean and unit std per
channel. The result is a diffusers directory (`save_pretrained`, safetensors) that `load_wan_vae` and
`VideoVAE(replace(config.vae, pretrained=path))` load, plus `vae_stage.json` (settings, loss curve, PSNR of
held-out reconstructions before and after, timing). It is written to `<output>.incomplete` and renamed to
`<output>` only when complete.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from diffusers.models.autoencoders.autoencoder_kl_wan import WanCausalConv3d, WanResample
from torch.utils.data import Subset

from ..data.lerobot import LeRobotDataset
from ..data.windows import EnfoldWindows, ForkSafeDataLoader
from ..io import atomic_directory
from ..models.config import EnfoldConfig, ViewLayout, get_preset
from ..models.vae import load_wan_vae, wan_vae
from ..processor import compose_canvas

REPORT_NAME = "vae_stage.json"
HOLDOUT_FRACTION = 0.05  # episodes kept out of training for the PSNR check
INITIAL_LOGVAR = -10.0  # a fresh VAE starts with a near-deterministic posterior (std 0.007, not 1)
MAX_WARMUP = 20
MEAN_FRAME_MARGIN = 1.0  # dB over the mean frame below which the stage warns that its latents carry little


@dataclass
class VAEStageReport:
    output: str
    dataset: str
    preset: str
    image_steps: int
    steps: int  # clip steps
    image_batch_size: int
    batch_size: int
    learning_rate: float
    kl_weight: float
    hard_pixel_weight: float  # weight of the worst pixels' error in the loss (0: plain mean)
    hard_pixel_fraction: float
    seed: int
    train_clips: int  # windows the VAE trained on (one per frame of the training episodes)
    eval_clips: int  # clips of held-out episodes the PSNR is measured on
    eval_split: str  # "held-out episodes", or "training episodes" for a one-episode dataset
    loss_start: float  # mean total loss of the first logging window of the clip phase (image phase if no clips)
    loss_end: float  # mean total loss of the last logging window of the clip phase
    recon_start: float  # the same for the reconstruction term alone
    recon_end: float
    psnr_before: float  # dB on the eval clips (reconstruction from the posterior mean), before training
    psnr_after_images: float | None  # after the image phase (None without one)
    psnr_after: float  # after both phases
    psnr_mean_frame: float  # the training clips' mean canvas on the eval clips: a VAE that ignores its latents
    latents_mean: list[float]  # per channel, stored in the VAE's config
    latents_std: list[float]
    train_seconds: float
    wall_seconds: float
    # {"phase", "step", "loss", "recon", "kl", "lr"} every log_every steps; {"phase", "step", "psnr"} every eval_every
    loss_curve: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def train_vae(
    dataset: str | Path,
    output: str | Path,
    preset: str | EnfoldConfig = "tiny",
    steps: int = 0,
    batch_size: int = 4,
    learning_rate: float = 1e-3,  # at 6e-3 the demo's 600-step VAE stayed near its mean frame (README, "The recipe")
    kl_weight: float = 1e-4,
    seed: int = 0,
    num_workers: int = 0,
    hard_pixel_weight: float = 0.0,
    hard_pixel_fraction: float = 0.01,
    log_every: int = 10,
    progress: bool = True,
    image_steps: int = 300,
    image_batch_size: int = 8,
    eval_clips: int = 16,
    stats_clips: int = 128,
    eval_every: int = 0,
) -> VAEStageReport:
    """Train the preset's VAE on `dataset`'s clips and save it, with its latent statistics, to `output`.

    `image_steps` steps on single frames (batch `image_batch_size`), then `steps` steps on clips (batch
    `batch_size`); `hard_pixel_weight` > 0 adds the error of each clip's worst `hard_pixel_fraction` of pixels to
    the loss (see `vae_loss`). Starts from `config.vae.pretrained` when the preset names one (fine-tuning as is, no
    inflation), else from a fresh, inflated initialisation. PSNR on `eval_clips` clips of held-out episodes is
    measured before training, after each phase (and every `eval_every` steps when > 0, in the loss curve); the
    latent statistics come from `stats_clips` clips of the whole dataset. Refuses an existing `output`; a failed run
    leaves only `<output>.incomplete`.
    """
    started = time.perf_counter()
    config = get_preset(preset) if isinstance(preset, str) else preset
    output = Path(output)
    positive = {
        "image_steps + steps": image_steps + steps,
        "batch_size": batch_size,
        "image_batch_size": image_batch_size,
        "log_every": log_every,
        "eval_clips": eval_clips,
        "stats_clips": stats_clips,
    }
    for name, value in positive.items():
        if value < 1:
            raise ValueError(f"{name} must be at least 1, got {value}")
    for name, value in (
        ("image_steps", image_steps),
        ("steps", steps),
        ("eval_every", eval_every),
        ("num_workers", num_workers),
    ):
        if value < 0:
            raise ValueError(f"{name} must be >= 0, got {value}")
    if learning_rate <= 0 or kl_weight < 0:
        raise ValueError(f"learning_rate must be > 0 and kl_weight >= 0, got {learning_rate} and {kl_weight}")
    if hard_pixel_weight < 0 or not 0 < hard_pixel_fraction <= 1:
        raise ValueError(
            f"hard_pixel_weight must be >= 0 and hard_pixel_fraction in (0, 1], got {hard_pixel_weight} and "
            f"{hard_pixel_fraction}"
        )
    if output.exists():
        raise FileExistsError(f"{output} already exists; choose another output or remove it")

    ds = LeRobotDataset(dataset)
    windows = EnfoldWindows(ds, config, labelled=False)  # frames only: action-free video trains the VAE too
    train_rows, eval_rows, eval_split = _split_rows(ds, seed)
    rng = np.random.default_rng(seed)
    eval_rows = np.sort(rng.choice(eval_rows, size=min(eval_clips, len(eval_rows)), replace=False))
    stats_rows = np.sort(rng.choice(len(windows), size=min(stats_clips, len(windows)), replace=False))

    writer = atomic_directory(output, keep_on_error=True)  # a failed run leaves `<output>.incomplete`
    partial = writer.begin()  # the leftover of an interrupted run of this stage is removed first
    settings = {
        "dataset": str(Path(dataset).resolve()),
        "preset": config.name,
        "vae": dataclasses.asdict(config.vae),
        "image_steps": image_steps,
        "steps": steps,
        "image_batch_size": image_batch_size,
        "batch_size": batch_size,
        "learning_rate": learning_rate,
        "kl_weight": kl_weight,
        "hard_pixel_weight": hard_pixel_weight,
        "hard_pixel_fraction": hard_pixel_fraction,
        "seed": seed,
    }
    _write_json(partial / REPORT_NAME, {"status": "running", **settings})

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        if config.vae.pretrained:
            vae = load_wan_vae(config.vae.pretrained, config.vae)
        else:
            vae = wan_vae(config.vae)
            inflate_temporal(vae)
            start_near_deterministic(vae)
    vae = vae.float()

    collate = _ClipCollate(config.views)
    eval_video = collate([windows[int(i)] for i in eval_rows])
    psnr_before = reconstruction_psnr(vae, eval_video)

    total_steps = image_steps + steps
    optimizer = torch.optim.AdamW(vae.parameters(), lr=learning_rate, weight_decay=0.0, betas=(0.9, 0.99))
    warmup = min(MAX_WARMUP, max(1, total_steps // 10))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: _lr_factor(step, total_steps, warmup))
    noise = torch.Generator().manual_seed(seed + 1)
    curve: list[dict[str, Any]] = []

    from tqdm.auto import tqdm

    train_started = time.perf_counter()
    vae.train()
    bar = tqdm(total=total_steps, desc="vae stage", unit="step", disable=not progress)
    step = 0
    psnr_after_images = None
    phases = (("image", image_steps, image_batch_size), ("clip", steps, batch_size))
    for index, (phase, phase_steps, phase_batch) in enumerate(phases):
        if phase_steps == 0:
            continue
        bar.set_description(f"vae stage ({phase}s)")
        loader = _batches(windows, train_rows, phase_batch, num_workers, collate, seed + index)
        window: list[tuple[float, float, float]] = []
        for phase_step in range(1, phase_steps + 1):
            video = next(loader)
            if phase == "image":
                video = video[:, :, :1].contiguous()  # the current frame of each clip, the whole canvas
            loss, recon, kl = vae_loss(vae, video, kl_weight, noise, hard_pixel_weight, hard_pixel_fraction)
            if not torch.isfinite(loss.detach()):
                raise FloatingPointError(f"non-finite VAE loss at {phase} step {phase_step}: {loss.item()}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(vae.parameters(), 1.0)
            optimizer.step()
            scheduler.step()
            step += 1
            window.append((loss.item(), recon.item(), kl.item()))
            bar.update(1)
            bar.set_postfix(loss=f"{window[-1][0]:.4f}", kl=f"{window[-1][2]:.3g}")
            if phase_step % log_every == 0 or phase_step == phase_steps:
                loss_mean, recon_mean, kl_mean = np.mean(window, axis=0).tolist()
                lr = scheduler.get_last_lr()[0]
                curve.append(
                    {"phase": phase, "step": step, "loss": loss_mean, "recon": recon_mean, "kl": kl_mean, "lr": lr}
                )
                window = []
            if eval_every and step % eval_every == 0 and step < total_steps:
                curve.append({"phase": phase, "step": step, "psnr": reconstruction_psnr(vae, eval_video)})
        if phase == "image":
            psnr_after_images = reconstruction_psnr(vae, eval_video)
            curve.append({"phase": phase, "step": step, "psnr": psnr_after_images})
    bar.close()
    train_seconds = time.perf_counter() - train_started
    vae.eval()

    psnr_after = reconstruction_psnr(vae, eval_video)
    psnr_mean_frame = constant_psnr(mean_canvas(windows, stats_rows, collate, batch_size), eval_video)
    if psnr_after < psnr_mean_frame + MEAN_FRAME_MARGIN:
        warnings.warn(
            f"the VAE's reconstructions ({psnr_after:.1f} dB) do not clearly beat the training clips' mean frame "
            f"({psnr_mean_frame:.1f} dB): its latents carry little of the scene, so the teacher sees little; "
            "lower the learning rate or train longer (benchmarks/vae_fidelity.py shows what it keeps)",
            stacklevel=2,
        )
    mean, std = latent_statistics(vae, windows, stats_rows, collate, batch_size)
    vae.register_to_config(latents_mean=mean, latents_std=std)
    vae.save_pretrained(partial, safe_serialization=True)

    # the clip phase's curve, or the image phase's when the stage trains on frames only
    clip_losses = [p for p in curve if p["phase"] == ("clip" if steps else "image") and "loss" in p]
    report = VAEStageReport(
        output=str(output),
        dataset=settings["dataset"],
        preset=config.name,
        image_steps=image_steps,
        steps=steps,
        image_batch_size=image_batch_size,
        batch_size=batch_size,
        learning_rate=learning_rate,
        kl_weight=kl_weight,
        hard_pixel_weight=hard_pixel_weight,
        hard_pixel_fraction=hard_pixel_fraction,
        seed=seed,
        train_clips=len(train_rows),
        eval_clips=len(eval_rows),
        eval_split=eval_split,
        loss_start=clip_losses[0]["loss"],
        loss_end=clip_losses[-1]["loss"],
        recon_start=clip_losses[0]["recon"],
        recon_end=clip_losses[-1]["recon"],
        psnr_before=psnr_before,
        psnr_after_images=psnr_after_images,
        psnr_after=psnr_after,
        psnr_mean_frame=psnr_mean_frame,
        latents_mean=mean,
        latents_std=std,
        train_seconds=train_seconds,
        wall_seconds=time.perf_counter() - started,
        loss_curve=curve,
    )
    _write_json(partial / REPORT_NAME, {"status": "complete", **settings, **report.to_dict()})
    writer.commit()  # refuses an `output` that appeared while the stage ran (the result stays in `partial`)
    return report


# --- pieces ------------------------------------------------------------------------------------------------------


class _ClipCollate:
    """Windows -> (B, 3, 1 + F, H, W) float canvas clips in [0, 1] (picklable, for DataLoader workers)."""

    def __init__(self, views: tuple[ViewLayout, ...]) -> None:
        self.views = views

    def __call__(self, samples: list[dict]) -> torch.Tensor:
        video = {name: torch.stack([s["video"][name] for s in samples]) for name in samples[0]["video"]}
        canvas = compose_canvas(video, self.views)  # (B, 1 + F, 3, H, W) uint8
        return canvas.transpose(1, 2).float().div_(255.0)


def _batches(
    windows: EnfoldWindows, rows: np.ndarray, batch_size: int, num_workers: int, collate: _ClipCollate, seed: int
) -> Iterator[torch.Tensor]:
    """Endless shuffled batches of the windows at `rows` (a new seeded order every epoch)."""
    loader = ForkSafeDataLoader(
        Subset(windows, rows.tolist()),
        batch_size=batch_size,
        shuffle=True,
        drop_last=len(rows) >= batch_size,
        num_workers=num_workers,
        collate_fn=collate,
        generator=torch.Generator().manual_seed(seed),
        persistent_workers=num_workers > 0,
    )
    while True:
        yield from loader


@torch.no_grad()
def inflate_temporal(vae: Any) -> None:
    """Make a fresh AutoencoderKLWan code a clip frame by frame, like an image (Wan's image-to-video inflation).

    Causal 3D convolutions keep only their current-frame weights (the previous-frame slices become zero); the
    temporal downsampling convolutions start as "keep the latest frame", the temporal upsampling ones as "repeat the
    frame". What the image phase learns then carries over to clips unchanged, and the clip phase learns the rest.
    """
    time_convs = {m.time_conv for m in vae.modules() if isinstance(m, WanResample) and hasattr(m, "time_conv")}
    for module in vae.modules():
        if not isinstance(module, WanCausalConv3d) or module.kernel_size[0] == 1:
            continue
        if module in time_convs:
            module.weight.zero_()
            module.bias.zero_()
            eye = torch.eye(module.in_channels, dtype=module.weight.dtype)
            for k in range(module.out_channels // module.in_channels):  # upsampling: one copy per output frame
                module.weight[k * module.in_channels : (k + 1) * module.in_channels, :, -1, 0, 0] = eye
        else:
            module.weight[:, :, :-1].zero_()


@torch.no_grad()
def start_near_deterministic(vae: Any, logvar: float = INITIAL_LOGVAR) -> None:
    """Set the posterior's initial log-variance to `logvar` (the bias of the log-variance half of quant_conv).

    A fresh AutoencoderKLWan has logvar ~0: unit-variance noise on latent means of ~0.1, so the decoder of a short
    stage would see mostly noise and learn to ignore its latents.
    """
    z_dim = vae.config.z_dim
    vae.quant_conv.weight[z_dim:].mul_(0.1)
    vae.quant_conv.bias[z_dim:].fill_(logvar)


def vae_loss(
    vae: Any,
    video: torch.Tensor,
    kl_weight: float,
    generator: torch.Generator | None = None,
    hard_pixel_weight: float = 0.0,
    hard_pixel_fraction: float = 0.01,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(total, reconstruction, kl) of (B, 3, T, H, W) clips in [0, 1]; the reconstruction decodes a posterior sample.

    The reconstruction term is L1 + MSE over every pixel, plus `hard_pixel_weight` times the same error over each
    clip's worst `hard_pixel_fraction` of pixels."""
    x = video * 2.0 - 1.0
    posterior = vae.encode(x).latent_dist
    z = posterior.mean + posterior.std * torch.randn(posterior.mean.shape, generator=generator).to(x.device)
    reconstruction = vae.decode(z).sample
    error = (reconstruction - x).abs() + (reconstruction - x).square()  # (B, 3, T, H, W)
    recon = error.mean()
    if hard_pixel_weight > 0:
        recon = recon + hard_pixel_weight * hard_pixel_error(error, hard_pixel_fraction)
    kl = 0.5 * (posterior.mean.square() + posterior.var - 1.0 - posterior.logvar).mean()
    return recon + kl_weight * kl, recon, kl


def hard_pixel_error(error: torch.Tensor, fraction: float) -> torch.Tensor:
    """Mean over clips of the mean per-pixel error (summed over colour) of each clip's worst `fraction` of pixels.

    error: (B, C, T, H, W) >= 0. At least one pixel per clip counts."""
    per_pixel = error.sum(1).flatten(1)  # (B, T * H * W)
    k = max(1, round(fraction * per_pixel.shape[1]))
    return per_pixel.topk(k, dim=1).values.mean() / error.shape[1]


@torch.no_grad()
def reconstruction_psnr(vae: Any, video: torch.Tensor, batch_size: int = 4) -> float:
    """Mean PSNR (dB, pixels in [0, 1]) over clips of their reconstruction from the posterior mean."""
    was_training = vae.training
    vae.eval()
    value = mean_clip_psnr(reconstruct(vae, video, batch_size) - video)
    vae.train(was_training)
    return value


@torch.no_grad()
def reconstruct(vae: Any, video: torch.Tensor, batch_size: int = 4) -> torch.Tensor:
    """(B, 3, T, H, W) clips in [0, 1] coded to the posterior mean and decoded, clamped to [0, 1]."""
    out = [vae.decode(vae.encode(clip * 2.0 - 1.0).latent_dist.mode()).sample for clip in video.split(batch_size)]
    return ((torch.cat(out) + 1.0) / 2.0).clamp(0.0, 1.0)


@torch.no_grad()
def mean_canvas(windows: EnfoldWindows, rows: np.ndarray, collate: _ClipCollate, batch_size: int) -> torch.Tensor:
    """(3, H, W) mean over every frame of the clips at `rows`, in [0, 1]."""
    total, count = None, 0
    for start in range(0, len(rows), batch_size):
        video = collate([windows[int(i)] for i in rows[start : start + batch_size]]).double()  # (B, 3, T, H, W)
        frames = video.sum((0, 2))
        total = frames if total is None else total + frames
        count += video.shape[0] * video.shape[2]
    return (total / count).float()


def constant_psnr(prediction: torch.Tensor, video: torch.Tensor) -> float:
    """Mean PSNR (dB) over (B, 3, T, H, W) clips of one (3, H, W) image predicted for every frame."""
    return mean_clip_psnr(video - prediction[None, :, None])


def mean_clip_psnr(error: torch.Tensor) -> float:
    """Mean over clips (the first dimension) of each clip's PSNR in dB, from its pixel errors in [0, 1] units."""
    mse = error.square().flatten(1).mean(1).clamp_min(1e-10)
    return float((-10.0 * torch.log10(mse)).mean())


@torch.no_grad()
def latent_statistics(
    vae: Any, windows: EnfoldWindows, rows: np.ndarray, collate: _ClipCollate, batch_size: int
) -> tuple[list[float], list[float]]:
    """Per-channel mean and std of the posterior means over the clips of `rows` (over batch, time and space)."""
    total = total_sq = None
    count = 0
    for start in range(0, len(rows), batch_size):
        video = collate([windows[int(i)] for i in rows[start : start + batch_size]])
        mu = vae.encode(video * 2.0 - 1.0).latent_dist.mode().double()  # (B, C, T, h, w)
        flat = mu.transpose(0, 1).flatten(1)
        total = flat.sum(1) if total is None else total + flat.sum(1)
        total_sq = flat.square().sum(1) if total_sq is None else total_sq + flat.square().sum(1)
        count += flat.shape[1]
    mean = total / count
    std = (total_sq / count - mean.square()).clamp_min(1e-12).sqrt()
    return mean.tolist(), std.clamp_min(1e-6).tolist()


def _split_rows(ds: LeRobotDataset, seed: int) -> tuple[np.ndarray, np.ndarray, str]:
    """Global frame rows of the training and the held-out episodes (a seeded ~5% of them, at least one)."""
    episodes = [e.index for e in ds.episodes]
    if len(episodes) < 2:
        rows = np.arange(ds.num_frames)
        return rows, rows, "training episodes"
    held = max(1, round(HOLDOUT_FRACTION * len(episodes)))
    held_out = np.random.default_rng(seed).permutation(episodes)[:held]
    is_eval = np.isin(ds.episode_of_frame, held_out)
    return np.flatnonzero(~is_eval), np.flatnonzero(is_eval), "held-out episodes"


def _lr_factor(step: int, steps: int, warmup: int) -> float:
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, steps - warmup)
    return 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def _write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n")
