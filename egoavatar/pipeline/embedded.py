"""The embedded pipeline behind `egoavatar run`: the same stage objects as the services, in one process."""

from __future__ import annotations

import itertools
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egoavatar.character import skeleton as S
from egoavatar.character.model import Character
from egoavatar.errors import InvalidInputError
from egoavatar.head_pose import read_head_pose_csv
from egoavatar.headset import ego_mount, headset_camera
from egoavatar.pipeline.messages import ego_frame
from egoavatar.pipeline.registry import STAGE_ORDER
from egoavatar.pipeline.stages import make_stage
from egoavatar.v1 import egoavatar_pb2 as pb
from egoavatar.views import REST_ROOT, camera_to_proto, named_view

MAX_FRAMES = 100_000


@dataclass
class StageTimes:
    """Per stage and frame: wall ms, and the process's CPU ms over the same span (all its threads: a stage's own
    worker threads count, and so does whatever else the process runs meanwhile, so only one frame at a time
    gives each stage's CPU)."""

    ms: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STAGE_ORDER})
    cpu_ms: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STAGE_ORDER})

    def summary(self, cpu: bool = False) -> dict[str, float]:
        return {s: float(np.mean(v)) if v else 0.0 for s, v in (self.cpu_ms if cpu else self.ms).items()}


class EmbeddedPipeline:
    """pose → ik → geometry → render for one session, in this process: one frame at a time (``frame``) or
    overlapped over a stream of frames (``stream``)."""

    def __init__(self, avatar: str, views: list[str], preset: str = "realtime", outputs: tuple[str, ...] = (),
                 stages: dict | None = None):
        """``stages``: the stage objects to run, in STAGE_ORDER (default: all four, made here); a prefix of
        the order runs the pipeline up to that stage (the services' warm-up)."""
        self.avatar, self.views, self.preset, self.outputs = avatar, views, preset, outputs
        self.stages = stages if stages is not None else \
            {name: make_stage(name, max_avatars=1, ort_threads=1, allow_paths=True) for name in STAGE_ORDER}
        self.states: dict[str, object] = {}
        self.times = StageTimes()

    def frame(self, seq: int, rgb: np.ndarray, camera_to_world: np.ndarray, root_hint: np.ndarray) -> pb.FrameResult:
        cur, res = self.run(self.ego_frame(seq, rgb, camera_to_world, root_hint))
        if res is None:
            res = pb.FrameResult()
            res.frame.CopyFrom(cur)
        return res

    def ego_frame(self, seq: int, rgb: np.ndarray, camera_to_world: np.ndarray, root_hint: np.ndarray,
                  stream_frames: int = 0) -> pb.EgoFrame:
        """The pose stage's input for one RGB frame (what the gateway makes of an upload's frame)."""
        h, w = rgb.shape[:2]
        msg = ego_frame(np.ascontiguousarray(rgb).tobytes(), "raw_rgb8", w, h, camera_to_world, session_id="embedded",
                        seq=seq, avatar=self.avatar, preset=self.preset, outputs=self.outputs,
                        stream_frames=stream_frames)
        self._set_views(msg.header, root_hint)
        return msg

    def _set_views(self, hd: pb.FrameHeader, root_hint: np.ndarray) -> None:
        """The header's requested views: the named views around ``root_hint``, the ego view at the headset."""
        del hd.views[:]
        for name in self.views:
            if name == "ego":
                cam = headset_camera(hd.image_width, hd.image_height, hd.camera_to_world)
                cam.name = "ego"
            else:
                cam = named_view(name, root_hint, hd.seq)
            camera_to_proto(cam, hd.views.add())

    def _step(self, name: str, cur, future: list | None = None):
        """One stage on one message (with the next ones where it reads ahead) -> (its output, None) or (its input,
        FrameResult with the error)."""
        t, c = time.perf_counter(), time.process_time()
        try:
            if future is None:
                out, self.states[name] = self.stages[name].process(cur, self.states.get(name))
            else:
                out, self.states[name] = self.stages[name].process_ahead(cur, self.states.get(name), future)
        except InvalidInputError as exc:
            res = pb.FrameResult()
            res.error.header.CopyFrom(cur.header)
            res.error.stage, res.error.code, res.error.message = name, "invalid_input", str(exc)
            return cur, res
        self.times.ms[name].append(1e3 * (time.perf_counter() - t))
        self.times.cpu_ms[name].append(1e3 * (time.process_time() - c))
        return out, None

    def run(self, msg: pb.EgoFrame):
        """Run the stages in order -> (last stage's output, None), or (last input, FrameResult with the error)."""
        cur = msg
        for name in (n for n in STAGE_ORDER if n in self.stages):
            cur, res = self._step(name, cur)
            if res is not None:
                return cur, res
        return cur, None

    def stream(self, frames: Iterable[tuple[np.ndarray, np.ndarray]], root: np.ndarray = REST_ROOT,
               depth: int = 2, total: int = 0) -> Iterator[pb.FrameResult]:
        """(rgb, camera_to_world) per frame -> one FrameResult per frame, in order: the same results as calling
        ``frame`` on each with the previous frame's root as the hint, but with the stages overlapped (one thread
        per stage, ``depth`` frames queued between two stages), so frame t is detected while frame t − 1 is
        deformed and t − 2 rendered. The named views follow the root of the last rendered frame: they are set
        just before the render stage, where that frame is known. ``total``: the clip's frame count, when known
        (a whole video): it is an upload then, and a stage that reads ahead (the ik stage's windowed
        MotionPrior) is shown the next frames it asks for, as the services' workers do."""
        names = [n for n in STAGE_ORDER if n in self.stages]
        if not names or names[-1] != "render":
            raise InvalidInputError("stream() needs the whole pipeline up to the render stage")
        done = object()
        queues = [queue.Queue(maxsize=depth) for _ in range(len(names) + 1)]
        hint = [np.asarray(root, dtype=np.float64)]
        stop = threading.Event()

        def put(q: queue.Queue, item) -> bool:
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    return True
                except queue.Full:
                    continue
            return False

        def feed() -> None:
            try:
                for seq, (rgb, c2w) in enumerate(frames):
                    if not put(queues[0], (self.ego_frame(seq, rgb, c2w, hint[0], total), None)):
                        return
            except BaseException as exc:  # handed to the consumer, which re-raises it
                put(queues[0], exc)
                return
            put(queues[0], done)

        def get(q: queue.Queue):
            while not stop.is_set():
                try:
                    return q.get(timeout=0.1)
                except queue.Empty:
                    continue
            return done

        def wanted(name: str, item) -> int | None:  # how many later frames the stage reads with this one
            cur, res = item
            return self.stages[name].lookahead(cur) if res is None and cur.header.stream_frames else None

        def work(i: int, name: str) -> None:
            src, dst = queues[i], queues[i + 1]
            pending: deque = deque()  # frames taken from src: the next one to process, then those it reads ahead
            ended = None
            while True:
                while ended is None and (not pending or (wanted(name, pending[0]) or 0) > len(pending) - 1):
                    item = get(src)
                    if item is done or isinstance(item, BaseException):
                        ended = item
                    else:
                        pending.append(item)
                if not pending or isinstance(ended, BaseException):
                    put(dst, ended)
                    return
                n = wanted(name, pending[0])
                cur, res = pending.popleft()
                if res is None:
                    future = None if n is None else [m if r is None else None for m, r in itertools.islice(pending, n)]
                    try:
                        if name == "render":
                            self._set_views(cur.header, hint[0])
                        cur, res = self._step(name, cur, future)
                        if name == "render" and res is None and len(cur.theta) == S.NUM_DOF:
                            hint[0] = np.asarray(cur.theta[:3]) + REST_ROOT
                    except BaseException as exc:  # a bug: stop the stream, re-raise it there
                        put(dst, exc)
                        return
                if not put(dst, (cur, res)):
                    return

        threads = [threading.Thread(target=feed, name="embedded-feed", daemon=True)]
        threads += [threading.Thread(target=work, args=(i, n), name=f"embedded-{n}", daemon=True)
                    for i, n in enumerate(names)]
        for t in threads:
            t.start()
        try:
            while True:
                item = queues[-1].get()
                if item is done:
                    return
                if isinstance(item, BaseException):
                    raise item
                cur, res = item
                if res is None:
                    res = pb.FrameResult()
                    res.frame.CopyFrom(cur)
                yield res
        finally:  # left early or failed: the threads finish the stage call they are in (they share the stages)
            stop.set()
            for t in threads:
                t.join()


def run_video(frames: Iterable[np.ndarray], avatar: str, char: Character, views: list[str], preset: str,
              head_pose: Path | None = None, outputs: tuple[str, ...] = (),
              on_frame: Callable | None = None) -> tuple[list[pb.FrameResult], StageTimes]:
    """Run a clip's RGB frames through the pipeline, as an upload (a sequence of known length gets the windowed
    MotionPrior, as through the gateway); ``char`` is the avatar's character (without a tracked ``head_pose``
    file the headset sits where it does on the standing avatar)."""
    poses = read_head_pose_csv(head_pose) if head_pose else None
    static = ego_mount(char) if poses is None else None
    pipe = EmbeddedPipeline(avatar, views, preset, outputs)

    def inputs() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for seq, rgb in enumerate(frames):
            if seq >= MAX_FRAMES:
                raise InvalidInputError(f"videos are limited to {MAX_FRAMES} frames")
            if poses is not None and seq >= len(poses):
                raise InvalidInputError(f"{head_pose} has {len(poses)} poses but the video has more frames")
            yield rgb, poses[seq] if poses is not None else static

    results = []
    total = len(frames) if isinstance(frames, Sequence) else 0
    for seq, res in enumerate(pipe.stream(inputs(), total=total)):
        results.append(res)
        if on_frame:
            on_frame(seq, res)
    return results, pipe.times
