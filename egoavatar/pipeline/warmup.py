"""Compile and cache the numba kernels once, at install time (`make setup` runs ``python -m egoavatar.pipeline.warmup``),
and warm a stage service up before it reports ready (``warm_stage``).

The IK solver's, the silhouette renderer's and the splatting rasteriser's kernels are ``cache=True``
numba functions: the first process that calls them compiles them (tens of seconds on 2 cores) and
writes the machine code next to the sources (``__pycache__``); every later process loads it. Without
this step the first `make demo` on a fresh clone spends that compile inside its first frames and
reports a frame rate well below the warm one. The warm-up runs the embedded pipeline (realtime preset,
pinhole and fisheye views, as the demo) over the first frames of the committed sample clip.

A stage service runs the same frames through its upstream stages and its own stage object before its
health check says SERVING (``EGOAVATAR_WARMUP``: the avatars to load, default ``s1``): the avatar's
models are loaded and the kernels are in memory, so the first real frame does not pay seconds (or, on
a machine without the cache, a minute of compilation) while a job's result timeout is running.
"""

from __future__ import annotations

import os
import shutil
import time
from itertools import islice
from pathlib import Path

from egoavatar.head_pose import read_head_pose_csv
from egoavatar.paths import assets_dir
from egoavatar.pipeline.embedded import EmbeddedPipeline
from egoavatar.pipeline.messages import STAGE_ORDER
from egoavatar.pipeline.stages import make_stage
from egoavatar.video import read_video
from egoavatar.views import REST_ROOT

SAMPLE = "samples/s1_test_hmd"
VIEWS = ["front", "orbit", "ego"]  # pinhole and fisheye kernels, as the demo and the web page ask for


def _run_sample(pipe, frames: int, session: str) -> None:
    """The first ``frames`` frames of the committed sample through ``pipe`` (an EmbeddedPipeline)."""
    sample = assets_dir() / SAMPLE
    poses = read_head_pose_csv(sample / "head_pose.csv")
    for seq, (rgb, _fps) in enumerate(islice(read_video(sample / "ego.mp4"), frames)):
        msg = pipe.ego_frame(seq, rgb, poses[seq], REST_ROOT)
        msg.header.session_id = session
        _, err = pipe.run(msg)
        if err is not None:
            raise RuntimeError(f"warm-up frame {seq} of {pipe.avatar} failed at {err.error.stage}: {err.error.message}")


def compile_kernels(frames: int = 3, avatar: str = "s1") -> float:
    """Run ``frames`` frames of the sample through the pipeline (pinhole and fisheye views) -> seconds taken."""
    t0 = time.perf_counter()
    _run_sample(EmbeddedPipeline(avatar, VIEWS, "realtime"), frames, f"warmup-{avatar}")
    return time.perf_counter() - t0


def warm_stage(stage, avatars: list[str], frames: int = 2) -> float:
    """Run ``frames`` sample frames per avatar through the stages before ``stage`` (made here, dropped after)
    and through ``stage`` itself (the service's object: its avatar cache keeps the models) -> seconds taken.
    Raises what the pipeline raises (an unknown avatar: NotFoundError)."""
    t0 = time.perf_counter()
    upstream = STAGE_ORDER[:STAGE_ORDER.index(stage.name)]
    stages = {n: make_stage(n, max_avatars=1, ort_threads=1) for n in upstream} | {stage.name: stage}
    for avatar in avatars:
        _run_sample(EmbeddedPipeline(avatar, VIEWS, "realtime", stages=stages), frames, f"warmup-{avatar}")
    return time.perf_counter() - t0


def seed_numba_cache() -> bool:
    """Copy the image's prebuilt kernels (EGOAVATAR_NUMBA_SEED, compiled at build time) into an empty
    NUMBA_CACHE_DIR (a container's tmpfs: numba only uses a writable cache) -> whether it copied. Call it before
    numba compiles anything: each container then starts without compiling."""
    seed, cache = os.environ.get("EGOAVATAR_NUMBA_SEED"), os.environ.get("NUMBA_CACHE_DIR")
    if not seed or not cache or not Path(seed).is_dir() or (Path(cache).is_dir() and any(Path(cache).iterdir())):
        return False
    shutil.copytree(seed, cache, dirs_exist_ok=True)
    return True


if __name__ == "__main__":
    print(f"numba kernels compiled and cached in {compile_kernels():.0f} s")
