"""LeRobotDataset v3.0, read and written with pyarrow and PyAV (the `lerobot` package is not a dependency).

Layout (relative to the dataset root):
    meta/info.json                                  codebase_version, fps, features, path templates, totals
    meta/stats.json                                 per feature: mean/std/min/max/count/q01/q99
    meta/tasks.parquet                              task strings (pandas index) -> task_index
    meta/episodes/chunk-XXX/file-XXX.parquet        one row per episode: length, tasks, data and video locations
    data/chunk-XXX/file-XXX.parquet                 one row per frame, many episodes per file
    videos/<key>/chunk-XXX/file-XXX.mp4             many episodes per file, located by from/to timestamps
"""

from __future__ import annotations

import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from ..io import AtomicDirectory, atomic_directory, partial_path
from .stats import aggregate_stats, feature_stats, image_stats, stats_from_json, stats_to_json
from .video import (
    DEFAULT_CRF,
    DEFAULT_PIX_FMT,
    DEFAULT_VCODEC,
    VideoDecodeError,
    VideoEncoder,
    VideoReader,
    VideoReaderPool,
    check_video_settings,
    codec_tag,
)

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
INCOMPLETE_MARKER = "INCOMPLETE"
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
CAMERA_DTYPES = ("video", "image")


class DatasetError(ValueError):
    """A dataset that does not follow the LeRobot v3.0 format or does not fit what is asked of it."""


def _arrow_type(feature: Mapping[str, Any]) -> pa.DataType:
    """The arrow type HF datasets (and so LeRobot) uses for a feature: scalars for shape (1,), fixed lists else."""
    if feature["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    value = pa.from_numpy_dtype(np.dtype(feature["dtype"]))
    shape = list(feature["shape"])
    if shape == [1]:
        return value
    if len(shape) != 1:
        raise DatasetError(f"feature shape {shape}: only scalars and vectors are stored in parquet here")
    return pa.list_(value, shape[0])


def _chunk_file(counter: int, chunks_size: int) -> tuple[int, int]:
    return counter // chunks_size, counter % chunks_size


# --- writing -----------------------------------------------------------------------------------------------------


class LeRobotWriter:
    """Write a LeRobot v3.0 dataset episode by episode.

    Everything goes to `<root>.incomplete/` (with an INCOMPLETE marker saying why, if it stops early) and is renamed
    to `<root>` only by `finalize()`, so a dataset directory is either complete or clearly marked incomplete.
    """

    def __init__(
        self,
        root: str | Path,
        fps: int,
        features: Mapping[str, Mapping[str, Any]],
        robot_type: str | None = None,
        vcodec: str = DEFAULT_VCODEC,
        chunks_size: int = 1000,
        data_files_size_in_mb: int = 100,
        video_files_size_in_mb: int = 500,
        crf: int = DEFAULT_CRF,
        pix_fmt: str = DEFAULT_PIX_FMT,
    ) -> None:
        check_video_settings(vcodec, crf, pix_fmt)  # before anything is created on disk
        self.final_root = Path(root)
        self._target = dataset_directory(self.final_root)
        self.root = self._target.begin()
        self.fps, self.robot_type, self.vcodec = fps, robot_type, vcodec
        self.crf, self.pix_fmt = crf, pix_fmt
        self.chunks_size, self.data_mb, self.video_mb = chunks_size, data_files_size_in_mb, video_files_size_in_mb
        self.features = {k: dict(v) for k, v in features.items()}
        for key, feature in self.features.items():
            if key in DEFAULT_FEATURES:
                raise ValueError(f"feature {key!r} is written by the writer itself")
            default_names = ["height", "width", "channels"] if feature["dtype"] in CAMERA_DTYPES else None
            feature.setdefault("names", default_names)
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        stored = {**self.features, **DEFAULT_FEATURES}
        self.schema = pa.schema([(k, _arrow_type(f)) for k, f in stored.items() if f["dtype"] != "video"])
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict[str, Any]] = []
        self.episode_stats: list[dict[str, dict[str, np.ndarray]]] = []
        self.total_frames = 0
        self._data_counter, self._data_writer, self._data_path = 0, None, None
        self._video_counter = dict.fromkeys(self.video_keys, 0)
        self._video: dict[str, VideoEncoder] = {}

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort(f"{exc_type.__name__}: {exc}")

    # frames: feature key -> (T, ...) array; every feature of the writer, same T
    def add_episode(self, frames: Mapping[str, np.ndarray], task: str) -> int:
        if not isinstance(task, str) or not task.strip():
            raise ValueError("every episode needs a task instruction")
        missing, extra = set(self.features) - set(frames), set(frames) - set(self.features)
        if missing or extra:
            raise ValueError(
                f"episode features differ from the dataset's: missing {sorted(missing)}, extra {sorted(extra)}"
            )
        lengths = {k: len(v) for k, v in frames.items()}
        length = next(iter(lengths.values()))
        if set(lengths.values()) != {length} or length == 0:
            raise ValueError(f"episode features have different or zero lengths: {lengths}")
        for key, values in frames.items():
            expected = tuple(self.features[key]["shape"])
            got = tuple(np.asarray(values).shape[1:]) or (1,)
            if got != expected:
                raise ValueError(f"feature {key!r}: frames of shape {got}, the dataset declares {expected}")

        episode_index = len(self.episodes)
        task_index = self.tasks.setdefault(task, len(self.tasks))
        start = self.total_frames
        columns: dict[str, Any] = {
            "timestamp": (np.arange(length) / self.fps).astype(np.float32),
            "frame_index": np.arange(length, dtype=np.int64),
            "episode_index": np.full(length, episode_index, dtype=np.int64),
            "index": np.arange(start, start + length, dtype=np.int64),
            "task_index": np.full(length, task_index, dtype=np.int64),
        }
        stats = {k: feature_stats(v) for k, v in columns.items()}
        meta: dict[str, Any] = {"episode_index": episode_index, "tasks": [task], "length": length}
        for key, feature in self.features.items():
            values = np.asarray(frames[key])
            if feature["dtype"] == "video":
                meta.update(self._append_video(key, values))
                stats[key] = image_stats(values)
            elif feature["dtype"] == "image":
                columns[key] = [{"bytes": _png(img), "path": None} for img in values]
                stats[key] = image_stats(values)
            else:
                columns[key] = values.astype(feature["dtype"]).reshape(length, -1)
                stats[key] = feature_stats(columns[key])
        meta.update(self._append_data(columns, length))
        meta.update(
            {
                "dataset_from_index": start,
                "dataset_to_index": start + length,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
            }
        )
        meta.update(flat_stats(stats))
        self.episodes.append(meta)
        self.episode_stats.append(stats)
        self.total_frames += length
        return episode_index

    def _append_data(self, columns: dict[str, Any], length: int) -> dict[str, int]:
        if self._data_writer is not None and self._data_path.stat().st_size / 2**20 >= self.data_mb:
            self._data_writer.close()
            self._data_writer = None
            self._data_counter += 1
        chunk, file = _chunk_file(self._data_counter, self.chunks_size)
        if self._data_writer is None:
            self._data_path = self.root / DATA_PATH.format(chunk_index=chunk, file_index=file)
            self._data_path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = pq.ParquetWriter(self._data_path, self.schema)
        arrays = []
        for field in self.schema:
            values = columns[field.name]
            if pa.types.is_fixed_size_list(field.type):
                flat = pa.array(np.ascontiguousarray(values).reshape(-1), type=field.type.value_type)
                arrays.append(pa.FixedSizeListArray.from_arrays(flat, field.type.list_size))
            else:
                arrays.append(
                    pa.array(values if not isinstance(values, np.ndarray) else values.reshape(length), type=field.type)
                )
        self._data_writer.write_table(pa.Table.from_arrays(arrays, schema=self.schema))
        return {"data/chunk_index": chunk, "data/file_index": file}

    def _append_video(self, key: str, frames: np.ndarray) -> dict[str, Any]:
        encoder = self._video.get(key)
        if encoder is not None and encoder.size_in_mb() >= self.video_mb:
            encoder.close()
            encoder = None
            self._video_counter[key] += 1
        chunk, file = _chunk_file(self._video_counter[key], self.chunks_size)
        if encoder is None:
            height, width = frames.shape[1:3]
            path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
            encoder = self._video[key] = VideoEncoder(
                path, self.fps, height, width, self.vcodec, crf=self.crf, pix_fmt=self.pix_fmt
            )
        start = encoder.frames_written / self.fps
        encoder.write(frames)
        return {
            f"videos/{key}/chunk_index": chunk,
            f"videos/{key}/file_index": file,
            f"videos/{key}/from_timestamp": start,
            f"videos/{key}/to_timestamp": encoder.frames_written / self.fps,
        }

    def _close_files(self) -> None:
        if self._data_writer is not None:
            self._data_writer.close()
            self._data_writer = None
        for encoder in self._video.values():
            encoder.close()
        self._video.clear()

    def abort(self, reason: str) -> None:
        """Close what is open and say in the marker why the dataset is incomplete."""
        try:
            self._close_files()
        finally:
            self._target.abort(reason)

    def finalize(self, extra_meta: Mapping[str, Any] | None = None) -> Path:
        """Write the metadata and move the dataset into place; `extra_meta` adds JSON files under meta/ (LeRobot
        ignores them)."""
        if not self.episodes:
            self.abort("no episode was written")
            raise ValueError(f"{self.root}: no episode was written; the dataset is left marked incomplete")
        self._close_files()
        keys = self.episode_stats[0].keys()
        stats = {k: aggregate_stats([s[k] for s in self.episode_stats]) for k in keys}
        features = {}
        for key, feature in self.features.items():
            feature = dict(feature)
            if feature["dtype"] == "video":
                h, w, c = feature["shape"]
                feature["info"] = {
                    "video.height": h,
                    "video.width": w,
                    "video.codec": codec_tag(self.vcodec),
                    "video.pix_fmt": self.pix_fmt,
                    "video.is_depth_map": False,
                    "video.fps": self.fps,
                    "video.channels": c,
                    "has_audio": False,
                }
            features[key] = feature
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self.episodes),
            "total_frames": self.total_frames,
            "total_tasks": len(self.tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_mb,
            "video_files_size_in_mb": self.video_mb,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self.episodes)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video_keys else None,
            "features": {**features, **DEFAULT_FEATURES},
        }
        write_meta(self.root, info, self.episodes, self.tasks, stats)
        for name, content in (extra_meta or {}).items():
            _write_json(self.root / "meta" / name, content)
        return self._target.commit()


# The `.incomplete` rule, shared by the writer and the converters that assemble files themselves: a dataset is written
# under `<root>.incomplete/` with an INCOMPLETE marker (saying why, when it stopped early), and only a finished one is
# fsynced and renamed to `<root>`; an existing `<root>` is refused, so a finished dataset is never overwritten.


def dataset_directory(final_root: Path) -> AtomicDirectory:
    """The atomic write of a dataset at `final_root` (`begin()`, then `commit()` or `abort(reason)`; or `with`)."""
    return atomic_directory(final_root, keep_on_error=True, marker=INCOMPLETE_MARKER)


def write_meta(
    root: Path,
    info: Mapping[str, Any],
    episodes: Sequence[Mapping[str, Any]],
    tasks: Mapping[str, int],
    stats: Mapping[str, Mapping[str, np.ndarray]],
) -> None:
    """meta/: info.json, the episodes parquet (one row per episode), tasks.parquet (task -> index), stats.json."""
    path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(list(episodes)), path)
    frame = pd.DataFrame({"task_index": list(tasks.values())}, index=pd.Index(list(tasks), name="task"))
    frame.to_parquet(root / TASKS_PATH)
    _write_json(root / STATS_PATH, stats_to_json(stats))
    _write_json(root / INFO_PATH, info)


def flat_stats(stats: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Per-episode stats as the episode metadata's `stats/<feature>/<name>` columns."""
    return {f"stats/{key}/{name}": np.asarray(value).tolist() for key, s in stats.items() for name, value in s.items()}


def _png(image: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4) + "\n")


# --- reading -----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Episode:
    index: int
    length: int
    start: int  # global row of the first frame
    tasks: tuple[str, ...]
    data_file: tuple[int, int]  # (chunk_index, file_index) of its data parquet
    video: Mapping[str, tuple[Path, float]]  # key -> (file, from_timestamp)


class LeRobotDataset:
    """A local LeRobot v3.0 dataset: all non-image columns in memory, camera frames decoded on demand."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if (self.root / INCOMPLETE_MARKER).exists() or (not self.root.exists() and partial_path(self.root).exists()):
            raise DatasetError(f"{self.root} is an incomplete dataset (an interrupted write); write it again")
        self.info = _read_json(self.root / INFO_PATH)
        version = self.info.get("codebase_version")
        if not isinstance(version, str) or not version.startswith("v3."):
            raise DatasetError(
                f"{self.root / INFO_PATH}: codebase_version {version!r}; this reader takes LeRobot v3.0 datasets "
                "(convert a v2.0/v2.1 one with `enfold convert lerobot-v2 SRC DST` or lerobot's converter)"
            )
        for key in ("fps", "features"):
            if key not in self.info:
                raise DatasetError(f"{self.root / INFO_PATH}: missing {key!r}")
        self.fps: int = self.info["fps"]
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        self.video_keys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        self.image_keys = [k for k, f in self.features.items() if f.get("dtype") == "image"]
        self.tasks = self._read_tasks()
        self.episodes = self._read_episodes()
        self._read_data()
        self.stats = stats_from_json(_read_json(self.root / STATS_PATH)) if (self.root / STATS_PATH).exists() else {}
        self._videos = VideoReaderPool()

    # --- metadata ---

    def extra_meta(self, name: str) -> Any | None:
        """A JSON file that a writer added under meta/ (`LeRobotWriter.finalize(extra_meta=...)`), or None."""
        path = self.root / "meta" / name
        return _read_json(path) if path.is_file() else None

    def _read_tasks(self) -> list[str]:
        table = _read_parquet(self.root / TASKS_PATH)
        names = table.column_names
        text = next((c for c in ("task", "__index_level_0__") if c in names), None)
        if text is None or "task_index" not in names:
            raise DatasetError(f"{self.root / TASKS_PATH}: expected a 'task' index and a 'task_index' column")
        order = np.argsort(table.column("task_index").to_numpy())
        return [table.column(text).to_pylist()[i] for i in order]

    def _read_episodes(self) -> list[Episode]:
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"{self.root}: no episode metadata under meta/episodes/")
        rows: list[dict[str, Any]] = []
        for path in files:
            table = _read_parquet(path)
            keep = [c for c in table.column_names if not c.startswith("stats/")]
            rows.extend(table.select(keep).to_pylist())
        rows.sort(key=lambda r: r["episode_index"])
        episodes = []
        for row in rows:
            for column in ("episode_index", "length", "dataset_from_index", "data/chunk_index", "data/file_index"):
                if column not in row:
                    raise DatasetError(f"{self.root}: episode metadata lacks column {column!r}")
            video = {}
            for key in self.video_keys:
                path = self.root / self.info.get("video_path", VIDEO_PATH).format(
                    video_key=key,
                    chunk_index=row[f"videos/{key}/chunk_index"],
                    file_index=row[f"videos/{key}/file_index"],
                )
                video[key] = (path, float(row[f"videos/{key}/from_timestamp"]))
            episodes.append(
                Episode(
                    row["episode_index"],
                    row["length"],
                    row["dataset_from_index"],
                    tuple(row.get("tasks") or ()),
                    (row["data/chunk_index"], row["data/file_index"]),
                    video,
                )
            )
        return episodes

    def _read_data(self) -> None:
        files = sorted({e.data_file for e in self.episodes})
        template = self.info.get("data_path", DATA_PATH)
        tables = [_read_parquet(self.root / template.format(chunk_index=c, file_index=f)) for c, f in files]
        table = pa.concat_tables(tables, promote_options="default") if len(tables) > 1 else tables[0]
        for key in self.features:
            if self.features[key].get("dtype") != "video" and key not in table.column_names:
                raise DatasetError(f"{self.root}: data files lack the column of feature {key!r}")
        index = table.column("index").to_numpy()
        if not np.array_equal(index, np.arange(len(index))):
            raise DatasetError(f"{self.root}: frame 'index' column is not 0..N-1 in file order")
        expected = sum(e.length for e in self.episodes)
        if len(index) != expected:
            raise DatasetError(f"{self.root}: data files hold {len(index)} frames, episode metadata says {expected}")
        self.num_frames = len(index)
        self.columns: dict[str, np.ndarray] = {}
        self.image_columns: dict[str, pa.ChunkedArray] = {}
        for name in table.column_names:
            if name in self.image_keys:
                self.image_columns[name] = table.column(name)
            elif self.features.get(name, {}).get("dtype") not in (None, "string", "video"):
                self.columns[name] = _numpy_column(table.column(name))
        self.episode_of_frame = self.columns["episode_index"].astype(np.int64)
        self.frame_in_episode = self.columns["frame_index"].astype(np.int64)
        self._episode_position = {e.index: i for i, e in enumerate(self.episodes)}

    # --- access ---

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def camera_keys(self) -> list[str]:
        return self.video_keys + self.image_keys

    def episode(self, episode_index: int) -> Episode:
        return self.episodes[self._episode_position[episode_index]]

    def task_of_frame(self, index: int) -> str:
        return self.tasks[int(self.columns["task_index"][index])]

    def camera_frames(self, key: str, episode_index: int, frame_indices: Sequence[int]) -> np.ndarray:
        """(K, H, W, 3) uint8 frames of one camera at the given frame indices of one episode."""
        episode = self.episode(episode_index)
        frames = np.asarray(frame_indices)
        if frames.min() < 0 or frames.max() >= episode.length:
            raise IndexError(f"episode {episode_index} has {episode.length} frames, asked for {frames.tolist()}")
        if key in self.image_columns:
            column = self.image_columns[key]
            return np.stack([_decode_image(column[episode.start + int(i)].as_py(), key) for i in frames])
        if key not in episode.video:
            raise DatasetError(f"{self.root}: no camera feature {key!r} (cameras: {self.camera_keys})")
        path, start = episode.video[key]
        timestamps = start + self.columns["timestamp"][episode.start + frames].astype(np.float64)
        try:
            return self._videos.get(path).frames_at(timestamps)
        except FileNotFoundError as err:
            raise VideoDecodeError(f"video file {path} is missing") from err

    def check_videos(self) -> None:
        """Open every referenced video file once, so an unreadable one is reported before training starts."""
        for path in sorted({p for e in self.episodes for p, _ in e.video.values()}):
            if not path.is_file():
                raise VideoDecodeError(f"video file {path} is missing")
            VideoReader(path).close()


def _numpy_column(column: pa.ChunkedArray) -> np.ndarray:
    column = column.combine_chunks()
    if pa.types.is_fixed_size_list(column.type):
        return column.flatten().to_numpy(zero_copy_only=False).reshape(len(column), column.type.list_size)
    if pa.types.is_list(column.type) or pa.types.is_large_list(column.type):
        return np.stack([np.asarray(v) for v in column.to_pylist()])
    return column.to_numpy(zero_copy_only=False)


def _decode_image(value: Any, key: str) -> np.ndarray:
    data = value.get("bytes") if isinstance(value, dict) else value
    if not data:
        raise DatasetError(f"image feature {key!r} holds no bytes (images stored by path are not supported)")
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise DatasetError(f"{path} is missing")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path}: not valid JSON ({err})") from err


def _read_parquet(path: Path) -> pa.Table:
    if not path.is_file():
        raise DatasetError(f"{path} is missing")
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(f"{path}: unreadable parquet ({err})") from err
