"""Helpers around the egoavatar.v1 protobuf messages: headers, traces, results, packed arrays."""

from __future__ import annotations

import os
import secrets
import socket
import time
from collections.abc import Iterable, Sequence

import numpy as np

from egoavatar.errors import InvalidInputError
from egoavatar.pipeline.registry import STAGE_ORDER, STAGE_TYPES  # noqa: F401  (re-exported)
from egoavatar.v1 import egoavatar_pb2 as pb

# hostname and pid are not unique among containers sharing the host's network (every replica is pid 1 on
# the same hostname): a random token per process keeps consumer names, leases and spans apart
_PROCESS_TOKEN = secrets.token_hex(3)



def worker_id() -> str:
    """hostname:pid:token, this process's name as a Redis consumer and in trace spans."""
    return f"{socket.gethostname()}:{os.getpid()}:{_PROCESS_TOKEN}"


def add_span(header: pb.FrameHeader, stage: str, start: float, end: float | None = None) -> None:
    header.trace.spans.add(stage=stage, worker=worker_id(), start=start, end=time.time() if end is None else end)


def ego_frame(image: bytes, encoding: str, width: int, height: int, camera_to_world=None, *, session_id: str = "",
              seq: int = 0, avatar: str = "", preset: str = "realtime", flow: int = pb.LOSSLESS,
              capture_time: float | None = None, tenant: str = "", outputs: Sequence[str] = (),
              views: Iterable[pb.VirtualCamera] = (), stream_frames: int = 0) -> pb.EgoFrame:
    """The pose stage's input: one encoded headset frame (``encoding``: jpeg, png or raw_rgb8) and the frame's
    header, which carries the ego camera for every stage: the image size and the headset's camera_to_world [4, 4]
    (None: none tracked); capture time: now unless given; ``stream_frames``: an upload's frame count (0: unknown)."""
    f = pb.EgoFrame(image=image, encoding=encoding)
    h = f.header
    h.image_width, h.image_height = width, height
    if camera_to_world is not None:
        h.camera_to_world[:] = np.asarray(camera_to_world, dtype=np.float64).ravel().tolist()
    h.session_id, h.seq, h.avatar, h.preset, h.flow, h.tenant = session_id, seq, avatar, preset, flow, tenant
    h.capture_time = time.time() if capture_time is None else capture_time
    h.outputs[:] = list(outputs)
    h.stream_frames = stream_frames
    h.views.extend(views)
    return f


def next_header(msg) -> pb.FrameHeader:
    """A copy of a message's header for the next stage's message."""
    h = pb.FrameHeader()
    h.CopyFrom(msg.header)
    return h


def error_result(header: pb.FrameHeader, stage: str, code: str, message: str) -> pb.FrameError:
    e = pb.FrameError(stage=stage, code=code, message=message[:2000])
    e.header.CopyFrom(header)
    return e


def pack_floats(a: np.ndarray) -> list[float]:
    return np.asarray(a, dtype=np.float32).ravel().tolist()


def matrix(values, shape=(4, 4)) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64)
    if a.size != int(np.prod(shape)):
        raise InvalidInputError(f"expected {int(np.prod(shape))} values for a {shape} matrix, got {a.size}")
    return a.reshape(shape)


def latency(header: pb.FrameHeader) -> float:
    """Seconds from capture to the last span's end."""
    spans = header.trace.spans
    return (spans[-1].end - header.capture_time) if spans else float("nan")
