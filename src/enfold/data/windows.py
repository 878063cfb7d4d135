"""Enfold training windows over a LeRobot dataset.

One window at frame t of an episode: the current frame of every view, the instruction, the state at t (with
`temporal.state_history` K > 1: the states at t - (K-1) r, ..., t - r, t, r = replan_steps, clamped to the episode's
first frame, concatenated oldest first: what `ControlPolicy` gives the action head at control time), the action
chunk a[t : t + H] (indices past the episode end repeat its last action and are flagged in `action_is_pad`), and the
generator's clip [t, t + s, ..., t + F*s] (F = future frames / stride; past the end the last frame repeats). Over a
latent cache a window holds the clip's VAE latents instead and decodes only frame t.

A dataset read as action-free video (`labelled=False`: LeRobot datasets without an action feature, or labelled ones
used as video only) gives windows whose action chunk is all padding and flagged unlabelled: they train G2R and R2G,
and the action loss does not see them. `MixedOrder` draws every batch from both kinds at a fixed ratio.
"""

from __future__ import annotations

import gc
import hashlib
import json
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from ..io import atomic_file
from ..models.config import EnfoldConfig
from ..models.enfold import EnfoldBatch
from ..processor import Processor, fit_frames
from .lerobot import DatasetError, LeRobotDataset
from .stats import Normalizer


@dataclass(frozen=True)
class WindowIndices:
    """Frame indices of one window inside its episode."""

    actions: np.ndarray  # (H,) clamped to the episode
    action_is_pad: np.ndarray  # (H,) bool
    clip: np.ndarray  # (1 + F,) current frame first, clamped to the episode
    states: np.ndarray  # (K,) the state history, oldest first, the current frame last, clamped to frame 0


def window_indices(
    t: int,
    episode_length: int,
    action_horizon: int,
    future_frames: int,
    stride: int,
    state_history: int = 1,
    history_stride: int = 1,
) -> WindowIndices:
    steps = t + np.arange(action_horizon)
    clip = t + stride * np.arange(1 + future_frames // stride)
    states = np.maximum(t - history_stride * np.arange(state_history - 1, -1, -1), 0)
    last = episode_length - 1
    return WindowIndices(np.minimum(steps, last), steps > last, np.minimum(clip, last), states)


def check_dataset_fits(dataset: LeRobotDataset, config: EnfoldConfig, labelled: bool = True) -> None:
    """Clear errors for a dataset that lacks what the preset reads, or has other dimensions (an unlabelled one, read
    as video only, needs the cameras alone)."""
    data = config.data
    needed = {data.state_key: config.action_head.state_dim, data.action_key: config.action_head.action_dim}
    if not labelled:
        needed = {}
    for view in config.view_names:
        needed[data.image_key(view)] = None
    missing = [k for k in needed if k not in dataset.features]
    if missing:
        raise DatasetError(
            f"{dataset.root}: config {config.name!r} needs features {missing} that the dataset lacks "
            f"(it has {sorted(k for k in dataset.features if k not in ('index', 'timestamp'))})"
        )
    for key, dim in needed.items():
        feature = dataset.features[key]
        if dim is not None and list(feature["shape"]) != [dim]:
            raise DatasetError(
                f"{dataset.root}: feature {key!r} has shape {feature['shape']}; preset {config.name!r} expects [{dim}]"
            )
        if dim is None and feature["dtype"] not in ("video", "image"):
            raise DatasetError(f"{dataset.root}: feature {key!r} is {feature['dtype']!r}, not a camera")
    if data.fps is not None and dataset.fps != data.fps:
        raise DatasetError(
            f"{dataset.root}: {dataset.fps} fps; config {config.name!r} is for data.fps {data.fps} (its horizons and "
            "strides count frames): write a config for this dataset (enfold config init) or set data.fps"
        )
    if dataset.num_frames == 0:
        raise DatasetError(f"{dataset.root}: the dataset has no frames")


def normalizer_from_datasets(datasets: Sequence[LeRobotDataset], config: EnfoldConfig) -> Normalizer:
    """One normalization for several datasets trained together: their state/action stats combined as LeRobot
    aggregates episodes (exact count-weighted mean/std, min of mins, max of maxes, count-weighted quantiles)."""
    if len(datasets) == 1:
        return normalizer_from_dataset(datasets[0], config)
    from .stats import aggregate_stats, feature_stats

    keys = (config.data.state_key, config.data.action_key)
    combined = {}
    for key in keys:
        parts = []
        for dataset in datasets:
            stats = dataset.stats.get(key) or feature_stats(dataset.columns[key])
            if "count" not in stats:
                stats = {**stats, "count": np.array([dataset.num_frames])}
            parts.append(stats)
        combined[key] = aggregate_stats(parts)
    return Normalizer.from_dataset_stats(combined, keys, config.data.normalization)


def normalizer_from_dataset(dataset: LeRobotDataset, config: EnfoldConfig) -> Normalizer:
    keys = (config.data.state_key, config.data.action_key)
    if all(k in dataset.stats for k in keys):
        return Normalizer.from_dataset_stats(dataset.stats, keys, config.data.normalization)
    from .stats import feature_stats

    return Normalizer.from_dataset_stats(
        {k: feature_stats(dataset.columns[k]) for k in keys}, keys, config.data.normalization
    )


class FrameCache:
    """Every camera frame decoded once, at the training resolution, into uint8 memory maps (for small datasets)."""

    def __init__(self, dataset: LeRobotDataset, config: EnfoldConfig, cache_dir: str | Path) -> None:
        self.dir = Path(cache_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.arrays: dict[str, np.ndarray] = {}
        fingerprint = dataset_fingerprint(dataset)
        for view in config.views:
            key = config.data.image_key(view.name)
            fit = config.data.image_fit
            name = f"{key}-{view.height}x{view.width}{'' if fit == 'resize' else '-' + fit}-{fingerprint}.u8"
            path = self.dir / name
            shape = (dataset.num_frames, view.height, view.width, 3)
            if not path.exists():
                self._build(dataset, key, view.height, view.width, fit, path, shape)
            self.arrays[key] = np.memmap(path, dtype=np.uint8, mode="r", shape=shape)

    @staticmethod
    def _build(dataset: LeRobotDataset, key: str, height: int, width: int, fit: str, path: Path, shape: tuple) -> None:
        from tqdm.auto import tqdm

        with atomic_file(path) as tmp:
            array = np.memmap(tmp, dtype=np.uint8, mode="w+", shape=shape)
            for episode in tqdm(dataset.episodes, desc=f"caching {key}", unit="episode", leave=False):
                frames = dataset.camera_frames(key, episode.index, range(episode.length))
                array[episode.start : episode.start + episode.length] = fit_frames(frames, height, width, fit)
            array.flush()
            del array

    def frames(self, key: str, global_indices: np.ndarray) -> np.ndarray:
        return np.asarray(self.arrays[key][global_indices])


def dataset_fingerprint(dataset: LeRobotDataset) -> str:
    """Changes whenever the dataset's metadata or any of its files change (size or modification time)."""
    digest = hashlib.sha256(json.dumps(dataset.info, sort_keys=True).encode())
    for path in sorted(p for p in dataset.root.rglob("*") if p.is_file()):
        stat = path.stat()
        digest.update(f"{path.relative_to(dataset.root)}:{stat.st_size}:{stat.st_mtime_ns}".encode())
    return digest.hexdigest()[:16]


class LatentSource(Protocol):
    """Precomputed VAE latents of every window's clip, by global frame index (`enfold.train.caches.LatentCache`)."""

    def latents(self, indices: np.ndarray) -> torch.Tensor: ...  # (K, C, latent frames, h, w)


class EnfoldWindows(torch.utils.data.Dataset):
    """A map-style dataset of training windows, one per frame (every frame can start a window)."""

    def __init__(
        self,
        dataset: LeRobotDataset,
        config: EnfoldConfig,
        normalizer: Normalizer | None = None,
        frame_cache: FrameCache | None = None,
        latent_cache: LatentSource | None = None,
        labelled: bool = True,
    ) -> None:
        check_dataset_fits(dataset, config, labelled)
        read = {config.data.image_key(view.name) for view in config.views}
        unread = [key for key in dataset.camera_keys if key not in read]
        if unread:  # e.g. a collection with a third camera trained with a two-view preset
            warnings.warn(
                f"{dataset.root}: camera features {unread} are not views of config {config.name!r}, so nothing reads "
                f"them; `enfold config init --dataset {dataset.root}` writes a config with every camera",
                stacklevel=2,
            )
        self.dataset, self.config, self.labelled = dataset, config, labelled
        self.frame_cache = frame_cache
        self.latent_cache = latent_cache  # given: samples carry the VAE latents of their clip, never the clip itself
        cached = getattr(latent_cache, "num_windows", None)
        if cached is not None and cached != dataset.num_frames:
            raise DatasetError(
                f"{dataset.root}: the latent cache holds {cached} windows, the dataset {dataset.num_frames}"
            )
        if labelled:
            self.normalizer = normalizer or normalizer_from_dataset(dataset, config)
            processor = Processor(config, self.normalizer)  # the state as ControlPolicy will normalize it
            self.state = processor.normalize_state(dataset.columns[config.data.state_key])
            self.actions = processor.normalize_actions(dataset.columns[config.data.action_key])
        else:  # video only: the action head's inputs are placeholders that the masked action loss never reads
            heads, self.normalizer = config.action_head, None
            self.state = np.zeros((dataset.num_frames, heads.state_dim), np.float32)
            self.actions = np.zeros((dataset.num_frames, heads.action_dim), np.float32)

    def __len__(self) -> int:
        return self.dataset.num_frames

    def __getitem__(self, index: int) -> dict:
        ds, cfg = self.dataset, self.config
        episode = ds.episode(int(ds.episode_of_frame[index]))
        t = int(ds.frame_in_episode[index])
        tc = cfg.temporal
        idx = window_indices(
            t, episode.length, tc.action_horizon, tc.video_future_frames, tc.video_stride, tc.state_history,
            tc.replan_steps,
        )  # fmt: skip
        # frame t only when latents are cached or the objective reads no future (action-only)
        frames = idx.clip if self.latent_cache is None and _reads_future_clip(cfg) else idx.clip[:1]
        views, video = {}, {}
        for view in cfg.views:
            key = cfg.data.image_key(view.name)
            if self.frame_cache is not None:
                clip = self.frame_cache.frames(key, episode.start + frames)
            else:
                decoded = ds.camera_frames(key, episode.index, frames)
                clip = fit_frames(decoded, view.height, view.width, cfg.data.image_fit)
            clip = torch.from_numpy(np.ascontiguousarray(clip)).permute(0, 3, 1, 2)  # (len(frames), 3, H, W) uint8
            views[view.name], video[view.name] = clip[0], clip
        if self.latent_cache is not None:
            clip_input = {"video_latents": self.latent_cache.latents(np.array([index]))[0]}  # (C, T, h, w)
        elif _reads_future_clip(cfg):
            clip_input = {"video": video}
        else:
            clip_input = {}
        return {
            "views": views,
            **clip_input,
            "state": torch.from_numpy(self.state[episode.start + idx.states].reshape(-1)),
            "actions": torch.from_numpy(self.actions[episode.start + idx.actions]),
            "action_is_pad": torch.from_numpy(idx.action_is_pad | (not self.labelled)),
            "action_labelled": self.labelled,
            "instruction": ds.task_of_frame(index),
            "index": index,
        }


def _reads_future_clip(config: EnfoldConfig) -> bool:
    """Whether training reads the future clip: the generator's variants and future-pixels do, action-only does not."""
    return config.uses_generator or config.loss.variant == "future-pixels"


def collate_windows(samples: Sequence[dict]) -> EnfoldBatch:
    views = {k: torch.stack([s["views"][k] for s in samples]) for k in samples[0]["views"]}
    if "video_latents" in samples[0]:  # windows over a latent cache
        video, video_latents = None, torch.stack([s["video_latents"] for s in samples])
    elif "video" not in samples[0]:  # an objective without the future (action-only)
        video = video_latents = None
    else:
        video, video_latents = {k: torch.stack([s["video"][k] for s in samples]) for k in samples[0]["video"]}, None
    return EnfoldBatch(
        views=views,
        video=video,
        video_latents=video_latents,
        state=torch.stack([s["state"] for s in samples]),
        actions=torch.stack([s["actions"] for s in samples]),
        action_is_pad=torch.stack([s["action_is_pad"] for s in samples]),
        action_labelled=torch.tensor([s.get("action_labelled", True) for s in samples]),
        instruction=[s["instruction"] for s in samples],
    )


class ForkSafeDataLoader(torch.utils.data.DataLoader):
    """A DataLoader whose forked workers never run the garbage collector over objects inherited from the parent.

    A PyAV container that was garbage in the parent when the workers forked would otherwise be freed by the child's
    cyclic GC, and freeing FFmpeg state that belongs to the parent can deadlock the worker (seen as a rare hang).
    Collecting in the parent and freezing what is left right before the fork (Python's documented gc.freeze recipe)
    puts every inherited object out of the children's collector's reach.
    """

    def __iter__(self):  # type: ignore[override]
        forks = self.num_workers > 0 and not (self.persistent_workers and self._iterator is not None)
        if not forks:
            return super().__iter__()
        gc.collect()
        gc.freeze()
        try:
            return super().__iter__()  # starts (forks) the workers
        finally:
            gc.unfreeze()


class MixedOrder(torch.utils.data.Sampler[list[int]]):
    """Batches of a labelled dataset's windows (indices [0, labelled)) mixed with action-free video windows (indices
    [labelled, labelled + video)): each batch holds `labelled_per_batch` windows of this rank's share of the
    labelled epoch (`EpochOrder`, which sets the epoch's length) and `video_per_batch` video windows drawn uniformly
    by a generator seeded by (seed, epoch, batch, rank), so a resumed run draws what an uninterrupted one would."""

    def __init__(
        self,
        labelled_order: torch.utils.data.Sampler[int],
        labelled: int,
        video: int,
        labelled_per_batch: int,
        video_per_batch: int,
        seed: int,
        epoch: int,
        rank: int,
        skip_batches: int,
    ) -> None:
        self.order, self.labelled, self.video = labelled_order, labelled, video
        self.per_batch, self.video_per_batch = labelled_per_batch, video_per_batch
        self.seed, self.epoch, self.rank, self.skip = seed, epoch, rank, skip_batches

    def __iter__(self):
        order = list(self.order)
        for b in range(len(self)):
            draw = torch.Generator().manual_seed(
                ((self.seed * 7919 + self.epoch) * 1_000_003 + self.skip + b) * 64 + self.rank
            )
            video = self.labelled + torch.randint(self.video, (self.video_per_batch,), generator=draw)
            yield order[b * self.per_batch : (b + 1) * self.per_batch] + video.tolist()

    def __len__(self) -> int:
        return len(self.order) // self.per_batch


def windows_loader(
    windows: torch.utils.data.Dataset,
    batch_size: int,
    sampler: torch.utils.data.Sampler | None = None,
    shuffle: bool = False,
    num_workers: int = 0,
    drop_last: bool = False,
    generator: torch.Generator | None = None,
    batch_sampler: torch.utils.data.Sampler[list[int]] | None = None,
) -> torch.utils.data.DataLoader:
    """A DataLoader of EnfoldBatch (`batch_sampler` given: its batches, batch_size ignored). With workers, tensors
    cross processes by shared-memory file name: the default file-descriptor passing can hang a forked worker's reply
    (seen here under load), the file-system strategy can't."""
    if num_workers > 0:
        torch.multiprocessing.set_sharing_strategy("file_system")
    if batch_sampler is not None:
        return ForkSafeDataLoader(windows, batch_sampler=batch_sampler, num_workers=num_workers,
                                  collate_fn=collate_windows, persistent_workers=False)  # fmt: skip
    return ForkSafeDataLoader(
        windows,
        batch_size=batch_size,
        sampler=sampler,
        shuffle=shuffle,
        num_workers=num_workers,
        drop_last=drop_last,
        generator=generator,
        collate_fn=collate_windows,
        persistent_workers=False,
    )
