"""What a VAE keeps of the pixels a policy must read (a measurement, not a test).

The teacher (the generator) sees the scene only through the VAE's latents, so whatever the VAE drops, G2R cannot
teach U. For each task of a dataset this takes the first frame of every episode (the canvas the VAE codes), calls
the per-pixel median over episodes the task's static scene, and counts as *varying* the pixels where some channel
differs from it by more than --threshold (objects, goals and their markers, the arm: what an episode randomises).
It prints, per task and VAE, the reconstruction PSNR over all pixels and over the varying ones, and the share of
varying pixels still off by more than half the threshold after coding ("lost"); and it draws the first episode's
frame of each task next to each VAE's reconstruction (--figure).

    .venv/bin/python benchmarks/vae_fidelity.py --dataset runs/demo/data --vae runs/demo/vae
    .venv/bin/python benchmarks/vae_fidelity.py --dataset runs/demo/data --vae runs/demo/vae other/vae --figure f.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from enfold.analysis.metrics import psnr
from enfold.data.lerobot import LeRobotDataset
from enfold.data.windows import EnfoldWindows
from enfold.models.config import resolve_config
from enfold.models.vae import load_wan_vae
from enfold.processor import compose_canvas
from enfold.train.vae_stage import reconstruct


def first_frames(dataset: LeRobotDataset, windows: EnfoldWindows, views) -> dict[str, torch.Tensor]:
    """Task -> (episodes, 3, 1, H, W) canvases in [0, 1] of each episode's first frame."""
    rows: dict[str, list[int]] = {}
    for episode in dataset.episodes:
        row = int(np.flatnonzero(dataset.episode_of_frame == episode.index)[0])
        rows.setdefault(dataset.task_of_frame(row), []).append(row)
    frames = {}
    for task, task_rows in sorted(rows.items()):
        samples = [windows[r] for r in task_rows]
        video = {name: torch.stack([s["video"][name][:1] for s in samples]) for name in samples[0]["video"]}
        frames[task] = compose_canvas(video, views).transpose(1, 2).float().div_(255.0)
    return frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--vae", nargs="+", required=True, help="VAE directories (enfold train-vae outputs)")
    parser.add_argument("--preset", help="the preset the VAEs were trained with (default tiny)")
    parser.add_argument("--config", help="or the config file they were trained with (its views, its VAE)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="as train-vae's (vae.z_dim=16)")
    parser.add_argument("--threshold", type=float, default=0.15, help="of the [0, 1] range")
    parser.add_argument("--figure", help="PNG of each task's first frame and its reconstructions")
    args = parser.parse_args()

    config = resolve_config(args.preset, args.config, args.set)
    dataset = LeRobotDataset(args.dataset)
    frames = first_frames(dataset, EnfoldWindows(dataset, config, labelled=False), config.views)
    names = [str(Path(v)) for v in args.vae]
    rows, pictures = {name: [] for name in names}, {task: [f[0, :, 0]] for task, f in frames.items()}
    print(f"{'task':<45} {'varying':>8}  " + "  ".join(f"{'PSNR all / varying, lost':>26}" for _ in names))
    for name in names:
        vae = load_wan_vae(name, config.vae).float().eval()
        for task, x in frames.items():
            varying = ((x - x.median(0).values).abs().amax(1, keepdim=True) > args.threshold).expand_as(x)
            coded = reconstruct(vae, x, batch_size=8)
            off = (coded - x).abs() > args.threshold / 2
            lost = (off & varying).amax(1).sum() / varying[:, 0].sum().clamp_min(1)
            share = varying[:, 0].float().mean().item()
            scores = psnr(coded.numpy(), x.numpy()), psnr(coded[varying].numpy(), x[varying].numpy())
            rows[name].append((task, share, *scores, lost.item()))
            pictures[task].append(coded[0, :, 0])
    for i, task in enumerate(frames):
        cells = [f"{rows[n][i][2]:6.2f} / {rows[n][i][3]:6.2f} dB, {rows[n][i][4]:4.0%}" for n in names]
        print(f"{task[:45]:<45} {rows[names[0]][i][1]:>8.1%}  " + "  ".join(f"{c:>26}" for c in cells))
    for name in names:
        mean = np.mean([r[2:] for r in rows[name]], axis=0)
        print(f"{name}: mean over tasks {mean[0]:.2f} dB all, {mean[1]:.2f} dB varying, {mean[2]:.0%} of varying lost")
    if args.figure:
        from PIL import Image

        grid = torch.cat([torch.cat(p, dim=2) for p in pictures.values()], dim=1)  # tasks down, VAEs across
        image = (grid.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        Image.fromarray(image).resize((image.shape[1] * 3, image.shape[0] * 3), Image.NEAREST).save(args.figure)
        print(f"wrote {args.figure}: per task (rows) the first frame, then each VAE's reconstruction in --vae order")


if __name__ == "__main__":
    main()
