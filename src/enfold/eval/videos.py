"""Episode videos: every view side by side, upscaled, under a banner with the instruction and the episode's status.

Encoded with the project's `VideoEncoder` (PyAV, libx264), one mp4 per episode, one frame per observation (the
initial one, then one per executed step), at the environment's control rate so that it plays in real time.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from ..io import atomic_file

MIN_VIDEO_HEIGHT = 256  # small renders (64x64) are upscaled by a whole factor to at least this height
FONT_SIZE = 14
PADDING = 4


def episode_video_path(video_dir: str | Path, task: str, index: int, seed: int) -> Path:
    """Where the video of one episode goes: VIDEO_DIR/TASK/episode-INDEX-seed-SEED.mp4."""
    return Path(video_dir) / task / f"episode-{index:03d}-seed-{seed}.mp4"


@functools.cache
def _font() -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=FONT_SIZE)  # Pillow >= 10.1: a scalable default font
    except TypeError:  # older Pillow: the fixed bitmap font
        return ImageFont.load_default()


def _wrap(text: str, width: int, draw: ImageDraw.ImageDraw) -> list[str]:
    """Greedy word wrap to ``width`` pixels (a word longer than the line stays whole)."""
    lines, line = [], ""
    for word in text.split():
        candidate = f"{line} {word}".strip()
        if line and draw.textlength(candidate, font=_font()) > width:
            lines.append(line)
            line = word
        else:
            line = candidate
    return [*lines, line] if line else lines or [""]


def compose_frame(views: Mapping[str, np.ndarray], lines: Sequence[str], scale: int) -> np.ndarray:
    """One video frame: ``views`` (uint8 HxWx3, in order) side by side, upscaled ``scale`` times, under ``lines``."""
    strip = np.concatenate([np.asarray(v, dtype=np.uint8) for v in views.values()], axis=1)
    if scale > 1:
        strip = strip.repeat(scale, axis=0).repeat(scale, axis=1)
    line_height = FONT_SIZE + 3
    banner = PADDING * 2 + line_height * len(lines)
    height, width = strip.shape[0] + banner, strip.shape[1]
    height, width = height + height % 2, width + width % 2  # yuv420p wants even sizes
    canvas = Image.new("RGB", (width, height), (0, 0, 0))
    canvas.paste(Image.fromarray(strip), (0, banner))
    draw = ImageDraw.Draw(canvas)
    for number, line in enumerate(lines):
        draw.text((PADDING, PADDING + number * line_height), line, fill=(255, 255, 255), font=_font())
    return np.asarray(canvas)


def write_episode_video(
    path: str | Path,
    frames: Sequence[Mapping[str, np.ndarray]],
    instruction: str,
    title: str,
    success: bool,
    fps: int,
) -> Path:
    """Encode one episode's observations to ``path`` (atomically: a crash never leaves a truncated mp4 behind).

    The banner shows the instruction (wrapped), then ``title``, the step and, from the last frame of a successful
    episode, "success".
    """
    from ..data.video import VideoEncoder

    if not frames:
        raise ValueError(f"{path}: an episode video needs at least one frame")
    height = next(iter(frames[0].values())).shape[0]
    scale = max(1, math.ceil(MIN_VIDEO_HEIGHT / height))
    width = sum(v.shape[1] for v in frames[0].values()) * scale
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    wrapped = _wrap(instruction, width - 2 * PADDING, measure)
    last = len(frames) - 1
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    encoder = None
    with atomic_file(path) as partial:  # `.{stem}.{pid}.partial.mp4`, removed if encoding fails
        try:
            for step, views in enumerate(frames):
                status = "success" if success and step == last else ("failed" if step == last else "")
                image = compose_frame(views, [*wrapped, f"{title}  step {step}/{last}  {status}".rstrip()], scale)
                if encoder is None:
                    encoder = VideoEncoder(partial, fps, image.shape[0], image.shape[1], crf=23, gop=max(1, fps))
                encoder.write(image[None])
            encoder.close()
            encoder = None
        finally:
            if encoder is not None:
                encoder.container.close()
    return path
