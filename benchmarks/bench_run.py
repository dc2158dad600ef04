"""`egoavatar run` in-process (issue #10): frames/s and per-stage ms at a preset on the sample clip.

Run: .venv/bin/python benchmarks/bench_run.py [--frames 100] [--preset realtime] [--views front] [--mode both] [--json OUT]
The first 5 frames (model loading, compilation) are not counted; both modes (one frame at a time, and the
stages overlapped in threads as `egoavatar run` does) in one run; names the stage that bounds throughput, and one
frame at a time also each stage's CPU ms (the process's, all threads, over the stage's span)."""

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
    ap.add_argument("--mode", choices=("both", "overlapped", "sequential"), default="both",
                    help="overlapped: the stages in threads, as `egoavatar run` does; sequential: one frame at a time")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    poses = read_head_pose_csv(SAMPLE / "head_pose.csv")
    views, warm = a.views.split(","), 5
    frames = [rgb for _, (rgb, _fps) in zip(range(a.frames + warm), read_video(SAMPLE / "ego.mp4"), strict=False)]
    pipe = EmbeddedPipeline("s1", views, a.preset)
    root = REST_ROOT
    for seq in range(warm):  # model loading and compilation, not counted
        root = np.asarray(pipe.frame(seq, frames[seq], poses[seq], root).frame.theta[:3]) + REST_ROOT
    res = {"frames": a.frames, "preset": a.preset, "views": a.views}
    for mode in ("sequential", "overlapped") if a.mode == "both" else (a.mode,):
        run = EmbeddedPipeline("s1", views, a.preset, stages=pipe.stages)  # a new session on the loaded models
        t0 = time.perf_counter()
        if mode == "sequential":
            root, results = REST_ROOT, []
            for seq in range(warm, warm + a.frames):
                results.append(r := run.frame(seq, frames[seq], poses[seq], root))
                if r.WhichOneof("result") == "frame":
                    root = np.asarray(r.frame.theta[:3]) + REST_ROOT
        else:
            results = list(run.stream(zip(frames[warm:], poses[warm:warm + a.frames], strict=True)))
        fps = a.frames / (time.perf_counter() - t0)
        bad = [r.error.message for r in results if r.WhichOneof("result") != "frame"]
        if bad:
            raise SystemExit(f"{mode}: {len(bad)} frames failed: {bad[0]}")
        stages = run.times.summary()
        bound = max(stages, key=stages.get)
        res[mode] = {"frames_per_s": fps, "ms_per_stage": stages, "bounding_stage": bound,
                     "load_avg": os.getloadavg()}
        cpu = ""
        if mode == "sequential":  # one frame at a time: the process's CPU over a stage's span is that stage's
            res[mode]["cpu_ms_per_stage"] = run.times.summary(cpu=True)
            cpu = "; CPU ms per stage " + ", ".join(f"{k} {v:.1f}" for k, v in res[mode]["cpu_ms_per_stage"].items()) \
                + f" (sum {sum(res[mode]['cpu_ms_per_stage'].values()):.1f})"
        print(f"egoavatar run ({a.preset}, views {a.views}, {mode}): {fps:.2f} frames/s over {a.frames} frames; "
              "ms per stage " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items())
              + f"; bounded by {bound}{cpu}; load {res[mode]['load_avg'][0]:.1f}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
