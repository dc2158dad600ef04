"""The embedded pipeline behind `egoavatar run`: the same stage objects as the services, in one process."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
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
    ms: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STAGE_ORDER})

    def summary(self) -> dict[str, float]:
        return {s: float(np.mean(v)) if v else 0.0 for s, v in self.ms.items()}


class EmbeddedPipeline:
    """pose → ik → geometry → render for one session, in order, in this process."""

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

    def ego_frame(self, seq: int, rgb: np.ndarray, camera_to_world: np.ndarray, root_hint: np.ndarray) -> pb.EgoFrame:
        """The pose stage's input for one RGB frame (what the gateway makes of an upload's frame)."""
        h, w = rgb.shape[:2]
        msg = ego_frame(np.ascontiguousarray(rgb).tobytes(), "raw_rgb8", w, h, camera_to_world, session_id="embedded",
                        seq=seq, avatar=self.avatar, preset=self.preset, outputs=self.outputs)
        hd = msg.header
        for name in self.views:
            if name == "ego":
                cam = headset_camera(w, h, hd.camera_to_world)
                cam.name = "ego"
            else:
                cam = named_view(name, root_hint, seq)
            camera_to_proto(cam, hd.views.add())
        return msg

    def run(self, msg: pb.EgoFrame):
        """Run the stages in order -> (last stage's output, None), or (last input, FrameResult with the error)."""
        cur = msg
        for name in (n for n in STAGE_ORDER if n in self.stages):
            stage = self.stages[name]
            t = time.perf_counter()
            try:
                cur, self.states[name] = stage.process(cur, self.states.get(name))
            except InvalidInputError as exc:
                res = pb.FrameResult()
                res.error.header.CopyFrom(cur.header)
                res.error.stage, res.error.code, res.error.message = name, "invalid_input", str(exc)
                return cur, res
            self.times.ms[name].append(1e3 * (time.perf_counter() - t))
        return cur, None


def run_video(frames: Iterable[np.ndarray], avatar: str, char: Character, views: list[str], preset: str,
              head_pose: Path | None = None, outputs: tuple[str, ...] = (),
              on_frame: Callable | None = None) -> tuple[list[pb.FrameResult], StageTimes]:
    """Run a clip's RGB frames through the pipeline; ``char`` is the avatar's character (without a tracked
    ``head_pose`` file the headset sits where it does on the standing avatar)."""
    poses = read_head_pose_csv(head_pose) if head_pose else None
    static = ego_mount(char) if poses is None else None
    pipe = EmbeddedPipeline(avatar, views, preset, outputs)
    results = []
    root = REST_ROOT
    for seq, rgb in enumerate(frames):
        if seq >= MAX_FRAMES:
            raise InvalidInputError(f"videos are limited to {MAX_FRAMES} frames")
        if poses is not None and seq >= len(poses):
            raise InvalidInputError(f"{head_pose} has {len(poses)} poses but the video has more frames")
        c2w = poses[seq] if poses is not None else static
        res = pipe.frame(seq, rgb, c2w, root)
        if res.WhichOneof("result") == "frame" and len(res.frame.theta) == S.NUM_DOF:
            root = np.asarray(res.frame.theta[:3]) + REST_ROOT
        results.append(res)
        if on_frame:
            on_frame(seq, res)
    return results, pipe.times
