"""Helpers around the egoavatar.v1 protobuf messages: headers, traces, results, packed arrays."""

from __future__ import annotations

import os
import secrets
import socket
import time

import numpy as np

from egoavatar.errors import InvalidInputError
from egoavatar.v1 import egoavatar_pb2 as pb

# hostname and pid are not unique among containers sharing the host's network (every replica is pid 1 on
# the same hostname): a random token per process keeps consumer names, leases and spans apart
_PROCESS_TOKEN = secrets.token_hex(3)

# stage name -> (input message class, output message class)
STAGE_TYPES: dict[str, tuple[type, type]] = {
    "pose": (pb.EgoFrame, pb.PoseDetections),
    "ik": (pb.PoseDetections, pb.Motion),
    "geometry": (pb.Motion, pb.DeformedMesh),
    "render": (pb.DeformedMesh, pb.RenderedFrame),
}
STAGE_ORDER = ("pose", "ik", "geometry", "render")


def worker_id() -> str:
    """hostname:pid:token, this process's name as a Redis consumer and in trace spans."""
    return f"{socket.gethostname()}:{os.getpid()}:{_PROCESS_TOKEN}"


def add_span(header: pb.FrameHeader, stage: str, start: float, end: float | None = None) -> None:
    header.trace.spans.add(stage=stage, worker=worker_id(), start=start, end=time.time() if end is None else end)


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
