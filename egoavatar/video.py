"""Video files (PyAV): the one decoder (``read_video``) and the one H.264 MP4 writer (``Mp4Writer``, and
``write_video`` for a list of frames) of the CLI, the services, the warm-up and the benchmarks."""

from __future__ import annotations

from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from egoavatar.errors import InvalidInputError


def read_video(path: Path, pixel_format: str = "rgb24") -> Iterator[tuple[np.ndarray, float]]:
    """Frames (uint8 [H, W, 3], RGB unless ``pixel_format="bgr24"``) and the stream's frame rate, in order, with
    clear errors for unreadable files."""
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError) as exc:
        raise InvalidInputError(f"{path} is not a readable video: {exc}") from None
    with container:
        if not container.streams.video:
            raise InvalidInputError(f"{path} has no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        fps = float(stream.average_rate or 25)
        try:
            for frame in container.decode(stream):
                yield frame.to_ndarray(format=pixel_format), fps
        except av.error.FFmpegError as exc:
            raise InvalidInputError(f"{path}: the video is corrupt or truncated ({exc})") from None


class Mp4Writer:
    """H.264 MP4 (yuv420p, +faststart for progressive playback), RGB uint8 frames [H, W, 3] written as they come;
    odd sizes are padded to even ones (frames of another size are cropped or padded to the first's)."""

    def __init__(self, path: Path, fps: Fraction | float, width: int, height: int, crf: int = 20,
                 preset: str = "veryfast"):
        self.w, self.h = width + width % 2, height + height % 2
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w", format="mp4", options={"movflags": "+faststart"})
        self.stream = self.container.add_stream("libx264", rate=fps if isinstance(fps, Fraction) else Fraction(fps))
        self.stream.width, self.stream.height, self.stream.pix_fmt = self.w, self.h, "yuv420p"
        self.stream.options = {"crf": str(crf), "preset": preset}

    def write(self, rgb: np.ndarray) -> None:
        h, w = rgb.shape[:2]
        if (h, w) != (self.h, self.w):
            canvas = np.zeros((self.h, self.w, 3), np.uint8)
            canvas[: min(h, self.h), : min(w, self.w)] = rgb[: self.h, : self.w]
            rgb = canvas
        for packet in self.stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")):
            self.container.mux(packet)

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()

    def __enter__(self) -> Mp4Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_video(path: Path, frames: list[np.ndarray], fps: float) -> None:
    """RGB uint8 frames [H, W, 3] -> H.264 MP4 at ``fps`` (rounded to whole frames per second)."""
    h, w = frames[0].shape[:2]
    with Mp4Writer(path, Fraction(round(fps)), w, h, crf=18, preset="fast") as writer:
        for f in frames:
            writer.write(f)
