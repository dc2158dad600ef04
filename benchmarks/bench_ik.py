"""Streaming IKSolver speed on one core (issue #5): ms per frame on noisy ground-truth joints.

Run: NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/bench_ik.py [--frames 400] [--json OUT]
The motion is the S1 test_hmd clips retargeted (no rendering needed), 2 cm noise, 10 % dropped joints;
the first 20 frames (numba compilation, cold start) are not timed. Wall clock and the process CPU
time are both reported: on a shared machine the CPU time is what an idle core would take."""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np

from egoavatar.bundle import AvatarBundle
from egoavatar.cli.ik import load_solver
from egoavatar.studio.capture import sequence_motion
from egoavatar.studio.mocap import SEQUENCES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    solver = load_solver("s1")
    theta, _ = sequence_motion(AvatarBundle.open("s1").character(), SEQUENCES["test_hmd"])
    gt = solver.keypoints(theta[: a.frames + 20].astype(np.float64))
    rng = np.random.default_rng(0)
    joints = gt + rng.normal(scale=0.02, size=gt.shape)
    conf = (rng.random(gt.shape[:2]) > 0.1).astype(np.float64)
    sess = solver.session()
    for i in range(20):
        sess.step(joints[i], conf[i])
    ms, cpu = [], []
    for i in range(20, len(joints)):
        t, c = time.perf_counter(), time.process_time()
        sess.step(joints[i], conf[i])
        ms.append(1e3 * (time.perf_counter() - t))
        cpu.append(1e3 * (time.process_time() - c))
    res = {"frames": len(ms), "ms_per_frame_median": float(np.median(ms)), "ms_per_frame_mean": float(np.mean(ms)),
           "ms_p95": float(np.percentile(ms, 95)), "cpu_ms_per_frame_median": float(np.median(cpu)), "threads": 1,
           "load_avg": os.getloadavg()}
    print(f"| streaming IK, 1 core | median {res['ms_per_frame_median']:.2f} ms | mean {res['ms_per_frame_mean']:.2f} ms "
          f"| p95 {res['ms_p95']:.2f} ms | CPU time median {res['cpu_ms_per_frame_median']:.2f} ms "
          f"| load {res['load_avg'][0]:.1f} |")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
