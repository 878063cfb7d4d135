"""LeRobot v2.0 / v2.1 -> LeRobot v3.0, without the `lerobot` package (whose converter needs Python >= 3.12).

Source (v2.x, one file per episode)::

    meta/info.json              codebase_version "v2.0"/"v2.1", fps, features, data_path/video_path templates
    meta/episodes.jsonl         {"episode_index", "tasks": [...], "length"} per line
    meta/tasks.jsonl            {"task_index", "task"} per line
    meta/episodes_stats.jsonl   v2.1: {"episode_index", "stats": {feature: {min, max, mean, std, count}}} per line
    meta/stats.json             v2.0: the dataset's stats
    data/chunk-XXX/episode_XXXXXX.parquet
    videos/chunk-XXX/<video_key>/episode_XXXXXX.mp4

Destination: the v3.0 layout of `enfold.data.lerobot` (many episodes per data and video file, episode metadata in
parquet, tasks.parquet, stats.json), the same one `lerobot`'s own v2.1 -> v3.0 converter writes.

* Rows keep every column and value, timestamps included; only `episode_index` and `index` are renumbered 0..E-1 and
  0..N-1 in episode order (v3 readers locate frames by them; a v2 source with removed episodes has gaps).
* Videos, per camera: **remuxed** (the per-episode mp4 packets copied one after another into chunked files, no
  decoding, so the decoded frames are bit-identical) when every episode's file has the same codec, resolution, pixel
  format, frame rate, time base and codec extradata (the parameters a decoder is set up with once per file); else,
  or with `reencode=True`, **re-encoded** (frames decoded at the episode's timestamps and encoded again with the
  writer's codec settings, lossy). Each episode's video offset in its file is the sum of the durations before it, as
  `from_timestamp`/`to_timestamp`, so `from_timestamp + timestamp` finds the frame it found in the source.
* Stats: numeric features recomputed from the rows (so they carry q01/q99, which v2 stats lack and quantile
  normalization needs); cameras keep the source's per-episode stats (v2.1), or the dataset's (v2.0).
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm.auto import tqdm

from .lerobot import (
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_FEATURES,
    INFO_PATH,
    STATS_PATH,
    VIDEO_PATH,
    DatasetError,
    _numpy_column,
    _read_json,
    _read_parquet,
    dataset_directory,
    flat_stats,
    write_meta,
)
from .stats import aggregate_stats, feature_stats, image_stats, stats_from_json
from .video import (
    DEFAULT_CRF,
    DEFAULT_PIX_FMT,
    DEFAULT_VCODEC,
    VideoDecodeError,
    VideoEncoder,
    VideoReader,
    check_video_settings,
    codec_tag,
)

SOURCE_VERSIONS = ("v2.0", "v2.1")
EPISODES_JSONL = "meta/episodes.jsonl"
TASKS_JSONL = "meta/tasks.jsonl"
EPISODES_STATS_JSONL = "meta/episodes_stats.jsonl"
REQUIRED_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
UNSTATED_DTYPES = ("video", "image", "string")  # features without numeric stats


# --- the source ---------------------------------------------------------------------------------------------------


@dataclass
class SourceDataset:
    """A LeRobot v2.0/v2.1 dataset's metadata, read and checked before anything is written."""

    root: Path
    info: dict[str, Any]
    episodes: list[dict[str, Any]]  # episodes.jsonl rows by episode_index
    tasks: dict[str, int]  # task text -> task_index
    episode_stats: dict[int, dict[str, dict[str, np.ndarray]]] | None  # v2.1
    stats: dict[str, dict[str, np.ndarray]]  # stats.json, if any

    @property
    def version(self) -> str:
        return self.info["codebase_version"]

    @property
    def fps(self) -> int:
        return round(float(self.info["fps"]))

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.info["features"].items() if f.get("dtype") == "video"]

    def _chunk(self, episode_index: int) -> int:
        return episode_index // int(self.info.get("chunks_size", 1000))

    def data_path(self, episode_index: int) -> Path:
        template = self.info["data_path"]
        return self.root / template.format(episode_chunk=self._chunk(episode_index), episode_index=episode_index)

    def video_path(self, episode_index: int, key: str) -> Path:
        template = self.info["video_path"]
        return self.root / template.format(
            episode_chunk=self._chunk(episode_index), episode_index=episode_index, video_key=key
        )


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise DatasetError(f"{path} is missing")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as err:
            raise DatasetError(f"{path}:{number}: not valid JSON ({err})") from err
    return rows


def read_source(root: str | Path) -> SourceDataset:
    """Read a v2.0/v2.1 dataset's metadata; every error names the file it comes from."""
    root = Path(root)
    info = _read_json(root / INFO_PATH)
    version = info.get("codebase_version")
    if version not in SOURCE_VERSIONS:
        raise DatasetError(f"{root / INFO_PATH}: codebase_version {version!r}; this converter reads {SOURCE_VERSIONS}")
    for key in ("fps", "features", "data_path"):
        if key not in info:
            raise DatasetError(f"{root / INFO_PATH}: missing {key!r}")
    episodes = sorted(_read_jsonl(root / EPISODES_JSONL), key=lambda row: row["episode_index"])
    for row in episodes:
        if not {"episode_index", "length"} <= set(row):
            raise DatasetError(f"{root / EPISODES_JSONL}: a row lacks episode_index or length: {row}")
    if not episodes:
        raise DatasetError(f"{root / EPISODES_JSONL}: no episodes")
    tasks = {row["task"]: int(row["task_index"]) for row in _read_jsonl(root / TASKS_JSONL)}
    episode_stats = None
    if (root / EPISODES_STATS_JSONL).is_file():
        episode_stats = {
            int(row["episode_index"]): stats_from_json(row["stats"]) for row in _read_jsonl(root / EPISODES_STATS_JSONL)
        }
    stats = stats_from_json(_read_json(root / STATS_PATH)) if (root / STATS_PATH).is_file() else {}
    if any(f.get("dtype") == "video" for f in info["features"].values()) and "video_path" not in info:
        raise DatasetError(f"{root / INFO_PATH}: video features but no 'video_path'")
    return SourceDataset(root, info, episodes, dict(sorted(tasks.items(), key=lambda t: t[1])), episode_stats, stats)


# --- data ---------------------------------------------------------------------------------------------------------


class _DataFiles:
    """v3 data parquet files of one schema, a new file once the current one reaches `size_mb`."""

    def __init__(self, root: Path, size_mb: int, chunks_size: int) -> None:
        self.root, self.size_mb, self.chunks_size = root, size_mb, chunks_size
        self.counter, self.writer, self.path, self.schema = 0, None, None, None

    def append(self, table: pa.Table, where: Path) -> tuple[int, int]:
        if self.schema is None:
            self.schema = table.schema
        try:
            table = table.select(self.schema.names).cast(self.schema)
        except (pa.ArrowException, KeyError, ValueError) as err:
            raise DatasetError(f"{where}: columns differ from the first episode's ({err})") from err
        if self.writer is not None and self.path.stat().st_size / 2**20 >= self.size_mb:
            self.writer.close()
            self.writer, self.counter = None, self.counter + 1
        chunk, file = divmod(self.counter, self.chunks_size)
        if self.writer is None:
            self.path = self.root / DATA_PATH.format(chunk_index=chunk, file_index=file)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(self.path, self.schema)
        self.writer.write_table(table)
        return chunk, file

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def _numeric_keys(source: SourceDataset) -> list[str]:
    features = {**source.info["features"], **DEFAULT_FEATURES}
    return [k for k, f in features.items() if f.get("dtype") not in UNSTATED_DTYPES]


def _renumbered(table: pa.Table, episode_index: int, start: int, where: Path) -> pa.Table:
    missing = [c for c in REQUIRED_COLUMNS if c not in table.column_names]
    if missing:
        raise DatasetError(f"{where}: missing columns {missing}")
    n = table.num_rows
    for name, values in (("episode_index", np.full(n, episode_index)), ("index", np.arange(start, start + n))):
        position = table.column_names.index(name)
        table = table.set_column(position, name, pa.array(values.astype(np.int64)))
    return table


def convert_data(source: SourceDataset, root: Path, size_mb: int) -> list[dict[str, Any]]:
    """Copy every episode's rows into v3 data files; per episode: its data location, row range and numeric stats."""
    files = _DataFiles(root, size_mb, int(source.info.get("chunks_size", 1000)))
    numeric = _numeric_keys(source)
    rows, start = [], 0
    try:
        for new_index, episode in enumerate(tqdm(source.episodes, desc="LeRobot v2 data", unit="episode")):
            path = source.data_path(episode["episode_index"])
            table = _read_parquet(path)
            if table.num_rows != episode["length"]:
                raise DatasetError(f"{path}: {table.num_rows} rows, {EPISODES_JSONL} says {episode['length']}")
            table = _renumbered(table, new_index, start, path)
            chunk, file = files.append(table, path)
            stats = {k: feature_stats(_numpy_column(table.column(k))) for k in numeric if k in table.column_names}
            rows.append(
                {
                    "data/chunk_index": chunk,
                    "data/file_index": file,
                    "dataset_from_index": start,
                    "dataset_to_index": start + table.num_rows,
                    "timestamps": table.column("timestamp").to_numpy().astype(np.float64),
                    "stats": stats,
                }
            )
            start += table.num_rows
    finally:
        files.close()
    return rows


# --- videos -------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VideoProbe:
    """What a decoder is configured with once per file: files that agree on all of it can share one file."""

    codec: str
    width: int
    height: int
    pix_fmt: str
    rate: Fraction
    time_base: Fraction
    extradata: bytes

    def describe(self) -> str:
        return f"{self.codec} {self.width}x{self.height} {self.pix_fmt} {float(self.rate):g} fps tb {self.time_base}"


def probe_video(path: Path) -> VideoProbe:
    if not path.is_file():
        raise VideoDecodeError(f"video file {path} is missing")
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            context = stream.codec_context
            return VideoProbe(
                context.name,
                context.width,
                context.height,
                context.pix_fmt or "",
                Fraction(stream.average_rate or stream.guessed_rate or 0),
                Fraction(stream.time_base),
                bytes(context.extradata or b""),
            )
    except (av.error.FFmpegError, IndexError, OSError) as err:
        raise VideoDecodeError(f"cannot open video {path}: {err}") from err


class _RemuxError(RuntimeError):
    """Packets that cannot be appended as they are (e.g. decode timestamps that would go backwards)."""


class _OutputFiles:
    """The v3 video files of one camera: a new file once the current one reaches `size_mb`."""

    def __init__(self, root: Path, key: str, size_mb: int, chunks_size: int) -> None:
        self.root, self.key, self.size_mb, self.chunks_size = root, key, size_mb, chunks_size
        self.counter = 0
        self.path: Path | None = None

    def roll(self, is_open: bool) -> bool:
        """Whether the next episode starts a new file (none open yet, or the open one is full)."""
        if not is_open:
            return True
        if self.path.stat().st_size / 2**20 >= self.size_mb:
            self.counter += 1
            return True
        return False

    def next_path(self) -> tuple[Path, int, int]:
        chunk, file = divmod(self.counter, self.chunks_size)
        self.path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=chunk, file_index=file)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        return self.path, chunk, file


def _packets(path: Path) -> Iterator[tuple[av.Packet, av.video.stream.VideoStream]]:
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            for packet in container.demux(stream):
                if packet.dts is not None and packet.pts is not None:  # the demuxer's final flush packet has neither
                    yield packet, stream
    except av.error.FFmpegError as err:
        raise VideoDecodeError(f"cannot read video {path}: {err}") from err


def remux_camera(paths: Sequence[Path], key: str, root: Path, size_mb: int, chunks_size: int) -> list[dict[str, Any]]:
    """Copy the episodes' packets into chunked files, each episode shifted by the durations before it in its file."""
    files = _OutputFiles(root, key, size_mb, chunks_size)
    output = out_stream = None
    rows = []
    try:
        for path in tqdm(paths, desc=f"remux {key}", unit="episode"):
            if files.roll(output is not None):
                if output is not None:
                    output.close()
                out_path, chunk, file = files.next_path()
                output, out_stream, offset, last_dts = av.open(str(out_path), "w"), None, 0, None
            end, time_base = offset, None
            for packet, stream in _packets(path):
                if time_base is None:  # the stream's, read while its file is open
                    time_base = float(stream.time_base)
                    period = max(1, round(1 / (float(stream.average_rate or stream.guessed_rate) * time_base)))
                if out_stream is None:
                    out_stream = output.add_stream_from_template(stream)
                packet.pts += offset
                packet.dts += offset
                if last_dts is not None and packet.dts <= last_dts:
                    raise _RemuxError(f"{path}: decode timestamps would go backwards at the episode's start")
                last_dts = packet.dts
                end = max(end, packet.pts + (packet.duration or period))
                packet.stream = out_stream
                output.mux(packet)
            if time_base is None:
                raise VideoDecodeError(f"{path}: no video packets")
            rows.append(
                {
                    f"videos/{key}/chunk_index": chunk,
                    f"videos/{key}/file_index": file,
                    f"videos/{key}/from_timestamp": offset * time_base,
                    f"videos/{key}/to_timestamp": end * time_base,
                }
            )
            offset = end
    finally:
        if output is not None:
            output.close()
    return rows


def reencode_camera(
    paths: Sequence[Path],
    timestamps: Sequence[np.ndarray],
    key: str,
    root: Path,
    fps: int,
    size_mb: int,
    chunks_size: int,
    vcodec: str,
    crf: int,
    pix_fmt: str,
) -> tuple[list[dict[str, Any]], list[dict[str, np.ndarray]]]:
    """Decode each episode's frames at its rows' timestamps (as a v2 reader picks them) and encode them again."""
    files = _OutputFiles(root, key, size_mb, chunks_size)
    encoder: VideoEncoder | None = None
    rows, stats = [], []
    try:
        for path, times in tqdm(list(zip(paths, timestamps, strict=True)), desc=f"re-encode {key}", unit="episode"):
            if not np.allclose(times - times[0], np.arange(len(times)) / fps, atol=0.5 / fps):
                raise DatasetError(f"{path}: the rows' timestamps are not one frame apart at {fps} fps")
            reader = VideoReader(path)
            try:
                frames = reader.frames_at(times)
            finally:
                reader.close()
            if files.roll(encoder is not None):
                if encoder is not None:
                    encoder.close()
                out_path, chunk, file = files.next_path()
                height, width = frames.shape[1:3]
                encoder = VideoEncoder(out_path, fps, height, width, vcodec, crf=crf, pix_fmt=pix_fmt)
            start = encoder.frames_written / fps - float(times[0])  # so that from_timestamp + timestamp hits
            encoder.write(frames)
            rows.append(
                {
                    f"videos/{key}/chunk_index": chunk,
                    f"videos/{key}/file_index": file,
                    f"videos/{key}/from_timestamp": start,
                    f"videos/{key}/to_timestamp": encoder.frames_written / fps,
                }
            )
            stats.append(image_stats(frames))
    finally:
        if encoder is not None:
            encoder.close()
    return rows, stats


# --- the conversion -----------------------------------------------------------------------------------------------


@dataclass
class LeRobotV2Report:
    output: Path
    source_version: str = ""
    episodes: int = 0
    frames: int = 0
    videos: dict[str, str] = field(default_factory=dict)  # key -> "remuxed" or "re-encoded (why)"
    wall_s: float = 0.0

    def summary(self) -> str:
        cameras = "; ".join(f"{k} {how}" for k, how in self.videos.items()) or "none"
        return (
            f"wrote {self.output} (from LeRobot {self.source_version}): {self.episodes} episodes, "
            f"{self.frames} frames, {len(self.videos)} cameras ({cameras}), {self.wall_s:.2f} s"
        )


def _video_info(probe: VideoProbe | None, vcodec: str, pix_fmt: str, height: int, width: int, fps: int) -> dict:
    return {
        "video.height": probe.height if probe else height,
        "video.width": probe.width if probe else width,
        "video.codec": probe.codec if probe else codec_tag(vcodec),
        "video.pix_fmt": probe.pix_fmt if probe else pix_fmt,
        "video.is_depth_map": False,
        "video.fps": fps,
        "video.channels": 3,
        "has_audio": False,
    }


def _hwc(feature: Mapping[str, Any]) -> tuple[int, int, int]:
    """A camera feature's (height, width, channels); v2.0 datasets often declare (channels, height, width)."""
    shape, names = list(feature["shape"]), [str(n) for n in feature.get("names") or ()]
    if names and names[0].startswith("channel"):
        return shape[1], shape[2], shape[0]
    return shape[0], shape[1], shape[2]


def _convert_camera(
    source: SourceDataset, key: str, root: Path, data_rows: list[dict], options: dict[str, Any]
) -> tuple[list[dict], list[dict] | None, str, VideoProbe | None]:
    """One camera's videos: remuxed where possible (see the module docstring), else re-encoded."""
    indices = [e["episode_index"] for e in source.episodes]
    paths = [source.video_path(i, key) for i in indices]
    probes = [probe_video(p) for p in paths]
    chunks_size = int(source.info.get("chunks_size", 1000))
    reason = "asked for" if options["reencode"] else None
    if reason is None and len(set(probes)) > 1:
        first, other = probes[0], next(p for p in probes if p != probes[0])
        where = paths[probes.index(other)]
        reason = f"{where.name} is {other.describe()}, {paths[0].name} {first.describe()}"
        if other.describe() == first.describe():
            reason = f"{where.name} has other codec parameters (extradata) than {paths[0].name}"
    if reason is None:
        try:
            return remux_camera(paths, key, root, options["video_mb"], chunks_size), None, "remuxed", probes[0]
        except _RemuxError as err:
            shutil.rmtree(root / "videos" / key, ignore_errors=True)
            reason = str(err)
    rows, stats = reencode_camera(
        paths,
        [r["timestamps"] for r in data_rows],
        key,
        root,
        source.fps,
        options["video_mb"],
        chunks_size,
        options["vcodec"],
        options["crf"],
        options["pix_fmt"],
    )
    return rows, stats, f"re-encoded ({reason})", None


def convert_lerobot_v2(
    source: str | Path,
    destination: str | Path,
    reencode: bool = False,
    vcodec: str = DEFAULT_VCODEC,
    crf: int = DEFAULT_CRF,
    pix_fmt: str = DEFAULT_PIX_FMT,
    data_files_size_in_mb: int = 100,
    video_files_size_in_mb: int = 500,
) -> LeRobotV2Report:
    """Convert the v2.0/v2.1 dataset at `source` to v3.0 at `destination` (atomic: `<destination>.incomplete/` until
    it is complete)."""
    started = time.perf_counter()
    check_video_settings(vcodec, crf, pix_fmt)  # before anything is written
    src = read_source(source)
    final = Path(destination)
    target = dataset_directory(final)
    root = target.begin()
    report = LeRobotV2Report(final, src.version)
    options = {"reencode": reencode, "vcodec": vcodec, "crf": crf, "pix_fmt": pix_fmt}
    options["video_mb"] = video_files_size_in_mb
    try:
        data_rows = convert_data(src, root, data_files_size_in_mb)
        features = {k: dict(f) for k, f in src.info["features"].items()}
        camera_rows: dict[str, list[dict]] = {}
        camera_stats: dict[str, list[dict] | None] = {}
        for key in src.video_keys:
            rows, stats, how, probe = _convert_camera(src, key, root, data_rows, options)
            camera_rows[key], camera_stats[key], report.videos[key] = rows, stats, how
            height, width, channels = _hwc(features[key])
            features[key].update(
                shape=[height, width, channels],
                names=["height", "width", "channels"],
                info=_video_info(probe, vcodec, pix_fmt, height, width, src.fps),
            )
        episodes, per_episode_stats = _episode_rows(src, data_rows, camera_rows, camera_stats)
        stats = _dataset_stats(src, per_episode_stats)
        info = _info(src, features, len(episodes), data_rows[-1]["dataset_to_index"], options, data_files_size_in_mb)
        write_meta(root, info, episodes, src.tasks, stats)
        target.commit()
    except BaseException as err:
        target.abort(f"{type(err).__name__}: {err}")
        raise
    report.episodes, report.frames = len(episodes), info["total_frames"]
    report.wall_s = time.perf_counter() - started
    return report


def _episode_rows(
    src: SourceDataset,
    data_rows: list[dict],
    camera_rows: Mapping[str, list[dict]],
    camera_stats: Mapping[str, list[dict] | None],
) -> tuple[list[dict[str, Any]], list[dict[str, dict[str, np.ndarray]]]]:
    """The v3 episode metadata rows and each episode's stats (numeric recomputed, cameras as described above)."""
    episodes, all_stats = [], []
    for i, (source_row, data) in enumerate(zip(src.episodes, data_rows, strict=True)):
        stats = dict(data["stats"])
        source_stats = (src.episode_stats or {}).get(source_row["episode_index"], {})
        for key, value in source_stats.items():  # cameras (v2.1): not recomputed from pixels
            stats.setdefault(key, value)
        for key in camera_rows:
            if camera_stats[key] is not None:  # re-encoded: computed from the decoded frames
                stats[key] = camera_stats[key][i]
        row: dict[str, Any] = {
            "episode_index": i,
            "tasks": list(source_row.get("tasks") or []),
            "length": int(source_row["length"]),
            **{k: v for k, v in data.items() if k not in ("timestamps", "stats")},
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0,
        }
        for key in camera_rows:
            row.update(camera_rows[key][i])
        row.update(flat_stats(stats))
        episodes.append(row)
        all_stats.append(stats)
    return episodes, all_stats


def _dataset_stats(src: SourceDataset, per_episode: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict]:
    keys = set().union(*(s.keys() for s in per_episode))
    stats = {}
    for key in sorted(keys):
        if all(key in s for s in per_episode):
            stats[key] = aggregate_stats([s[key] for s in per_episode])
        elif key in src.stats:
            stats[key] = src.stats[key]
    for key, value in src.stats.items():  # e.g. v2.0 camera stats: only the dataset's are known
        stats.setdefault(key, value)
    return stats


def _info(
    src: SourceDataset, features: dict[str, dict], episodes: int, frames: int, options: Mapping, data_mb: int
) -> dict[str, Any]:
    """The source's info.json in v3 form (as lerobot's converter: new paths and sizes, no chunk or video totals)."""
    info = {k: v for k, v in src.info.items() if k not in ("total_chunks", "total_videos")}
    for feature in features.values():
        if feature.get("dtype") != "video":
            feature["fps"] = src.fps
    info.update(
        codebase_version=CODEBASE_VERSION,
        total_episodes=episodes,
        total_frames=frames,
        total_tasks=len(src.tasks),
        fps=src.fps,
        splits={"train": f"0:{episodes}"},
        data_files_size_in_mb=data_mb,
        video_files_size_in_mb=options["video_mb"],
        data_path=DATA_PATH,
        video_path=VIDEO_PATH if src.video_keys else None,
        features=features,
    )
    return info
