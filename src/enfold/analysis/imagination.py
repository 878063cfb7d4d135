"""Imagined futures next to the real ones: the generator's samples p(y | c, e, z) for dataset windows, as images.

For each chosen window the strip shows three rows over the clip's frames (the current frame, then the strided
future): the real clip, the VAE's reconstruction of it (the best the generator could do through this VAE), and the
generator's imagined future decoded from the current frame alone. Also a GIF that plays the rows side by side, and
the per-window PSNR of imagined vs real future frames in the returned summary.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

from ..data.lerobot import LeRobotDataset
from ..data.windows import EnfoldWindows
from ..models.enfold import Enfold
from ..processor import compose_canvas

ROW_LABELS = ("real", "VAE", "imagined")


@dataclass(frozen=True)
class ImaginationSummary:
    strip: Path  # PNG
    gif: Path
    rows: list[int]  # dataset frame indices of the windows shown
    instructions: list[str]
    psnr_imagined: list[float]  # dB over the future frames, imagined vs real, per window
    psnr_vae: list[float]  # dB over the future frames, VAE reconstruction vs real


def pick_windows(dataset: LeRobotDataset, count: int, seed: int = 0) -> list[int]:
    """One window per task (as many tasks as `count` allows), early in a random episode of that task."""
    rng = np.random.default_rng(seed)
    by_task: dict[str, list[int]] = {}
    for episode in dataset.episodes:
        by_task.setdefault(dataset.task_of_frame(episode.start), []).append(episode.index)
    rows = []
    for task in list(by_task)[:count]:
        episode = dataset.episode(int(rng.choice(by_task[task])))
        rows.append(episode.start + int(rng.integers(0, max(1, episode.length // 3))))
    return rows


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    mse = (a.clamp(0, 1) - b.clamp(0, 1)).square().mean().clamp_min(1e-10)
    return float(-10.0 * torch.log10(mse))


def _to_uint8(frames: torch.Tensor) -> np.ndarray:
    """(T, 3, H, W) in [0, 1] -> (T, H, W, 3) uint8."""
    return (frames.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).numpy()


@torch.no_grad()
def imagine_windows(
    model: Enfold,
    dataset: LeRobotDataset,
    rows: Sequence[int],
    output_dir: str | Path,
    sampling_steps: int | None = None,
    seed: int = 0,
    scale: int = 2,
) -> ImaginationSummary:
    """Imagine the future of each window at `rows`; write imagination.png and imagination.gif to `output_dir`."""
    if not {"generator", "vae"} <= set(model.components):
        raise ValueError("imagining needs the full checkpoint (generator and VAE), not the control export")
    if not rows:
        raise ValueError("no windows to imagine")
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    windows = EnfoldWindows(dataset, model.config)
    samples = [windows[int(r)] for r in rows]
    real = compose_canvas(
        {k: torch.stack([s["video"][k] for s in samples]) for k in samples[0]["video"]}, model.config.views
    )  # (B, 1 + F, 3, H, W) uint8
    real = real.float().div(255.0)
    views = {k: torch.stack([s["views"][k] for s in samples]) for k in samples[0]["views"]}
    instructions = [s["instruction"] for s in samples]
    generator = torch.Generator().manual_seed(seed)
    imagined = model.imagine({"views": views}, instructions, sampling_steps, generator)  # (B, 3, 1 + F, H, W)
    imagined = imagined.transpose(1, 2).clamp(0, 1)
    clip = real.transpose(1, 2).to(model.device)  # (B, 3, 1 + F, H, W) in [0, 1], as VideoVAE takes it
    reconstructed = model.vae.decode(model.vae.encode(clip)).transpose(1, 2).cpu()
    imagined = imagined.cpu()

    psnr_imagined = [_psnr(imagined[i, 1:], real[i, 1:]) for i in range(len(rows))]
    psnr_vae = [_psnr(reconstructed[i, 1:], real[i, 1:]) for i in range(len(rows))]
    frames = [[_to_uint8(x[i]) for x in (real, reconstructed, imagined)] for i in range(len(rows))]
    strip = output_dir / "imagination.png"
    _strip_image(frames, instructions, scale).save(strip)
    gif = output_dir / "imagination.gif"
    _write_gif(frames, gif, scale)
    return ImaginationSummary(strip, gif, [int(r) for r in rows], instructions, psnr_imagined, psnr_vae)


def _strip_image(frames: list[list[np.ndarray]], instructions: list[str], scale: int) -> Image.Image:
    """Per window: a caption line, then the real / VAE / imagined rows of T frames each."""
    t, h, w, _ = frames[0][0].shape
    h, w = h * scale, w * scale
    label_w, caption_h, gap = 64, 14, 2
    block_h = caption_h + len(ROW_LABELS) * (h + gap)
    image = Image.new("RGB", (label_w + t * (w + gap), len(frames) * block_h), "white")
    draw = ImageDraw.Draw(image)
    for i, rows in enumerate(frames):
        top = i * block_h
        draw.text((2, top + 1), f"{instructions[i]}  (frame 0 = now, then the future)", fill="black")
        for r, (label, clip) in enumerate(zip(ROW_LABELS, rows, strict=True)):
            y = top + caption_h + r * (h + gap)
            draw.text((2, y + h // 2 - 5), label, fill="black")
            for k in range(t):
                tile = Image.fromarray(clip[k]).resize((w, h), Image.NEAREST)
                image.paste(tile, (label_w + k * (w + gap), y))
    return image


def _write_gif(frames: list[list[np.ndarray]], path: Path, scale: int) -> None:
    """One GIF frame per clip frame: windows stacked vertically, real | VAE | imagined side by side."""
    t = frames[0][0].shape[0]
    pictures = []
    for k in range(t):
        grid = np.concatenate([np.concatenate([row[k] for row in rows], axis=1) for rows in frames], axis=0)
        picture = Image.fromarray(grid)
        pictures.append(picture.resize((picture.width * scale, picture.height * scale), Image.NEAREST))
    pictures[0].save(path, save_all=True, append_images=pictures[1:], duration=250, loop=0)
