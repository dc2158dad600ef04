"""`egoavatar run` in-process (issue #10): frames/s and per-stage ms at a preset on the sample clip.

Run: .venv/bin/python benchmarks/bench_run.py [--frames 100] [--preset realtime] [--views front] [--json OUT]
The first 5 frames (model loading, compilation) are not counted; names the stage that bounds throughput."""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from egoavatar.head_pose import read_head_pose_csv
from egoavatar.pipeline.embedded import EmbeddedPipeline
from egoavatar.video import read_video
from egoavatar.views import REST_ROOT

SAMPLE = Path(__file__).resolve().parents[1] / "assets" / "samples" / "s1_test_hmd"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--preset", default="realtime")
    ap.add_argument("--views", default="front")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    poses = read_head_pose_csv(SAMPLE / "head_pose.csv")
    pipe = EmbeddedPipeline("s1", a.views.split(","), a.preset)
    root, warm, t0 = REST_ROOT, 5, None
    for seq, (rgb, _fps) in enumerate(read_video(SAMPLE / "ego.mp4")):
        if seq == warm:
            t0 = time.perf_counter()
            pipe.times.ms = {k: [] for k in pipe.times.ms}
        if seq >= a.frames + warm:
            break
        res = pipe.frame(seq, rgb, poses[seq], root)
        if res.WhichOneof("result") != "frame":
            raise SystemExit(f"frame {seq}: {res.error.message}")
        root = np.asarray(res.frame.theta[:3]) + REST_ROOT
    n = seq - warm
    fps = n / (time.perf_counter() - t0)
    stages = pipe.times.summary()
    bound = max(stages, key=stages.get)
    res = {"frames": n, "frames_per_s": fps, "ms_per_stage": stages, "bounding_stage": bound, "preset": a.preset,
           "views": a.views, "load_avg": os.getloadavg()}
    print(f"egoavatar run ({a.preset}, views {a.views}): {fps:.2f} frames/s over {n} frames; ms per stage "
          + ", ".join(f"{k} {v:.1f}" for k, v in stages.items()) + f"; bounded by {bound}; load {res['load_avg'][0]:.1f}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
