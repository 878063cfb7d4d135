"""MP4 encoding and timestamp-seeking decoding with PyAV (FFmpeg).

Episodes are appended one after another to one file per camera; a reader seeks to the keyframe before the first
timestamp a sample needs and decodes forward only to the last one, never the whole file.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

# LeRobot's own encoder settings: a keyframe every 2 frames keeps seeking cheap; crf 30 keeps files small.
DEFAULT_VCODEC = "h264"
DEFAULT_CRF = 30
DEFAULT_PIX_FMT = "yuv420p"
PIX_FMTS = ("yuv420p", "yuv444p")  # 4:4:4 keeps the colour of 1-2 pixel objects that 4:2:0 averages away
ENCODER_NAMES = {"h264": "libx264", "av1": "libsvtav1", "libx264": "libx264", "libsvtav1": "libsvtav1"}
CODEC_TAGS = {"libx264": "h264", "libsvtav1": "av1"}


def codec_tag(vcodec: str) -> str:
    """The codec name LeRobot records in info.json ("h264", "av1") for an encoder choice."""
    return CODEC_TAGS[ENCODER_NAMES[vcodec]]


def check_video_settings(vcodec: str, crf: int, pix_fmt: str) -> None:
    if vcodec not in ENCODER_NAMES:
        raise ValueError(f"unknown video codec {vcodec!r}; choose one of {sorted(ENCODER_NAMES)}")
    if pix_fmt not in PIX_FMTS:
        raise ValueError(f"unknown pixel format {pix_fmt!r}; choose one of {list(PIX_FMTS)}")
    top = 63 if ENCODER_NAMES[vcodec] == "libsvtav1" else 51
    if not 0 <= crf <= top:
        raise ValueError(f"crf {crf} is outside 0..{top} for {vcodec}")
    if crf == 0 and ENCODER_NAMES[vcodec] == "libsvtav1":
        raise ValueError("libsvtav1 has no lossless crf 0; use h264 for lossless video")


class VideoDecodeError(RuntimeError):
    """A video file that cannot be opened or does not hold the frames its metadata promises."""


class VideoEncoder:
    """Appends RGB uint8 frames to an mp4 at a fixed fps; `frames_written / fps` is the next episode's offset."""

    def __init__(
        self,
        path: str | Path,
        fps: int,
        height: int,
        width: int,
        vcodec: str = DEFAULT_VCODEC,
        crf: int = DEFAULT_CRF,
        gop: int = 2,
        pix_fmt: str = DEFAULT_PIX_FMT,
    ) -> None:
        check_video_settings(vcodec, crf, pix_fmt)
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps = fps
        self.encoder = ENCODER_NAMES[vcodec]
        self.container = av.open(str(self.path), mode="w")
        options = {"crf": str(crf), "g": str(gop)}
        if self.encoder == "libsvtav1":
            options["preset"] = "12"
        self.stream = self.container.add_stream(self.encoder, rate=fps, options=options)
        self.stream.width, self.stream.height = width, height
        self.stream.pix_fmt = pix_fmt
        self.stream.time_base = Fraction(1, fps)
        self.frames_written = 0

    def write(self, frames: np.ndarray) -> None:
        """frames: (T, H, W, 3) uint8."""
        for image in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts = self.frames_written
            self.frames_written += 1
            for packet in self.stream.encode(frame):
                self.container.mux(packet)

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()

    def size_in_mb(self) -> float:
        return self.path.stat().st_size / 2**20 if self.path.exists() else 0.0


class VideoReader:
    """Decode the frames nearest to given timestamps (seconds) of one file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.container = av.open(str(self.path))
            self.stream = self.container.streams.video[0]
        except (av.error.FFmpegError, IndexError, OSError) as err:
            raise VideoDecodeError(f"cannot open video {self.path}: {err}") from err
        # FFmpeg thread pools do not survive fork(): decode and convert single-threaded, so data-loader workers work
        rate = self.stream.average_rate or self.stream.guessed_rate
        self.frame_period = 1.0 / float(rate) if rate else None
        self.frames_decoded = 0  # over this reader's life: shows that a sample decodes only what it needs

    def frames_at(self, timestamps: np.ndarray, tolerance_s: float | None = None) -> np.ndarray:
        """(len(timestamps), H, W, 3) uint8, each the decoded frame closest in time to the request."""
        timestamps = np.asarray(timestamps, dtype=np.float64)
        tolerance = tolerance_s if tolerance_s is not None else 0.5 * (self.frame_period or 0.04) + 1e-4
        first, last = float(timestamps.min()), float(timestamps.max())
        time_base = float(self.stream.time_base)
        try:
            self.container.seek(int(first / time_base), stream=self.stream, backward=True, any_frame=False)
            times, images = [], []
            for frame in self.container.decode(self.stream):
                self.frames_decoded += 1
                if frame.pts is None:
                    continue
                t = frame.pts * time_base
                if t >= first - tolerance:
                    times.append(t)
                    images.append(_rgb(frame))
                if t >= last - 1e-9:
                    break
        except av.error.FFmpegError as err:
            raise VideoDecodeError(f"cannot decode {self.path} near t={first:.3f}s: {err}") from err
        if not times:
            raise VideoDecodeError(f"{self.path} has no frame near t={first:.3f}s")
        times_arr = np.asarray(times)
        nearest = np.abs(times_arr[None, :] - timestamps[:, None]).argmin(axis=1)
        gaps = np.abs(times_arr[nearest] - timestamps)
        if gaps.max() > tolerance:
            bad = int(gaps.argmax())
            raise VideoDecodeError(
                f"{self.path}: no frame within {tolerance:.4f}s of t={timestamps[bad]:.4f}s "
                f"(closest {times_arr[nearest[bad]]:.4f}s); the episode metadata and the video disagree"
            )
        return np.stack([images[i] for i in nearest])

    def close(self) -> None:
        self.container.close()


# Readers inherited through fork(): FFmpeg's decoder threads do not survive it, so a child never touches them, not
# even to close them (that can deadlock); they are kept referenced here and left alone.
_INHERITED: list = []


class VideoReaderPool:
    """Keeps the most recently used files open, per process (so each data-loader worker opens its own)."""

    def __init__(self, max_open: int = 16) -> None:
        self.max_open = max_open
        self.readers: OrderedDict[Path, VideoReader] = OrderedDict()
        self.pid = os.getpid()

    def get(self, path: Path) -> VideoReader:
        if self.pid != os.getpid():
            _INHERITED.append(self.readers)
            self.readers, self.pid = OrderedDict(), os.getpid()
        reader = self.readers.pop(path, None) or VideoReader(path)
        self.readers[path] = reader
        while len(self.readers) > self.max_open:
            self.readers.popitem(last=False)[1].close()
        return reader

    def __getstate__(self) -> dict:
        return {"max_open": self.max_open, "readers": OrderedDict(), "pid": -1}  # open files stay in their process


_RGB_OPTIONS: dict = {"threads": 1}  # fork-safe: no swscale threads (an option of PyAV >= 16)


def _rgb(frame: av.VideoFrame) -> np.ndarray:
    """A decoded frame as (H, W, 3) uint8 RGB; PyAV before 16 (e.g. lerobot's 15.x) has no `threads` option, and
    converts on the calling thread anyway."""
    global _RGB_OPTIONS
    try:
        return frame.to_ndarray(format="rgb24", **_RGB_OPTIONS)
    except TypeError:
        if not _RGB_OPTIONS:
            raise
        _RGB_OPTIONS = {}
        return frame.to_ndarray(format="rgb24")
