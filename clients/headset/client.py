"""Stream a video file (or a camera) at its native frame rate to Headset.Stream; collect the results.

Latency is glass-to-glass as the headset sees it: from a frame's capture (the moment it is read from
the file at its scheduled time, or grabbed from the camera) to the moment its result arrives, on the
client's clock. Each frame gets exactly one response: rendered views, or an error (``dropped`` when
the gateway or a stage shed it to keep live latency bounded).
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import grpc
import numpy as np

from egoavatar.v1 import egoavatar_pb2 as pb
from egoavatar.v1 import egoavatar_pb2_grpc as pbg


@dataclass
class StreamStats:
    session_id: str = ""
    sent: int = 0
    received: int = 0
    delivered: int = 0
    errors: Counter = field(default_factory=Counter)  # code -> count (dropped, invalid_input, ...)
    dropped_at: Counter = field(default_factory=Counter)  # where dropped frames were dropped: gateway or a stage
    latencies_ms: list[float] = field(default_factory=list)
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    views: Counter = field(default_factory=Counter)
    wall_s: float = 0.0

    @property
    def dropped(self) -> int:
        return self.errors.get("dropped", 0)

    def percentiles(self) -> dict[str, float]:
        if not self.latencies_ms:
            return {"p50_ms": float("nan"), "p95_ms": float("nan"), "p99_ms": float("nan")}
        a = np.asarray(self.latencies_ms)
        return {f"p{q}_ms": round(float(np.percentile(a, q)), 1) for q in (50, 95, 99)}

    def summary(self) -> dict:
        return {"session": self.session_id, "sent": self.sent, "received": self.received, "delivered": self.delivered,
                "dropped": self.dropped, "dropped_at": dict(self.dropped_at), "errors": dict(self.errors),
                "latency": self.percentiles(),
                "stage_mean_ms": {k: round(float(np.mean(v)), 2) for k, v in self.stage_ms.items()},
                "fps_out": round(self.delivered / self.wall_s, 2) if self.wall_s else 0.0}


def video_frames(source: str | int, max_frames: int | None = None) -> tuple[float, Iterator[np.ndarray]]:
    """(native fps, BGR frames) of a file or a camera index."""
    cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        raise OSError(f"cannot open video source {source!r}")
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0

    def frames() -> Iterator[np.ndarray]:
        n = 0
        try:
            while max_frames is None or n < max_frames:
                ok, img = cap.read()
                if not ok:
                    return
                n += 1
                yield img
        finally:
            cap.release()

    return (fps if 0 < fps < 1000 else 30.0), frames()


def stream(target: str, token: str, source: str | int | Path, head_pose: np.ndarray | None = None, avatar: str = "s1",
           views: tuple[str, ...] = ("front",), preset: str = "realtime", fps: float | None = None,
           max_frames: int | None = None, realtime: bool = True, out_dir: Path | None = None, lossless: bool = False,
           jpeg_quality: int = 85, on_result: Callable[[pb.FrameResult, float], None] | None = None,
           timeout_s: float = 600.0) -> StreamStats:
    """Stream ``source`` to the gateway at ``target`` (host:port); ``head_pose`` [T, 4, 4] camera_to_world."""
    native, frames = video_frames(str(source) if isinstance(source, Path) else source, max_frames)
    rate = fps or native
    stats = StreamStats()
    sent_at: dict[int, float] = {}
    lock = threading.Lock()
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)

    def requests() -> Iterator[pb.HeadsetRequest]:
        yield pb.HeadsetRequest(config=pb.SessionConfig(avatar=avatar, named_views=list(views), preset=preset,
                                                        flow=pb.LOSSLESS if lossless else pb.LIVE))
        t0 = time.time()
        for seq, img in enumerate(frames):
            if call_done.is_set():  # the call ended (an error from the server): stop feeding it
                return
            if realtime and call_done.wait(max(0.0, t0 + seq / rate - time.time())):  # the native rate
                return
            ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            if not ok:
                continue
            f = pb.EgoFrame(image=jpg.tobytes(), encoding="jpeg")
            f.header.image_width, f.header.image_height = img.shape[1], img.shape[0]
            if head_pose is not None and len(head_pose):
                f.header.camera_to_world.extend(np.asarray(head_pose[min(seq, len(head_pose) - 1)], float).ravel().tolist())
            now = time.time()
            f.header.seq, f.header.capture_time = seq, now
            with lock:
                sent_at[seq] = now
                stats.sent += 1
            yield pb.HeadsetRequest(frame=f)

    t_start = time.time()
    call_done = threading.Event()  # set when the call ends, so that gRPC's thread leaves requests() before exit
    with grpc.insecure_channel(target, options=[("grpc.max_receive_message_length", 64 * 2**20)]) as channel:
        responses = pbg.HeadsetStub(channel).Stream(requests(), metadata=(("authorization", f"Bearer {token}"),),
                                                    timeout=timeout_s)
        try:
            for resp in responses:
                if resp.WhichOneof("msg") == "session_id":
                    stats.session_id = resp.session_id
                    continue
                t = time.time()
                res = resp.result
                kind = res.WhichOneof("result")
                header = res.frame.header if kind == "frame" else res.error.header
                with lock:
                    t_sent = sent_at.pop(int(header.seq), None)
                stats.received += 1
                if kind == "frame":
                    stats.delivered += 1
                    if t_sent is not None:
                        stats.latencies_ms.append(1000 * (t - t_sent))
                    for s in header.trace.spans:
                        stats.stage_ms.setdefault(s.stage, []).append(1000 * (s.end - s.start))
                    for v in res.frame.views:
                        stats.views[v.name] += 1
                        if out_dir is not None:
                            (Path(out_dir) / f"{header.seq:06d}_{v.name}.jpg").write_bytes(v.image)
                else:
                    stats.errors[res.error.code] += 1
                    if res.error.code == "dropped":
                        stats.dropped_at[res.error.stage or "unknown"] += 1
                if on_result is not None:
                    on_result(res, t)
        finally:  # an error from the server ends the call: the request thread must not outlive it
            call_done.set()
            responses.cancel()
    stats.wall_s = time.time() - t_start
    return stats
