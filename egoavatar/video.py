"""Video files (PyAV): decoding a clip into RGB frames and encoding RGB frames into an H.264 MP4."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import av
import numpy as np

from egoavatar.errors import InvalidInputError


def read_video(path: Path) -> Iterator[tuple[np.ndarray, float]]:
    """Frames (RGB uint8 [H, W, 3]) and the stream's frame rate, with clear errors for unreadable files."""
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError) as exc:
        raise InvalidInputError(f"{path} is not a readable video: {exc}") from None
    with container:
        if not container.streams.video:
            raise InvalidInputError(f"{path} has no video stream")
        stream = container.streams.video[0]
        fps = float(stream.average_rate or 25)
        try:
            for frame in container.decode(stream):
                yield frame.to_ndarray(format="rgb24"), fps
        except av.error.FFmpegError as exc:
            raise InvalidInputError(f"{path}: the video is corrupt or truncated ({exc})") from None


def write_video(path: Path, frames: list[np.ndarray], fps: float) -> None:
    """RGB uint8 frames [H, W, 3] -> H.264 MP4; odd sizes are padded to even ones."""
    h, w = frames[0].shape[:2]
    ph, pw = h + h % 2, w + w % 2
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=round(fps))
        stream.width, stream.height, stream.pix_fmt = pw, ph, "yuv420p"
        stream.options = {"crf": "18", "preset": "fast"}
        for f in frames:
            if (ph, pw) != (h, w):
                f = np.pad(f, ((0, ph - h), (0, pw - w), (0, 0)))
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
