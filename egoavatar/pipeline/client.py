"""Submitting frames to the pipeline and collecting each session's results in order."""

from __future__ import annotations

import time
from collections.abc import Iterator

from egoavatar.pipeline.transport import RedisBus
from egoavatar.v1 import egoavatar_pb2 as pb


class ResultReader:
    """Reads a session's result stream from where it left off; yields FrameResults in sequence order."""

    def __init__(self, bus: RedisBus, session: str, start_seq: int = 0):
        self.bus, self.session = bus, session
        self.last_id = "0-0"
        self.next_seq = start_seq
        self.buffer: dict[int, pb.FrameResult] = {}
        self.seen: set[int] = set()

    def poll(self, block_ms: int = 200) -> list[pb.FrameResult]:
        """New results that are next in order (duplicates, which should never happen, are counted and dropped)."""
        resp = self.bus.r.xread({self.bus.out_stream(self.session): self.last_id}, count=256, block=block_ms)
        for _, items in resp or []:
            for entry_id, fields in items:
                self.last_id = entry_id.decode() if isinstance(entry_id, bytes) else entry_id
                res = pb.FrameResult()
                res.ParseFromString(fields[b"p"])
                header = res.frame.header if res.WhichOneof("result") == "frame" else res.error.header
                if header.seq in self.seen:
                    continue
                self.seen.add(header.seq)
                self.buffer[header.seq] = res
        ready = []
        while self.next_seq in self.buffer:
            ready.append(self.buffer.pop(self.next_seq))
            self.next_seq += 1
        return ready

    def skip_to(self, seq: int) -> None:
        self.next_seq = max(self.next_seq, seq)

    def collect(self, count: int, timeout_s: float) -> list[pb.FrameResult]:
        out: list[pb.FrameResult] = []
        deadline = time.monotonic() + timeout_s
        while len(out) < count and time.monotonic() < deadline:
            out += self.poll()
        return out

    def stream(self, until_seq: int, timeout_s: float) -> Iterator[pb.FrameResult]:
        deadline = time.monotonic() + timeout_s
        while self.next_seq < until_seq and time.monotonic() < deadline:
            yield from self.poll()


def submit(bus: RedisBus, frame: pb.EgoFrame) -> None:
    """Enqueue an ego frame for the first stage (a LIVE session's in the live class's stream)."""
    h = frame.header
    if not h.capture_time:
        h.capture_time = time.time()
    bus.publish("pose", "EgoFrame", h.session_id, h.seq, frame.SerializeToString(), live=h.flow == pb.LIVE)


def result_header(res: pb.FrameResult) -> pb.FrameHeader:
    return res.frame.header if res.WhichOneof("result") == "frame" else res.error.header
