"""Long studio sequences captured in parts: resumable, shardable over the cores, usable while they grow.

A parted capture is a directory of ordinary studio datasets (``part_NNNN_<clip>_<start>_p<phase>/``, each with
its own ``dataset.json``) and, once every part is written, an index ``parts.json``. Every clip is cut into chunks
of about ``chunk`` 25 fps frames, each simulated from rest with its own cloth seed. With ``phases`` = k each chunk is
recorded as k interleaved parts (every k-th frame, offsets 0..k−1, the same cloth simulation), all the offset-0
parts first: a capture stopped halfway holds every motion at 1/k of the frame rate, and the finished capture
holds every frame once. Readers (``training.pose_detector.find_datasets``) take the finished parts of either.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from egoavatar.bundle import AvatarBundle
from egoavatar.dataset import StudioDataset, full_rate_sequences, interleave
from egoavatar.errors import InvalidInputError
from egoavatar.head_pose import write_head_pose_csv
from egoavatar.studio.capture import CaptureConfig, capture, dataset_readme, sequence_motion
from egoavatar.studio.generic import window_motion
from egoavatar.studio.mocap import sequence_clips
from egoavatar.video import write_video

INDEX = "parts.json"


@dataclass(frozen=True)
class PartPlan:
    """One part: frames ``start .. start+frames`` of one clip (at 25 fps), recorded from ``phase`` every ``phases``."""

    index: int
    clip: str
    chunk: int  # the chunk's number over the whole sequence (its cloth seed)
    start: int
    frames: int
    phase: int
    phases: int  # the chunk is recorded every ``phases``-th frame from ``phase``

    @property
    def recorded(self) -> int:
        """How many frames this part records."""
        return len(range(self.phase, self.frames, self.phases))

    @property
    def name(self) -> str:
        return f"part_{self.index:04d}_{self.clip}_{self.start:05d}_p{self.phase}"


def plan_parts(clip_frames: dict[str, int], chunk: int = 500, phases: int = 1) -> list[PartPlan]:
    """Cut clips (name -> 25 fps frames, in sequence order) into chunks of ≤ ``chunk`` frames, evenly sized;
    one part per chunk and phase, phase 0 of every chunk first, the chunks round robin over the clips."""
    if chunk < 2 * phases or phases < 1:
        raise InvalidInputError(f"chunk ({chunk}) must be at least twice the phases ({phases}) and phases ≥ 1")
    per_clip = []
    for clip, n in clip_frames.items():
        pieces = max(1, math.ceil(n / chunk))
        bounds = np.linspace(0, n, pieces + 1).round().astype(int)
        per_clip.append([(clip, int(a), int(b - a)) for a, b in itertools.pairwise(bounds) if b - a >= phases])
    # round robin over the clips (every clip's first chunk, then every second chunk, ...): any prefix of the
    # parts spreads over all the motions instead of exhausting the first clips
    chunks = [c[i] for i in range(max(map(len, per_clip), default=0)) for c in per_clip if i < len(c)]
    return [PartPlan(p * len(chunks) + c, clip, c, start, frames, p, phases)
            for p in range(phases) for c, (clip, start, frames) in enumerate(chunks)]


def finished_parts(out: Path) -> list[Path]:
    """The parts of a parted capture that are complete (their dataset.json is written last)."""
    return sorted(p.parent for p in Path(out).glob("part_*/dataset.json"))


def capture_parts(cfg: CaptureConfig, out: Path, protocol: int = 2, chunk: int = 500, phases: int = 1,
                  shard: tuple[int, int] = (0, 1), progress: Callable[[int, int], None] | None = None,
                  phase: int | None = None, chunks: tuple[int, int] | None = None) -> dict:
    """Capture ``cfg.sequence`` of ``protocol`` (or ``cfg.motion``) in parts (those with index % n == k of the shard
    k/n: run n side by side with ``workers=1``; only those of ``phase`` when given, so a later phase can be
    captured before an earlier one; only chunks ``a ≤ chunk < b`` when ``chunks`` is (a, b), e.g. the motions an
    earlier, stopped capture did not reach). Resumable: finished parts are kept. Returns the index; it is written to
    ``parts.json`` when every part is done (by whichever shard finishes last)."""
    k, n = shard
    if not (n >= 1 and 0 <= k < n):
        raise InvalidInputError(f"shard must be k/n with 0 ≤ k < n, got {k}/{n}")
    if phase is not None and not 0 <= phase < phases:
        raise InvalidInputError(f"phase must be in 0..{phases - 1} (--phases {phases}), got {phase}")
    if chunks is not None and not 0 <= chunks[0] < chunks[1]:
        raise InvalidInputError(f"chunks must be a:b with 0 ≤ a < b, got {chunks[0]}:{chunks[1]}")
    if cfg.stride != 1 or cfg.frames is not None:
        raise InvalidInputError("a parted capture records every frame of its clips: use --phases, not --stride/--frames")
    t0 = time.perf_counter()
    char = AvatarBundle.open(cfg.subject).character()
    clips = cfg.motion or sequence_clips(cfg.sequence, protocol)
    motions = {c: sequence_motion(char, [c])[0] for c in clips}  # θ at 25 fps; a few seconds per clip
    plans = plan_parts({c: len(th) for c, th in motions.items()}, chunk, phases)
    mine = [p for p in plans if p.index % n == k and (phase is None or p.phase == phase)
            and (chunks is None or chunks[0] <= p.chunk < chunks[1])]
    out.mkdir(parents=True, exist_ok=True)
    total = sum(p.recorded for p in mine)
    done = recorded = 0
    for plan in mine:
        target = out / plan.name
        if not (target / "dataset.json").is_file():
            theta, spans = window_motion(motions[plan.clip], [{"clip": plan.clip, "start": 0, "frames": len(motions[plan.clip])}],
                                         plan.start, plan.frames)
            part_cfg = replace(cfg, motion=[plan.clip], stride=phases, offset=plan.phase, seed=cfg.seed * 10007 + plan.chunk)
            capture(part_cfg, target, None, char=char, motion=(theta, spans))
            recorded += plan.recorded
        done += plan.recorded
        if progress:
            progress(done, total)
    finished = finished_parts(out)
    index = {"protocol": protocol, "subject": cfg.subject, "sequence": cfg.sequence, "chunk": chunk, "phases": phases,
             "clips": clips, "parts": [p.name for p in plans], "frames": sum(p.recorded for p in plans),
             "finished_parts": len(finished), "config": asdict(cfg), "command": cfg.command,
             "this_shard": {"shard": f"{k}/{n}", "recorded_frames": recorded, "seconds": time.perf_counter() - t0}}
    if {p.name for p in finished} >= {p.name for p in plans}:
        (out / INDEX).write_text(json.dumps(index, indent=1))
    return index


_PER_FRAME_FILES = {"images": "jpg", "labels": "png", "masks": "png", "depth": "png"}


def merge_full_rate(src: Path, out: Path, progress: Callable[[int, int], None] | None = None) -> dict:
    """A parted capture's 25 fps sequences (the chunks whose phases are all finished) -> one ordinary studio
    dataset at ``out``, the chunks one after another in capture order, each at the full frame rate (what the
    whole-sequence evaluations read: ``eval paper``, ``eval appearance``; each chunk is one of its
    ``StudioDataset.segments``, where they start their streams afresh). Per-frame files are
    hard links where the file system allows. Written to ``out`` with ``dataset.json`` last; refuses a
    non-empty ``out``."""
    src, out = Path(src), Path(out)
    groups = full_rate_sequences(src)
    if out.exists() and any(out.iterdir()):
        raise InvalidInputError(f"{out} exists and is not empty")
    firsts = [StudioDataset(g[0]) for g in groups]
    views = firsts[0].meta["views"]
    if any(d.meta["views"] != views for d in firsts):
        raise InvalidInputError(f"{src}: its parts were captured with different views")
    cams = ["ego", *views]
    motion: dict[str, list] = {}
    meshes: dict[str, list] = {}
    static_m: dict = {}
    static_s: dict = {}
    clips, done, total = [], 0, sum(StudioDataset(p).frames for g in groups for p in g)
    for group in groups:
        parts = [StudioDataset(p) for p in group]
        P = len(parts)
        n = sum(d.frames for d in parts)
        for kind, ext in _PER_FRAME_FILES.items():
            for cam in cams:
                if not (group[0] / kind / cam).is_dir():
                    continue
                (out / kind / cam).mkdir(parents=True, exist_ok=True)
                for i in range(n):
                    _link(group[i % P] / kind / cam / f"{i // P:06d}.{ext}", out / kind / cam / f"{done + i:06d}.{ext}")
        ms = [d.motion() for d in parts]
        for k, v in ms[0].items():
            if k == "theta_25fps":
                motion.setdefault(k, []).append(v)
            elif np.ndim(v) and len(v) == parts[0].frames and k != "frame_index":
                motion.setdefault(k, []).append(interleave([m[k] for m in ms]))
            else:
                static_m.setdefault(k, v)
        per_frame = ("body_vertices", "template_vertices")
        per_part = []
        for d in parts:  # each meshes.npz opened once
            with d.meshes() as mz:
                per_part.append({k: mz[k] for k in per_frame})
                if not static_s:  # faces and indices: the same in every part
                    static_s.update({k: mz[k] for k in mz.files if k not in per_frame})
        for k in per_frame:
            meshes.setdefault(k, []).append(interleave([m[k] for m in per_part]))
        clips += [{**c, "part": group[0].name.rsplit("_p", 1)[0], "first_frame": done} for c in parts[0].meta["clips"]]
        done += n
        if progress:
            progress(done, total)
    out.mkdir(parents=True, exist_ok=True)
    merged_m = {k: np.concatenate(v) for k, v in motion.items()}
    static_m.update(fps=np.float32(25.0), frame_index=np.arange(done, dtype=np.int32))
    np.savez_compressed(out / "motion.npz", **merged_m, **static_m)
    np.savez_compressed(out / "meshes.npz", **{k: np.concatenate(v) for k, v in meshes.items()}, **static_s)
    write_head_pose_csv(out / "head_pose.csv", merged_m["head_pose"])
    write_video(out / "ego.mp4", [cv2.imread(str(out / "images" / "ego" / f"{i:06d}.jpg"))[:, :, ::-1]
                                  for i in range(done)], 25.0)
    cameras = json.loads((group[0] / "cameras.json").read_text())
    cameras["fps"] = 25.0
    (out / "cameras.json").write_text(json.dumps(cameras, indent=1))
    meta = dict(firsts[0].meta)
    meta.update(frames=done, fps=25.0, stride=1, clips=clips,
                config={**meta["config"], "stride": 1, "offset": 0},
                merged_from={"capture": str(src), "chunks": len(groups), "parts": sum(len(g) for g in groups)})
    (out / "README.md").write_text(dataset_readme(meta))
    (out / "dataset.json").write_text(json.dumps(meta, indent=1))
    return meta


def _link(a: Path, b: Path) -> None:
    try:
        os.link(a, b)
    except OSError:
        shutil.copyfile(a, b)
