"""Compile and cache the numba kernels once, at install time (`make setup` runs ``python -m egoavatar.warmup``).

The IK solver's, the silhouette renderer's and the splatting rasteriser's kernels are ``cache=True``
numba functions: the first process that calls them compiles them (tens of seconds on 2 cores) and
writes the machine code next to the sources (``__pycache__``); every later process loads it. Without
this step the first `make demo` on a fresh clone spends that compile inside its first frames and
reports a frame rate well below the warm one. The warm-up runs the embedded pipeline (realtime preset,
pinhole and fisheye views, as the demo) over the first frames of the committed sample clip.
"""

from __future__ import annotations

import time
from itertools import islice

import numpy as np

from egoavatar.paths import assets_dir

SAMPLE = "samples/s1_test_hmd"


def compile_kernels(frames: int = 3, avatar: str = "s1") -> float:
    """Run ``frames`` frames of the sample through the pipeline (pinhole and fisheye views) -> seconds taken."""
    from egoavatar.pipeline.embedded import EmbeddedPipeline, read_video
    from egoavatar.studio.capture import read_head_pose_csv

    t0 = time.perf_counter()
    sample = assets_dir() / SAMPLE
    poses = read_head_pose_csv(sample / "head_pose.csv")
    pipe = EmbeddedPipeline(avatar, ["front", "orbit", "ego"], "realtime")
    root = np.array([0.0, 0.9, 0.0])
    for seq, (rgb, _fps) in enumerate(islice(read_video(sample / "ego.mp4"), frames)):
        res = pipe.frame(seq, rgb, poses[seq], root)
        if res.WhichOneof("result") != "frame":
            raise RuntimeError(f"warm-up frame {seq} failed: {res.error.message}")
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"numba kernels compiled and cached in {compile_kernels():.0f} s")
