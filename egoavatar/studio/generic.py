"""The generic studio: many random people for pretraining the EgoPoseDetector.

Random anny phenotypes (built on the fly: needs the ``studio`` extra), random garment colours and
patterns, random lighting and floors, random clips from the ``generic`` pool (never the test
clips), ego camera only. One sub-dataset per person: ``DIR/person_NNN/``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from egoavatar.studio.appearance import random_lighting, random_look
from egoavatar.studio.capture import CaptureConfig, capture, sequence_motion
from egoavatar.subjects import random_subject


def capture_generic(out: Path, people: int, frames: int, seed: int = 0, ego_scale: float = 0.25, workers: int = 2,
                    progress: Callable[[int, int], None] | None = None, command: str = "") -> dict:
    from egoavatar.character.build import build_character
    from egoavatar.studio.mocap import sequence_clips

    rng = np.random.default_rng(seed)
    pool = sequence_clips("generic")
    out.mkdir(parents=True, exist_ok=True)
    done = []
    for i in range(people):
        target = out / f"person_{i:03d}"
        subject, style = random_subject(rng, f"generic{i:03d}")
        clips = [str(c) for c in rng.choice(pool, size=min(3, len(pool)), replace=False)]
        look, lighting = random_look(rng), random_lighting(rng)
        outdoor = bool(rng.random() < 0.3)
        hmd = bool(rng.random() < 0.7)
        if (target / "dataset.json").is_file():  # resume: finished people are kept
            done.append(target.name)
            if progress:
                progress(i + 1, people)
            continue
        char = build_character(subject, command)
        # the person's ``frames`` are spread evenly over all of its clips (every k-th 25 fps frame), not
        # the first seconds of the first one: pose variety is what pretraining needs
        total = len(sequence_motion(char, clips)[0])
        stride = max(1, total // frames)
        cfg = CaptureConfig(subject=subject.name, sequence="generic", motion=clips, frames=min(total, stride * frames),
                            views="0", ego_scale=ego_scale, outdoor=outdoor, seed=int(rng.integers(1 << 31)),
                            workers=workers, hmd=hmd, stride=stride, command=command)
        capture(cfg, target, None, char=char, look=look, lighting=lighting, style=style)
        done.append(target.name)
        if progress:
            progress(i + 1, people)
    index = {"people": done, "frames_per_person": frames, "seed": seed, "command": command}
    (out / "generic.json").write_text(json.dumps(index, indent=1))
    return index
