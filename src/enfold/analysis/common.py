"""What the analyses share: loading a checkpoint for what an analysis runs (naming what it lacks), the fixed clip
sets (by episode and frame), reading a clip at the preset's resolution and stride, pooled features, and figures."""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open

from ..data.lerobot import DatasetError, LeRobotDataset
from ..data.windows import window_indices
from ..models.config import EnfoldConfig
from ..models.enfold import CONFIG_NAME, WEIGHTS_NAME, Enfold
from ..processor import compose_canvas, fit_frames

NEUTRAL_PROMPT = "A robot arm operating on a tabletop."  # Appendix C: no task identity in the language
ILLUMINATION = {"orig": 1.0, "dark": 1.45, "bright": 0.70}  # x, x^1.45, x^0.70, clipped to [0, 1]


class AnalysisError(ValueError):
    """An analysis asked of a checkpoint or a dataset that lacks what it needs; the message names it."""


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint directory (config.json + model.safetensors), or a run directory: its latest checkpoint."""
    path = Path(path)
    if (path / WEIGHTS_NAME).is_file():
        return path
    steps = sorted((path / "checkpoints").glob("step-*")) if path.is_dir() else []
    steps = [s for s in steps if (s / WEIGHTS_NAME).is_file()]
    if steps:
        return steps[-1]
    raise AnalysisError(f"{path} is neither an Enfold checkpoint ({WEIGHTS_NAME}) nor a run with checkpoints/step-*")


def saved_components(checkpoint: Path) -> list[str]:
    with safe_open(checkpoint / WEIGHTS_NAME, framework="pt", device="cpu") as f:
        return json.loads((f.metadata() or {}).get("components", "[]"))


def load_model(checkpoint: str | Path, needs: Iterable[str] = (), what: str = "this analysis", text_encoder=None):
    """The checkpoint's model with every component it holds that `needs` asks for (encoder and action head always);
    an AnalysisError naming the missing part if it lacks one."""
    checkpoint = resolve_checkpoint(checkpoint)
    config = EnfoldConfig.load(checkpoint / CONFIG_NAME)
    saved = saved_components(checkpoint)
    missing = [c for c in needs if c not in saved]
    if missing:
        why = (
            f"variant {config.loss.variant!r} trains no generator"
            if not config.uses_generator
            else "it is a control export (encoder and action head only)"
        )
        raise AnalysisError(
            f"{checkpoint} has no {' or '.join(missing)} ({why}; it holds {saved}): {what} needs "
            f"{', '.join(needs)} — pass a full checkpoint (RUN/checkpoints/step-N) of a run that trains the generator"
        )
    components = [c for c in saved if c in ("encoder", "action_head", *needs)]
    model = Enfold.from_pretrained(checkpoint, components=components, text_encoder=text_encoder)
    return model, checkpoint


def generator_blocks(model: Enfold, blocks: Sequence[int] | None) -> list[int]:
    """The generator blocks asked for (all by default), refusing an index the checkpoint does not have."""
    count = len(model.generator.transformer.transformer_blocks)
    if blocks is None:
        return list(range(count))
    unknown = [b for b in blocks if not 0 <= b < count]
    if unknown:
        raise AnalysisError(
            f"unknown generator block index {unknown}: this checkpoint's generator has {count} blocks (0-{count - 1})"
        )
    return sorted(set(blocks))


# --- clip sets --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Clip:
    episode: int
    frame: int  # the current frame, within the episode
    task: str
    real_future_frames: int  # future frames inside the episode (the rest repeat its last frame, as training does)


def clip_span(config: EnfoldConfig) -> tuple[int, int]:
    """(future frames of a clip, their stride) in dataset frames, as the preset's generator sees them."""
    stride = config.temporal.video_stride
    return config.temporal.video_future_frames // stride, stride


def choose_clips(
    dataset: LeRobotDataset, config: EnfoldConfig, count: int, seed: int = 0, full_clips: bool = False
) -> list[Clip]:
    """`count` clips drawn with `seed`: distinct episodes first (all of them before any repeats), the current frame
    uniform over the starts whose clip stays inside the episode (frame 0 where none does; `full_clips` keeps only
    the episodes long enough for the whole clip)."""
    future, stride = clip_span(config)
    span = future * stride
    episodes = [e for e in dataset.episodes if e.length > stride]
    if full_clips:
        episodes = [e for e in episodes if e.length > span]
    if not episodes:
        longest = max((e.length for e in dataset.episodes), default=0)
        need = span + 1 if full_clips else stride + 1
        raise AnalysisError(
            f"{dataset.root}: too short for the clip: preset {config.name!r} reads the current frame and {future} "
            f"future frames at stride {stride}, so an episode needs at least {need} frames"
            f"{' for a whole clip' if full_clips else ' for one real future frame'}; the longest has {longest}"
        )
    if count < 1:
        raise AnalysisError(f"the clip count must be positive, got {count}")
    rng = np.random.default_rng(seed)
    order: list = []
    while len(order) < count:
        order += [episodes[i] for i in rng.permutation(len(episodes))]
    clips = []
    for episode in order[:count]:
        frame = int(rng.integers(0, max(0, episode.length - 1 - span) + 1))
        real = min(future, (episode.length - 1 - frame) // stride)
        clips.append(Clip(episode.index, frame, dataset.task_of_frame(episode.start), real))
    return clips


def save_clips(path: Path, dataset: LeRobotDataset, config: EnfoldConfig, clips: Sequence[Clip], seed: int) -> None:
    future, stride = clip_span(config)
    record = {
        "dataset": str(dataset.root),
        "seed": seed,
        "future_frames": future,
        "stride": stride,
        "clips": [asdict(c) for c in clips],
    }
    path.write_text(json.dumps(record, indent=1) + "\n")


def load_clips(path: str | Path, dataset: LeRobotDataset, config: EnfoldConfig) -> list[Clip]:
    """A clip set another run wrote (its clips.json, or the results JSON holding one), checked against the dataset."""
    record = json.loads(Path(path).read_text())
    record = record.get("clip_set", record)
    future, stride = clip_span(config)
    if (record.get("future_frames"), record.get("stride")) != (future, stride):
        raise AnalysisError(
            f"{path}: clips of {record.get('future_frames')} future frames at stride {record.get('stride')}; "
            f"preset {config.name!r} reads {future} at stride {stride}"
        )
    clips = []
    for c in record["clips"]:
        try:
            episode = dataset.episode(int(c["episode"]))
        except KeyError:
            raise AnalysisError(f"{path}: episode {c['episode']} is not in {dataset.root}") from None
        if not 0 <= int(c["frame"]) < episode.length:
            raise AnalysisError(f"{path}: frame {c['frame']} is past episode {episode.index}'s {episode.length}")
        clips.append(Clip(int(c["episode"]), int(c["frame"]), c["task"], int(c["real_future_frames"])))
    return clips


def read_clip(dataset: LeRobotDataset, config: EnfoldConfig, episode_index: int, frame: int, future: bool = True):
    """The canvas clip (1 + F, 3, H, W) float in [0, 1] (or the current frame alone, (1, 3, H, W)), views tiled as the
    preset lays them out; frames past the episode end repeat its last frame."""
    episode = dataset.episode(episode_index)
    idx = window_indices(frame, episode.length, 1, config.temporal.video_future_frames, config.temporal.video_stride)
    frames = idx.clip if future else idx.clip[:1]
    views = {}
    for view in config.views:
        key = config.data.image_key(view.name)
        if key not in dataset.features:
            raise DatasetError(f"{dataset.root}: preset {config.name!r} reads camera {key!r} that the dataset lacks")
        decoded = dataset.camera_frames(key, episode_index, frames)
        clip = fit_frames(decoded, view.height, view.width, config.data.image_fit)
        views[view.name] = torch.from_numpy(np.ascontiguousarray(clip)).permute(0, 3, 1, 2).float() / 255.0
    return compose_canvas(views, config.views)


def split_canvas(canvas: torch.Tensor, config: EnfoldConfig) -> dict[str, torch.Tensor]:
    """The per-view images of a canvas (..., 3, H, W)."""
    return {v.name: canvas[..., v.top : v.top + v.height, v.left : v.left + v.width] for v in config.views}


def illuminate(x: torch.Tensor, variant: str) -> torch.Tensor:
    """Appendix C's illumination variants: x^gamma clipped to [0, 1]."""
    return x.clamp(0, 1).pow(ILLUMINATION[variant]).clamp(0, 1)


def batches(items: Sequence, size: int) -> list[Sequence]:
    return [items[i : i + size] for i in range(0, len(items), size)]


def save_json(path: Path, record: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2) + "\n")
    return path


def plt():
    """matplotlib's pyplot on the Agg backend (files only)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot

    return pyplot
