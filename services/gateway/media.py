"""Uploads and media: a streaming multipart reader (file parts straight to disk), video and head-pose
validation with clear errors, frame decoding and the result MP4 writer (PyAV)."""

from __future__ import annotations

import asyncio
import json
import math
import shutil
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import IO

import numpy as np
from python_multipart.multipart import MultipartParser, parse_options_header

from egoavatar.errors import InvalidInputError
from egoavatar.head_pose import read_head_pose_csv
from egoavatar.video import read_video
from services.gateway.core.errors import PayloadTooLargeError, RequestTimeoutError, UnsupportedMediaError

MAX_FIELD_BYTES = 256 * 1024
CONTAINERS = {"mov,mp4,m4a,3gp,3g2,mj2": "mp4/mov", "matroska,webm": "mkv"}


# ---------------------------------------------------------------------------------------------- multipart
@dataclass
class UploadedFile:
    filename: str
    content_type: str
    path: Path
    size: int = 0


@dataclass
class Form:
    fields: dict[str, str] = field(default_factory=dict)
    files: dict[str, UploadedFile] = field(default_factory=dict)


class _FormSink:
    """python-multipart callbacks: file parts written to ``dest/<field>``, text fields kept (bounded)."""

    def __init__(self, dest: Path, file_fields: set[str], max_file_bytes: int):
        self.dest, self.file_fields, self.max_file_bytes = dest, file_fields, max_file_bytes
        self.form = Form()
        self._headers: dict[str, str] = {}
        self._hname = self._hvalue = b""
        self._name: str | None = None
        self._file: IO[bytes] | None = None
        self._upload: UploadedFile | None = None
        self._text = bytearray()

    def callbacks(self) -> dict:
        return {"on_part_begin": self._begin, "on_header_field": self._hfield, "on_header_value": self._hval,
                "on_header_end": self._hend, "on_headers_finished": self._headers_done, "on_part_data": self._data,
                "on_part_end": self._end}

    def _begin(self) -> None:
        self._headers, self._name, self._file, self._upload, self._text = {}, None, None, None, bytearray()

    def _hfield(self, data: bytes, start: int, end: int) -> None:
        self._hname += data[start:end]

    def _hval(self, data: bytes, start: int, end: int) -> None:
        self._hvalue += data[start:end]

    def _hend(self) -> None:
        self._headers[self._hname.decode("latin-1").lower()] = self._hvalue.decode("latin-1")
        self._hname = self._hvalue = b""

    def _headers_done(self) -> None:
        _, opts = parse_options_header(self._headers.get("content-disposition", ""))
        name = opts.get(b"name", b"").decode("utf-8", "replace")
        filename = opts.get(b"filename")
        if not name:
            raise InvalidInputError("a multipart part has no name")
        if name in self.form.fields or name in self.form.files:
            raise InvalidInputError(f"form field {name!r} given twice")
        self._name = name
        if filename is not None:
            if name not in self.file_fields:
                raise InvalidInputError(f"unexpected file field {name!r}; files are {', '.join(sorted(self.file_fields))}")
            path = self.dest / f"upload_{name}"
            self._upload = UploadedFile(filename.decode("utf-8", "replace"), self._headers.get("content-type", ""), path)
            self._file = path.open("wb")

    def _data(self, data: bytes, start: int, end: int) -> None:
        if self._file is not None and self._upload is not None:
            self._upload.size += end - start
            if self._upload.size > self.max_file_bytes:
                raise PayloadTooLargeError(f"upload {self._name!r} is over the limit of {self.max_file_bytes / 2**20:.0f} MiB")
            self._file.write(data[start:end])
        else:
            self._text += data[start:end]
            if len(self._text) > MAX_FIELD_BYTES:
                raise PayloadTooLargeError(f"form field {self._name!r} is over {MAX_FIELD_BYTES // 1024} KiB")

    def _end(self) -> None:
        if self._file is not None and self._upload is not None and self._name is not None:
            self._file.close()
            self._file = None
            self.form.files[self._name] = self._upload
        elif self._name is not None:
            self.form.fields[self._name] = self._text.decode("utf-8", "replace")

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


async def _chunks_within(chunks: AsyncIterator[bytes], idle_s: float) -> AsyncIterator[bytes]:
    """The chunks of a request body; RequestTimeoutError when the client sends nothing for ``idle_s``."""
    it = chunks.__aiter__()
    while True:
        try:
            yield await asyncio.wait_for(it.__anext__(), idle_s)
        except StopAsyncIteration:
            return
        except TimeoutError:
            raise RequestTimeoutError(f"the upload stalled: no data for {idle_s:g} s; send it again") from None


async def read_form(content_type: str | None, content_length: str | None, chunks: AsyncIterator[bytes], dest: Path,
                    file_fields: set[str], max_bytes: int, idle_s: float = 30.0) -> Form:
    """Stream a multipart/form-data body to ``dest`` (never holding a file in memory); enforce ``max_bytes`` and
    an ``idle_s`` read timeout (a stalled client must not hold a connection and a file open for ever)."""
    ctype, opts = parse_options_header(content_type)
    if ctype != b"multipart/form-data" or b"boundary" not in opts:
        raise UnsupportedMediaError("the request must be multipart/form-data (fields: video, head_pose, avatar, views, preset)")
    if content_length is not None:
        try:
            declared = int(content_length)
        except ValueError:
            raise InvalidInputError("invalid Content-Length") from None
        if declared > max_bytes:
            raise PayloadTooLargeError(f"upload of {declared / 2**20:.1f} MiB is over the limit of {max_bytes / 2**20:.0f} MiB")
    dest.mkdir(parents=True, exist_ok=True)
    sink = _FormSink(dest, file_fields, max_bytes)
    parser = MultipartParser(opts[b"boundary"], sink.callbacks())
    total = 0
    try:
        async for chunk in _chunks_within(chunks, idle_s):
            total += len(chunk)
            if total > max_bytes:
                raise PayloadTooLargeError(f"upload is over the limit of {max_bytes / 2**20:.0f} MiB")
            parser.write(chunk)
        parser.finalize()
    except InvalidInputError:  # PayloadTooLargeError, RequestTimeoutError too
        raise
    except Exception as exc:  # python-multipart's parse errors
        raise InvalidInputError(f"malformed multipart body: {exc}") from None
    finally:
        sink.close()
    return sink.form


# ---------------------------------------------------------------------------------------------- video
@dataclass
class VideoInfo:
    container: str
    codec: str
    width: int
    height: int
    fps: Fraction
    frames: int  # decodable frames (counted)

    def to_json(self) -> dict:
        return {"container": self.container, "codec": self.codec, "width": self.width, "height": self.height,
                "fps": float(self.fps), "fps_fraction": f"{self.fps.numerator}/{self.fps.denominator}", "frames": self.frames}


def _sniff(path: Path) -> str | None:
    with path.open("rb") as fh:
        head = fh.read(12)
    if len(head) >= 8 and head[4:8] in (b"ftyp", b"mdat", b"moov", b"free", b"wide"):
        return "mp4/mov"
    if head[:4] == b"\x1a\x45\xdf\xa3":
        return "mkv"
    return None


def probe_video(path: Path, *, max_width: int, max_height: int, max_fps: float, max_duration_s: float,
                codecs: set[str]) -> VideoInfo:
    """Validate an uploaded video (container, codec, resolution, frame rate, duration, integrity) by decoding it."""
    import av

    kind = _sniff(path)
    if kind is None:
        raise UnsupportedMediaError("'video' is not a video file: expected MP4, MOV or MKV")
    try:
        container = av.open(str(path))
    except av.FFmpegError:
        raise InvalidInputError(f"the {kind} file cannot be opened: it is truncated or corrupt "
                                "(an MP4 whose upload was cut off has no index)") from None
    with container:
        fmt = CONTAINERS.get(container.format.name)
        if fmt is None:
            raise UnsupportedMediaError(f"container {container.format.name!r} is not supported: use MP4, MOV or MKV")
        if not container.streams.video:
            raise UnsupportedMediaError("the file has no video stream")
        stream = container.streams.video[0]
        codec = stream.codec_context.name
        if codec not in codecs:
            raise UnsupportedMediaError(f"video codec {codec!r} is not supported; use one of {', '.join(sorted(codecs))}")
        w, h = stream.codec_context.width, stream.codec_context.height
        if w <= 0 or h <= 0:
            raise InvalidInputError("the video stream has no frame size")
        if w > max_width or h > max_height:
            raise InvalidInputError(f"resolution {w}x{h} is over the limit of {max_width}x{max_height}")
        rate = stream.average_rate or stream.guessed_rate
        if not rate or rate <= 0:
            raise InvalidInputError("the video has no frame rate")
        fps = Fraction(rate.numerator, rate.denominator)
        if fps > max_fps:
            raise InvalidInputError(f"frame rate {float(fps):.2f} fps is over the limit of {max_fps:g} fps")
        duration = None
        if stream.duration is not None and stream.time_base:
            duration = float(stream.duration * stream.time_base)
        elif container.duration:
            duration = container.duration / 1e6
        if duration is not None and duration > max_duration_s:
            raise InvalidInputError(f"duration {duration:.1f} s is over the limit of {max_duration_s:g} s")
        max_frames = math.ceil(max_duration_s * float(fps)) + 1
        declared, n = int(stream.frames or 0), 0
        try:
            for _ in container.decode(stream):
                n += 1
                if n > max_frames:
                    raise InvalidInputError(f"the video is longer than the limit of {max_duration_s:g} s")
        except av.FFmpegError as exc:
            raise InvalidInputError(f"the video is corrupt or truncated after frame {n}: {exc}") from None
    if n == 0:
        raise InvalidInputError("the video has no decodable frames (truncated or corrupt)")
    if declared and n < declared - max(2, declared // 100):
        raise InvalidInputError(f"the video is truncated: {n} of its {declared} frames can be decoded")
    return VideoInfo(fmt, codec, w, h, fps, n)


def decode_frames(path: Path) -> Iterator[np.ndarray]:
    """BGR uint8 frames [H, W, 3] of a validated video, in order (egoavatar.video.read_video)."""
    for bgr, _fps in read_video(path, pixel_format="bgr24"):
        yield bgr


# ---------------------------------------------------------------------------------------------- head pose
def read_head_pose(path: Path, frames: int) -> np.ndarray:
    """A head-pose track (head_pose.csv format, or JSON) -> camera_to_world [frames, 4, 4], validated."""
    raw = path.read_bytes()
    text = raw.decode("utf-8-sig", "replace").lstrip()
    if text.startswith(("[", "{")):
        poses = _head_pose_json(text)
    else:
        try:
            poses = read_head_pose_csv(path)
        except InvalidInputError as exc:
            raise InvalidInputError(str(exc).replace(str(path), "head_pose")) from None
    if len(poses) < frames:
        raise InvalidInputError(f"head_pose has {len(poses)} poses; the video has {frames} frames")
    return poses[:frames]


def _head_pose_json(text: str) -> np.ndarray:
    """JSON: a list (or {"poses": list}) of per-frame poses, each a 16-number camera_to_world (row-major),
    a 4x4 nested list, or {"t": [x, y, z], "q": [w, x, y, z]}."""
    import roma
    import torch

    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidInputError(f"head_pose is not valid JSON: {exc}") from None
    if isinstance(data, dict):
        data = data.get("poses")
    if not isinstance(data, list) or not data:
        raise InvalidInputError('head_pose JSON must be a non-empty list of poses (or {"poses": [...]})')
    out = np.tile(np.eye(4), (len(data), 1, 1))
    try:
        if all(isinstance(p, dict) for p in data):
            t = np.array([p["t"] for p in data], dtype=np.float64)
            q = np.array([p["q"] for p in data], dtype=np.float64)
            if t.shape != (len(data), 3) or q.shape != (len(data), 4):
                raise ValueError("t needs 3 and q 4 numbers")
            _finite(np.concatenate([t, q], 1))
            if (np.abs(np.linalg.norm(q, axis=1) - 1) > 1e-3).any():
                raise InvalidInputError("head_pose: quaternions must have unit norm")
            out[:, :3, :3] = roma.unitquat_to_rotmat(torch.tensor(q[:, [1, 2, 3, 0]])).numpy()
            out[:, :3, 3] = t
        else:
            m = np.array(data, dtype=np.float64).reshape(len(data), 4, 4)
            _finite(m.reshape(len(data), -1))
            R = m[:, :3, :3]
            if np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max() > 1e-3 or np.abs(m[:, 3] - [0, 0, 0, 1]).max() > 1e-6:
                raise InvalidInputError("head_pose: every camera_to_world must be a rigid transform")
            out = m
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, InvalidInputError):
            raise
        raise InvalidInputError(f"head_pose JSON: every pose must be 16 numbers or {{'t': [3], 'q': [4]}} ({exc})") from None
    return out


def _finite(rows: np.ndarray) -> None:
    bad = np.where(~np.isfinite(rows).all(axis=1))[0]
    if len(bad):
        raise InvalidInputError(f"head_pose has NaN or infinite values (first at pose {int(bad[0])})")


def remove_tree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)
