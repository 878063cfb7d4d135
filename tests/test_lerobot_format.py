"""LeRobot v3.0 round trip, on-disk layout, and clear errors on broken datasets."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import INSTRUCTIONS, TINY_FEATURES, write_synthetic_dataset
from enfold.data.lerobot import DatasetError, LeRobotDataset, LeRobotWriter
from enfold.data.stats import feature_stats
from enfold.data.video import VideoDecodeError

MIXED_FEATURES = {**TINY_FEATURES, "observation.images.gripper": {"dtype": "image", "shape": [64, 64, 3]}}


def _check_frames(decoded: np.ndarray, original: np.ndarray, wanted: list[int]) -> None:
    """Within codec tolerance, and the nearest original frame is the one asked for."""
    for got, index in zip(decoded, wanted, strict=True):
        errors = np.abs(original.astype(float) - got.astype(float)).mean(axis=(1, 2, 3))
        assert errors[index] < 3.0, f"frame {index}: mean error {errors[index]:.2f}"
        assert errors.argmin() == index


@pytest.mark.parametrize("vcodec", ["h264", "av1"])
def test_round_trip(tmp_path, vcodec):
    episodes = write_synthetic_dataset(tmp_path / "ds", features=MIXED_FEATURES, vcodec=vcodec)
    ds = LeRobotDataset(tmp_path / "ds")
    assert ds.num_episodes == 3 and ds.num_frames == sum(len(e["action"]) for e in episodes)
    assert ds.tasks == INSTRUCTIONS and ds.video_keys == ["observation.images.scene"]
    assert ds.image_keys == ["observation.images.gripper"]
    for i, original in enumerate(episodes):
        episode = ds.episode(i)
        rows = slice(episode.start, episode.start + episode.length)
        for key in ("observation.state", "action"):
            assert np.array_equal(ds.columns[key][rows], original[key])
        wanted = [0, 7, episode.length - 1]
        _check_frames(
            ds.camera_frames("observation.images.scene", i, wanted), original["observation.images.scene"], wanted
        )
        assert np.array_equal(
            ds.camera_frames("observation.images.gripper", i, wanted), original["observation.images.gripper"][wanted]
        )  # PNG in parquet: lossless
        assert ds.task_of_frame(episode.start) == INSTRUCTIONS[i % 2]
    # stats.json equals the stats recomputed from all frames
    for key in ("observation.state", "action"):
        recomputed = feature_stats(np.concatenate([e[key] for e in episodes]))
        for name in ("mean", "std", "min", "max", "count"):
            assert np.allclose(ds.stats[key][name], recomputed[name], atol=1e-6), (key, name)
        for name in ("q01", "q99"):  # count-weighted per-episode quantiles, as LeRobot aggregates them
            assert np.allclose(ds.stats[key][name], recomputed[name], atol=0.35), (key, name)
    assert ds.stats["observation.images.scene"]["mean"].shape == (3, 1, 1)


def test_video_quality_settings(tmp_path):
    from enfold.data.video import VideoEncoder, VideoReader

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (6, 32, 48, 3), dtype=np.uint8)  # noise: the hardest content for a codec
    errors = {}
    for crf, pix_fmt in ((0, "yuv444p"), (30, "yuv420p")):
        path = tmp_path / f"{crf}-{pix_fmt}.mp4"
        encoder = VideoEncoder(path, 10, 32, 48, crf=crf, pix_fmt=pix_fmt)
        encoder.write(frames)
        encoder.close()
        decoded = VideoReader(path).frames_at(np.arange(6) / 10)
        errors[pix_fmt] = np.abs(decoded.astype(int) - frames).max()
    assert errors["yuv444p"] <= 3 < 60 < errors["yuv420p"]  # lossless up to RGB<->YUV rounding
    for bad, match in (({"pix_fmt": "rgb48"}, "pixel format"), ({"crf": 99}, "crf 99"), ({"vcodec": "x"}, "codec")):
        with pytest.raises(ValueError, match=match):
            LeRobotWriter(tmp_path / "never", fps=10, features=TINY_FEATURES, **bad)
    assert not (tmp_path / "never").exists() and not (tmp_path / "never.incomplete").exists()


def test_layout_follows_lerobot_v3(tmp_path):
    write_synthetic_dataset(tmp_path / "ds")
    root = tmp_path / "ds"
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    for key in (
        "total_episodes",
        "total_frames",
        "total_tasks",
        "chunks_size",
        "data_files_size_in_mb",
        "video_files_size_in_mb",
        "fps",
        "splits",
        "robot_type",
        "features",
    ):
        assert key in info, key
    video = info["features"]["observation.images.scene"]
    assert video["names"] == ["height", "width", "channels"] and video["info"]["video.codec"] == "h264"
    assert info["features"]["timestamp"] == {"dtype": "float32", "shape": [1], "names": None}
    schema = pq.read_schema(root / "data/chunk-000/file-000.parquet")
    assert schema.field("observation.state").type == pa.list_(pa.float32(), 4)
    assert schema.field("timestamp").type == pa.float32() and schema.field("index").type == pa.int64()
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    for column in (
        "episode_index",
        "tasks",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
        "videos/observation.images.scene/chunk_index",
        "videos/observation.images.scene/from_timestamp",
        "videos/observation.images.scene/to_timestamp",
        "meta/episodes/chunk_index",
        "stats/action/mean",
        "stats/action/q99",
    ):
        assert column in episodes.column_names, column
    to_ts = episodes.column("videos/observation.images.scene/to_timestamp").to_pylist()
    from_ts = episodes.column("videos/observation.images.scene/from_timestamp").to_pylist()
    assert from_ts[1:] == to_ts[:-1]  # episodes follow each other in one file
    tasks = pd.read_parquet(root / "meta/tasks.parquet")  # LeRobot reads the task strings from the index
    assert list(tasks.index) == INSTRUCTIONS and list(tasks["task_index"]) == [0, 1]
    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats["action"]) == {"mean", "std", "min", "max", "count", "q01", "q99"}
    assert (root / "videos/observation.images.scene/chunk-000/file-000.mp4").is_file()


def test_wrong_codebase_version(tmp_path):
    write_synthetic_dataset(tmp_path / "ds")
    path = tmp_path / "ds/meta/info.json"
    info = json.loads(path.read_text())
    path.write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(DatasetError, match=r"info\.json: codebase_version 'v2\.1'"):
        LeRobotDataset(tmp_path / "ds")


def test_missing_and_truncated_parquet(tmp_path):
    write_synthetic_dataset(tmp_path / "ds")
    data = tmp_path / "ds/data/chunk-000/file-000.parquet"
    content = data.read_bytes()
    data.write_bytes(content[: len(content) // 2])
    with pytest.raises(DatasetError, match=r"file-000\.parquet: unreadable parquet"):
        LeRobotDataset(tmp_path / "ds")
    data.unlink()
    with pytest.raises(DatasetError, match=r"data/chunk-000/file-000\.parquet is missing"):
        LeRobotDataset(tmp_path / "ds")


def test_unreadable_video(tmp_path):
    write_synthetic_dataset(tmp_path / "ds")
    video = tmp_path / "ds/videos/observation.images.scene/chunk-000/file-000.mp4"
    video.write_bytes(b"not an mp4 at all" * 100)
    ds = LeRobotDataset(tmp_path / "ds")
    with pytest.raises(VideoDecodeError, match=r"observation\.images\.scene/chunk-000/file-000\.mp4"):
        ds.check_videos()
    with pytest.raises(VideoDecodeError, match="cannot open video"):
        ds.camera_frames("observation.images.scene", 0, [0])


def test_failed_write_is_marked_incomplete_and_refused(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(ValueError, match="frames of shape"), LeRobotWriter(root, 20, TINY_FEATURES) as writer:
        writer.add_episode(
            {
                k: np.zeros((3, *v["shape"]), np.uint8 if v["dtype"] == "video" else np.float32)
                for k, v in TINY_FEATURES.items()
            },
            "reach",
        )
        writer.add_episode({k: np.zeros((3, 5)) for k in TINY_FEATURES}, "reach")
    assert not root.exists()
    marker = (tmp_path / "ds.incomplete" / "INCOMPLETE").read_text()
    assert "ValueError" in marker and "frames of shape" in marker
    with pytest.raises(DatasetError, match="incomplete dataset"):
        LeRobotDataset(root)


def test_killed_writer_leaves_only_a_marked_directory(tmp_path):
    root = tmp_path / "ds"
    script = textwrap.dedent(f"""
        import sys, time
        import numpy as np
        sys.path.insert(0, {str(os.path.dirname(__file__))!r})
        from conftest import TINY_FEATURES, synthetic_episode
        from enfold.data.lerobot import LeRobotWriter
        writer = LeRobotWriter({str(root)!r}, 20, TINY_FEATURES)
        for i in range(1000):
            writer.add_episode(synthetic_episode(30, i), "reach")
            print(i, flush=True)
    """)
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    for _ in range(3):  # let it write a few episodes, then kill it mid-run
        process.stdout.readline()
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert not root.exists()
    assert (tmp_path / "ds.incomplete" / "INCOMPLETE").is_file()
    with pytest.raises(DatasetError, match="incomplete"):
        LeRobotDataset(root)
    write_synthetic_dataset(root)  # a new run replaces the leftovers and completes
    assert LeRobotDataset(root).num_episodes == 3 and not (tmp_path / "ds.incomplete").exists()


def test_lerobot_written_variants_load(tmp_path):
    """What LeRobot itself writes differs in details: tasks with an unnamed pandas index, variable-size list
    columns from HF datasets, extra episode columns. The same values come back."""
    episodes = write_synthetic_dataset(tmp_path / "ds")
    root = tmp_path / "ds"
    pd.DataFrame({"task_index": [0, 1]}, index=INSTRUCTIONS).to_parquet(root / "meta/tasks.parquet")
    data_path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data_path)
    for name in ("observation.state", "action"):
        column = table.column(name).combine_chunks()
        variable = pa.ListArray.from_arrays(
            pa.array(np.arange(0, 4 * len(column) + 1, 4, dtype=np.int32)), column.flatten()
        )
        table = table.set_column(table.schema.get_field_index(name), name, variable)
    pq.write_table(table, data_path)
    episodes_path = root / "meta/episodes/chunk-000/file-000.parquet"
    meta = pq.read_table(episodes_path)
    pq.write_table(meta.append_column("some_new_lerobot_column", pa.array(["x"] * meta.num_rows)), episodes_path)
    ds = LeRobotDataset(root)
    assert ds.tasks == INSTRUCTIONS
    assert np.array_equal(ds.columns["action"][: len(episodes[0]["action"])], episodes[0]["action"])


def test_sampling_decodes_only_near_the_requested_frames(tmp_path):
    write_synthetic_dataset(tmp_path / "ds", lengths=(400,))
    ds = LeRobotDataset(tmp_path / "ds")
    frames = ds.camera_frames("observation.images.scene", 0, [350, 354, 358])
    assert frames.shape[0] == 3
    reader = next(iter(ds._videos.readers.values()))
    assert reader.frames_decoded < 20, f"decoded {reader.frames_decoded} frames of 400 for 3"


def test_frames_convert_on_pyav_without_the_threads_option(monkeypatch):
    """PyAV before 16 (lerobot 0.7.1 pins 15.x) has no `threads` option of to_ndarray: the reader drops it."""
    from enfold.data import video

    class OldFrame:
        def to_ndarray(self, format, **options):
            if options:
                raise TypeError(f"reformat() got an unexpected keyword argument {next(iter(options))!r}")
            return np.zeros((2, 2, 3), np.uint8)

    monkeypatch.setattr(video, "_RGB_OPTIONS", {"threads": 1})
    assert video._rgb(OldFrame()).shape == (2, 2, 3)
    assert video._RGB_OPTIONS == {}
