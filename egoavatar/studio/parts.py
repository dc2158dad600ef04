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
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from egoavatar.bundle import AvatarBundle
from egoavatar.errors import InvalidInputError
from egoavatar.studio.capture import CaptureConfig, capture, sequence_motion
from egoavatar.studio.generic import window_motion
from egoavatar.studio.mocap import sequence_clips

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
