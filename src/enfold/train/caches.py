"""Caches of the frozen models' outputs per dataset, computed once and reused across epochs and runs.

Latent cache: the VAE latents of every training window's clip (one window per frame, the windows `EnfoldWindows`
yields), a directory of safetensors shards plus a manifest:

    <output>/manifest.json                  what the cache was built from (see `build_latent_cache`)
    <output>/latents-00000.safetensors      key "latents": (rows, C, latent frames, h, w), rows = global frame indices

It is written to `<output>.incomplete/` and renamed to `<output>` only when complete, so an interrupted build never
leaves a cache that looks usable. `LatentCache` refuses a cache built from another dataset state, another clip
geometry or another VAE (`StaleCacheError`, naming what changed).

Text cache: `CachedTextEncoder` (one safetensors file per instruction, keyed by text and encoder identity) is the
text cache; `text_cache_encoder` returns one and `build_text_cache` fills it for every task of a dataset.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.numpy import save_file

from ..data.lerobot import LeRobotDataset
from ..data.windows import (
    ForkSafeDataLoader,
    check_dataset_fits,
    dataset_fingerprint,
    window_indices,
)
from ..io import atomic_directory, partial_path
from ..models.config import EnfoldConfig
from ..models.text_encoder import CachedTextEncoder, HFTextEncoder, build_text_encoder
from ..models.vae import VideoVAE
from ..processor import compose_canvas, fit_frames

LATENT_CACHE_FORMAT = "enfold-latent-cache-1"
MANIFEST_NAME = "manifest.json"
SHARD_NAME = "latents-{:05d}.safetensors"
LATENTS_KEY = "latents"
TEXT_DIR = "text"
_DTYPES = {"float16": (np.float16, "F16"), "float32": (np.float32, "F32")}
REBUILD_HINT = "rebuild it with `enfold cache` (or enfold.train.caches.build_latent_cache)"


class StaleCacheError(ValueError):
    """A cache built from another dataset state, clip geometry or VAE than the one it is opened for."""


# --- identities ------------------------------------------------------------------------------------------------


def vae_identity(vae: VideoVAE) -> str:
    """sha256 (first 16 hex digits) over the VAE config and every tensor of its state dict (name, dtype, shape, bytes).

    Changes with the weights, their dtype or the architecture; not with the device or the directory it was loaded from.
    """
    digest = hashlib.sha256()
    config = {k: v for k, v in dataclasses.asdict(vae.config).items() if k != "pretrained"}
    model_config = {k: v for k, v in dict(vae.model.config).items() if not k.startswith("_")}
    header = {"class": type(vae.model).__name__, "config": config, "model_config": model_config}
    digest.update(json.dumps(header, sort_keys=True, default=str).encode())
    for name, tensor in sorted(vae.state_dict(keep_vars=False).items()):
        tensor = tensor.detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}\n".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()[:16]


def clip_geometry(config: EnfoldConfig) -> dict[str, Any]:
    """Everything of a preset that decides a window's clip (and so its latents), besides the VAE."""
    return {
        "views": [dataclasses.asdict(v) for v in config.views],
        "canvas_size": list(config.canvas_size),
        "video_future_frames": config.temporal.video_future_frames,
        "video_stride": config.temporal.video_stride,
        "image_key_prefix": config.data.image_key_prefix,
        **({} if config.data.image_fit == "resize" else {"image_fit": config.data.image_fit}),
    }


def expected_latent_shape(config: EnfoldConfig) -> list[int]:
    h, w = config.canvas_size
    s = config.vae.spatial_compression
    return [config.vae.z_dim, config.latent_frames, h // s, w // s]


def _describe_views(views: list[dict[str, Any]]) -> str:
    return "[" + ", ".join(f"{v['name']} {v['height']}x{v['width']} at ({v['top']}, {v['left']})" for v in views) + "]"


def _staleness(
    manifest: dict[str, Any],
    dataset: LeRobotDataset,
    config: EnfoldConfig,
    vae_id: str | None,
    fingerprint: str | None = None,
) -> list[str]:
    """What differs between the cache's manifest and what it is opened for (empty: the cache is current)."""
    causes = []
    if manifest.get("format") != LATENT_CACHE_FORMAT:
        causes.append(f"cache format {manifest.get('format')!r} is not {LATENT_CACHE_FORMAT!r}")
        return causes
    fingerprint = fingerprint or dataset_fingerprint(dataset)
    if manifest["dataset_fingerprint"] != fingerprint:
        causes.append(
            f"the dataset at {dataset.root} changed since the cache was built from {manifest['dataset_root']} "
            f"(fingerprint {manifest['dataset_fingerprint']} != {fingerprint})"
        )
    elif manifest["num_windows"] != dataset.num_frames:
        causes.append(f"the cache holds {manifest['num_windows']} windows, the dataset has {dataset.num_frames}")
    built, now = manifest["geometry"], clip_geometry(config)
    for key in now:
        if built.get(key) != now[key]:
            if key == "views":
                causes.append(
                    f"the preset's views changed: {_describe_views(built[key])} -> {_describe_views(now[key])}"
                )
            else:
                causes.append(f"the preset's {key} changed: {built.get(key)!r} -> {now[key]!r}")
    if manifest["latent_shape"] != expected_latent_shape(config):
        causes.append(
            f"latents of shape {tuple(manifest['latent_shape'])}; preset {config.name!r} needs "
            f"{tuple(expected_latent_shape(config))} (another VAE configuration)"
        )
    if vae_id is not None and manifest["vae_identity"] != vae_id:
        causes.append(
            f"the VAE differs from the one that built the cache (identity {manifest['vae_identity']} != {vae_id})"
        )
    return causes


# --- building --------------------------------------------------------------------------------------------------


class _EpisodeFrames(torch.utils.data.Dataset):
    """Every frame of one episode per view, decoded once and resized to the preset (what FrameCache stores)."""

    def __init__(self, dataset: LeRobotDataset, config: EnfoldConfig, episodes: list) -> None:
        self.dataset, self.config, self.episodes = dataset, config, episodes

    def __len__(self) -> int:
        return len(self.episodes)

    def __getitem__(self, i: int) -> tuple[int, dict[str, np.ndarray]]:
        episode = self.episodes[i]
        frames = {}
        for view in self.config.views:
            key = self.config.data.image_key(view.name)
            decoded = self.dataset.camera_frames(key, episode.index, range(episode.length))
            frames[view.name] = fit_frames(decoded, view.height, view.width, self.config.data.image_fit)
        return i, frames


def _keep(item: Any) -> Any:
    return item


def _episodes_in_order(dataset: LeRobotDataset) -> list:
    """Episodes by first frame, which must tile the frames without gaps (the cache is indexed by global frame)."""
    episodes = sorted(dataset.episodes, key=lambda e: e.start)
    expected = 0
    for episode in episodes:
        if episode.start != expected:
            raise ValueError(f"{dataset.root}: episode {episode.index} starts at frame {episode.start}, not {expected}")
        expected += episode.length
    return episodes


def _clip_batches(
    dataset: LeRobotDataset, config: EnfoldConfig, batch_size: int, num_workers: int
) -> Iterator[tuple[int, torch.Tensor]]:
    """(first global index, uint8 clips (B, 1 + F, 3, Hc, Wc) on the canvas), windows in global frame order."""
    episodes = _episodes_in_order(dataset)
    loader = ForkSafeDataLoader(  # PyAV objects of this process stay out of the forked workers' GC
        _EpisodeFrames(dataset, config, episodes), batch_size=None, num_workers=num_workers, collate_fn=_keep
    )
    temporal = config.temporal
    pending: list[torch.Tensor] = []
    start = 0
    for i, frames in loader:
        episode = episodes[i]
        clips = np.stack(
            [
                window_indices(
                    t, episode.length, temporal.action_horizon, temporal.video_future_frames, temporal.video_stride
                ).clip
                for t in range(episode.length)
            ]
        )  # (L, 1 + F) frame indices inside the episode
        views = {name: torch.from_numpy(f).permute(0, 3, 1, 2) for name, f in frames.items()}  # (L, 3, H, W)
        for t0 in range(0, episode.length, batch_size):
            rows = torch.from_numpy(clips[t0 : t0 + batch_size])
            pending.append(compose_canvas({name: v[rows] for name, v in views.items()}, config.views))
            while sum(len(p) for p in pending) >= batch_size:
                batch = torch.cat(pending)
                yield start, batch[:batch_size]
                start += batch_size
                pending = [batch[batch_size:]] if len(batch) > batch_size else []
    if pending:
        yield start, torch.cat(pending)


@torch.no_grad()
def frame_separable_positions(vae: VideoVAE, config: EnfoldConfig, tolerance: float = 1e-4) -> list[int] | None:
    """The clip positions whose single-frame latents are exactly the clip's latent frames, or None.

    A causal VAE whose previous-frame kernels are zero and whose temporal downsampling keeps one frame per group (the
    VAE stage's inflated initialisation, kept as long as only its image phase trains it) codes a clip frame by frame:
    each latent frame is the image latent of one clip frame. Then every dataset frame is encoded once and windows
    gather their latents, about (1 + F)x cheaper than encoding every window's clip. Probed on a random clip, so any
    VAE that mixes frames (a pretrained Wan, or one trained on clips) falls back to clip encoding.
    """
    device = next(vae.parameters()).device
    frames = 1 + config.temporal.video_future_frames // config.temporal.video_stride  # the frames of a clip
    height, width = config.canvas_size
    probe = torch.rand((1, 3, frames, height, width), generator=torch.Generator().manual_seed(0)).to(device)
    clip = vae.encode(probe)[0]  # (C, T', h, w)
    single = vae.encode(probe.transpose(1, 2).flatten(0, 1).unsqueeze(2))[:, :, 0]  # (1 + F, C, h, w)
    scale = 1.0 + float(clip.abs().max())
    positions = []
    for k in range(clip.shape[1]):
        errors = (single - clip[:, k].unsqueeze(0)).flatten(1).abs().amax(1)
        best = int(errors.argmin())
        if float(errors[best]) > tolerance * scale:
            return None
        positions.append(best)
    return positions


def _latent_batches(
    dataset: LeRobotDataset,
    config: EnfoldConfig,
    vae: VideoVAE,
    batch_size: int,
    num_workers: int,
    positions: list[int] | None,
) -> Iterator[tuple[int, torch.Tensor]]:
    """(first global index, latents (B, C, T', h, w)) of the windows in global frame order."""
    device = next(vae.parameters()).device
    if positions is None:
        for start, clips in _clip_batches(dataset, config, batch_size, num_workers):
            video = (clips.to(device).float() / 255.0).transpose(1, 2)  # (B, 3, T, Hc, Wc), as Enfold encodes
            yield start, vae.encode(video).float().cpu()
        return
    temporal = config.temporal
    episodes = _episodes_in_order(dataset)
    loader = ForkSafeDataLoader(
        _EpisodeFrames(dataset, config, episodes), batch_size=None, num_workers=num_workers, collate_fn=_keep
    )
    for i, frames in loader:
        episode = episodes[i]
        views = {name: torch.from_numpy(f).permute(0, 3, 1, 2) for name, f in frames.items()}  # (L, 3, H, W)
        canvas = compose_canvas(views, config.views)  # (L, 3, Hc, Wc) uint8
        per_frame = torch.cat(
            [
                vae.encode((c.to(device).float() / 255.0).unsqueeze(2)).float().cpu()[:, :, 0]
                for c in canvas.split(batch_size)
            ]
        )  # (L, C, h, w): every frame of the episode encoded once
        clip_frames = np.stack(
            [
                window_indices(
                    t, episode.length, temporal.action_horizon, temporal.video_future_frames, temporal.video_stride
                ).clip[positions]
                for t in range(episode.length)
            ]
        )  # (L, T') the frames each window's latent frames come from
        latents = per_frame[torch.from_numpy(clip_frames)].transpose(1, 2)  # (L, C, T', h, w)
        for t0 in range(0, episode.length, batch_size):
            yield episode.start + t0, latents[t0 : t0 + batch_size]


def build_latent_cache(
    dataset: LeRobotDataset,
    config: EnfoldConfig,
    vae: VideoVAE,
    output: str | Path,
    batch_size: int = 16,
    shard_size: int = 2048,
    num_workers: int = 0,
    progress: bool = True,
    dtype: str = "float16",
) -> Path:
    """Encode every window's clip with the frozen VAE into a latent cache at `output`; returns `output`.

    An existing complete cache at `output` built from the same dataset state, geometry, VAE and dtype is reused as it
    is; any other existing `output` is refused (FileExistsError naming the difference). A `<output>.incomplete` left by
    an interrupted build is removed first.

    manifest.json: format, dataset_fingerprint, dataset_root, num_windows, latent_shape, dtype, shard_size, shards,
    geometry (views, canvas_size, video_future_frames, video_stride, image_key_prefix), vae_identity, vae_config,
    preset, max_abs_latent, cast_max_abs_error (the float16 rounding measured over the whole cache), build_seconds.
    """
    if dtype not in _DTYPES:
        raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
    if batch_size < 1 or shard_size < 1:
        raise ValueError(f"batch_size and shard_size must be positive, got {batch_size} and {shard_size}")
    check_dataset_fits(dataset, config, labelled=False)  # the clips need the cameras only (action-free video too)
    output = Path(output)
    root = dataset.root.resolve()
    if output.resolve() == root or root in output.resolve().parents:
        raise ValueError(f"{output} is inside the dataset {dataset.root}: writing there would change its fingerprint")
    fingerprint, vae_id = dataset_fingerprint(dataset), vae_identity(vae)
    if output.exists():
        return _reuse_existing(output, dataset, config, vae_id, fingerprint, dtype)

    np_dtype, _ = _DTYPES[dtype]
    shape = expected_latent_shape(config)
    positions = frame_separable_positions(vae, config)  # two encoder calls on a random clip
    began = time.perf_counter()
    # written to `<output>.incomplete` (a leftover of an interrupted build is removed first, never mixed in), fsynced
    # and renamed when complete; removed on any failure
    with atomic_directory(output) as tmp:
        from tqdm.auto import tqdm

        bar = tqdm(total=dataset.num_frames, desc="encoding clips", unit="window", disable=not progress)
        shards: list[str] = []
        buffer = np.empty((min(shard_size, dataset.num_frames), *shape), dtype=np_dtype)
        filled, max_abs, cast_error = 0, 0.0, 0.0
        with torch.no_grad():
            for start, latents in _latent_batches(dataset, config, vae, batch_size, num_workers, positions):
                if list(latents.shape[1:]) != shape:
                    raise ValueError(f"the VAE gives latents {tuple(latents.shape[1:])}, expected {tuple(shape)}")
                stored = latents.numpy().astype(np_dtype)
                if not np.isfinite(stored).all():
                    raise ValueError(f"latents at windows {start}.. are not finite in {dtype}; build with float32")
                max_abs = max(max_abs, float(latents.abs().max()))
                cast_error = max(cast_error, float(np.abs(stored.astype(np.float32) - latents.numpy()).max()))
                offset = 0
                while offset < len(stored):  # a batch may straddle two shards
                    take = min(len(stored) - offset, len(buffer) - filled)
                    buffer[filled : filled + take] = stored[offset : offset + take]
                    filled, offset = filled + take, offset + take
                    if filled == len(buffer):
                        shards.append(_write_shard(tmp, len(shards), buffer))
                        filled = 0
                        left = dataset.num_frames - len(shards) * shard_size
                        buffer = np.empty((min(shard_size, max(left, 1)), *shape), dtype=np_dtype)
                bar.update(len(stored))
        bar.close()
        if filled:
            shards.append(_write_shard(tmp, len(shards), buffer[:filled]))
        written = sum(int(_shard_header(tmp / s)[0][0]) for s in shards)
        if written != dataset.num_frames:
            raise RuntimeError(f"wrote {written} windows, the dataset has {dataset.num_frames}")
        manifest = {
            "format": LATENT_CACHE_FORMAT,
            "dataset_fingerprint": fingerprint,
            "dataset_root": str(root),
            "num_windows": dataset.num_frames,
            "latent_shape": shape,
            "dtype": dtype,
            "shard_size": shard_size,
            "shards": shards,
            "geometry": clip_geometry(config),
            "vae_identity": vae_id,
            "vae_config": dataclasses.asdict(config.vae),
            "preset": config.name,
            "max_abs_latent": max_abs,
            "cast_max_abs_error": cast_error,
            "build_seconds": round(time.perf_counter() - began, 3),
            # per-frame: a frame-separable VAE, each frame encoded once (frame_separable_positions); else per clip
            "encoding": "per-frame" if positions is not None else "per-clip",
            "separable_positions": positions,
        }
        (tmp / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2) + "\n")
    return output


def _reuse_existing(
    output: Path, dataset: LeRobotDataset, config: EnfoldConfig, vae_id: str, fingerprint: str, dtype: str
) -> Path:
    manifest_path = output / MANIFEST_NAME
    if not manifest_path.is_file():
        raise FileExistsError(f"{output} exists and is not a latent cache (no {MANIFEST_NAME}); choose another output")
    manifest = json.loads(manifest_path.read_text())
    causes = _staleness(manifest, dataset, config, vae_id, fingerprint)
    if manifest.get("dtype") != dtype:
        causes.append(f"it stores {manifest.get('dtype')}, {dtype} was asked for")
    if causes:
        raise FileExistsError(f"{output} holds a different latent cache ({'; '.join(causes)}); remove it to rebuild")
    return output


def _write_shard(directory: Path, number: int, rows: np.ndarray) -> str:
    name = SHARD_NAME.format(number)
    save_file(
        {LATENTS_KEY: np.ascontiguousarray(rows)}, str(directory / name), metadata={"format": LATENT_CACHE_FORMAT}
    )
    return name


def _shard_header(path: Path) -> tuple[list[int], str, int]:
    """(shape, safetensors dtype, byte offset of the data) of the "latents" tensor of one shard."""
    with open(path, "rb") as f:
        (length,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(length))
    info = header[LATENTS_KEY]
    return info["shape"], info["dtype"], 8 + length + info["data_offsets"][0]


# --- reading ---------------------------------------------------------------------------------------------------


class LatentCache:
    """A built latent cache, checked against the dataset, the preset and (if given) the VAE identity.

    Shards are memory-mapped lazily, per process, so the cache can be handed to forked (or spawned) DataLoader
    workers; `latents` gathers any global frame indices in any order.
    """

    def __init__(
        self, path: str | Path, dataset: LeRobotDataset, config: EnfoldConfig, vae_identity: str | None = None
    ) -> None:
        self.path = Path(path)
        manifest_path = self.path / MANIFEST_NAME
        if not manifest_path.is_file():
            partial = partial_path(self.path)
            why = f" ({partial} is an interrupted build)" if partial.exists() else ""
            raise FileNotFoundError(f"no latent cache at {self.path}{why}: build it with `enfold cache`")
        self.manifest = json.loads(manifest_path.read_text())
        causes = _staleness(self.manifest, dataset, config, vae_identity)
        if causes:
            raise StaleCacheError(f"latent cache {self.path} is stale: {'; '.join(causes)}; {REBUILD_HINT}")
        self.num_windows = int(self.manifest["num_windows"])
        self.shard_size = int(self.manifest["shard_size"])
        self.shape = tuple(self.manifest["latent_shape"])
        np_dtype, tag = _DTYPES[self.manifest["dtype"]]
        self._dtype = np_dtype
        self._layout = []  # (path, rows, offset) per shard
        for number, name in enumerate(self.manifest["shards"]):
            shard = self.path / name
            if not shard.is_file():
                raise FileNotFoundError(f"latent cache {self.path} lacks its shard {name}; {REBUILD_HINT}")
            shape, stored, offset = _shard_header(shard)
            rows = min(self.shard_size, self.num_windows - number * self.shard_size)
            if stored != tag or tuple(shape) != (rows, *self.shape):
                raise ValueError(
                    f"{shard} holds {stored} {tuple(shape)}, the manifest says {tag} {(rows, *self.shape)}; "
                    f"{REBUILD_HINT}"
                )
            self._layout.append((shard, rows, offset))
        self._maps: list[np.memmap] | None = None
        self._pid = -1

    def __len__(self) -> int:
        return self.num_windows

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_maps": None, "_pid": -1}  # maps are reopened in the process that reads

    def _shards(self) -> list[np.memmap]:
        if self._maps is None or self._pid != os.getpid():
            self._maps = [
                np.memmap(path, dtype=self._dtype, mode="r", offset=offset, shape=(rows, *self.shape))
                for path, rows, offset in self._layout
            ]
            self._pid = os.getpid()
        return self._maps

    def latents(self, indices: np.ndarray) -> torch.Tensor:
        """(K, C, latent frames, h, w) float32 latents of the windows at these global frame indices."""
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        if indices.size and (indices.min() < 0 or indices.max() >= self.num_windows):
            raise IndexError(f"latent cache {self.path} holds windows 0..{self.num_windows - 1}, asked for {indices}")
        out = np.empty((len(indices), *self.shape), dtype=np.float32)
        shards, rows = np.divmod(indices, self.shard_size)
        maps = self._shards()
        for shard in np.unique(shards):
            where = shards == shard
            out[where] = maps[shard][rows[where]]
        return torch.from_numpy(out)


# --- text ------------------------------------------------------------------------------------------------------


def text_cache_encoder(
    config: EnfoldConfig, cache_dir: str | Path, device: torch.device | str = "cpu"
) -> CachedTextEncoder:
    """The text cache: the preset's frozen text encoder behind a CachedTextEncoder at `cache_dir`.

    Features are stored per instruction text, keyed by sha256(encoder identity + text), so one cache directory can
    serve several datasets and encoders; the identity is the source, token layers and max length (not a weights hash).
    """
    return build_text_encoder(config.text, device, cache_dir)


def build_text_cache(
    dataset: LeRobotDataset,
    config: EnfoldConfig,
    output: str | Path,
    encoder: HFTextEncoder | CachedTextEncoder | None = None,
    batch_size: int = 64,
) -> Path:
    """Encode every task string of `dataset` into the text cache at `<output>/text/`; returns that directory."""
    directory = Path(output) / TEXT_DIR
    if isinstance(encoder, CachedTextEncoder):
        encoder = encoder.encoder
    cached = CachedTextEncoder(encoder or HFTextEncoder(config.text), directory)
    tasks = list(dict.fromkeys(dataset.tasks))
    for i in range(0, len(tasks), batch_size):
        cached.encode(tasks[i : i + batch_size])
    return directory


def build_caches(
    dataset: LeRobotDataset, config: EnfoldConfig, output: str | Path, batch_size: int = 16
) -> tuple[Path, Path]:
    """Both caches training reads: the frozen `config.vae`'s latents at `<output>/latents/` and the instruction
    embeddings at `<output>/text/`; returns their directories (for --latent-cache and --text-cache)."""
    latents = build_latent_cache(dataset, config, VideoVAE(config.vae), Path(output) / "latents", batch_size=batch_size)
    return latents, build_text_cache(dataset, config, output)
