"""Streaming IKSolver speed on one core (issues #5, #23): ms per frame on noisy ground-truth joints,
alone, behind the causal MotionPrior (a live stream's ik stage) and as the ik stage runs an upload (the
windowed MotionPrior, shown the next frames it reads ahead).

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
import torch

from egoavatar.bundle import AvatarBundle
from egoavatar.headset import head_poses
from egoavatar.ik_solver import IKSolver
from egoavatar.motion_prior import MotionPrior, PriorState, prior_path, refined_confidence
from egoavatar.pipeline.stages import IKStage
from egoavatar.studio.capture import sequence_motion
from egoavatar.studio.mocap import SEQUENCES
from egoavatar.v1 import egoavatar_pb2 as pb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    bundle = AvatarBundle.open("s1")
    solver = IKSolver.from_bundle(bundle)
    theta, _ = sequence_motion(bundle.character(), SEQUENCES["test_hmd"])
    theta = theta[: a.frames + 20]
    gt = solver.keypoints(theta.astype(np.float64))
    head = head_poses(bundle.character(), torch.from_numpy(theta))
    rng = np.random.default_rng(0)
    joints = gt + rng.normal(scale=0.02, size=gt.shape)
    conf = (rng.random(gt.shape[:2]) > 0.1).astype(np.float64)
    prior = MotionPrior.load("causal", threads=1) if prior_path("causal").is_file() else None
    rows = {"streaming IK": None} | ({"causal MotionPrior + streaming IK": prior} if prior else {})
    out = {}
    for label, p in rows.items():
        sess, st = solver.session(), PriorState()
        ms, cpu = [], []
        for i in range(len(joints)):
            t, c = time.perf_counter(), time.process_time()
            j, cf = joints[i], conf[i]
            if p is not None:
                j, st = p.step(st, j, cf, head[i])
                cf = refined_confidence(cf)
            sess.step(j, cf)
            if i >= 20:  # the first frames: numba compilation, cold start
                ms.append(1e3 * (time.perf_counter() - t))
                cpu.append(1e3 * (time.process_time() - c))
        out["with_prior" if p else "ik"] = _report(label, ms, cpu)
    if prior_path("windowed").is_file():
        out["upload_stage"] = _upload_stage(joints, conf, head)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(out["ik"] | {"with_prior": out.get("with_prior"),
                                                  "upload_stage": out.get("upload_stage")}, indent=1))


def _upload_stage(joints: np.ndarray, conf: np.ndarray, head: np.ndarray) -> dict:
    """The ik stage on an upload: PoseDetections in (their length in the header), each shown its next frames."""
    stage, T = IKStage(), len(joints)
    msgs = []
    for i in range(T):
        m = pb.PoseDetections(header=pb.FrameHeader(avatar="s1", seq=i, flow=pb.LOSSLESS, stream_frames=T))
        m.joints_world[:] = joints[i].ravel().tolist()
        m.confidence[:] = conf[i].tolist()
        m.header.camera_to_world[:] = head[i].ravel().tolist()
        msgs.append(m)
    state, ms, cpu = None, [], []
    for i, m in enumerate(msgs):
        t, c = time.perf_counter(), time.process_time()
        _, state = stage.process_ahead(m, state, msgs[i + 1:i + 1 + stage.lookahead(m)])
        if i >= 20:
            ms.append(1e3 * (time.perf_counter() - t))
            cpu.append(1e3 * (time.process_time() - c))
    return _report("ik stage, upload (windowed MotionPrior, reads ahead) + streaming IK", ms, cpu)


def _report(label: str, ms: list[float], cpu: list[float]) -> dict:
    res = {"frames": len(ms), "ms_per_frame_median": float(np.median(ms)), "ms_per_frame_mean": float(np.mean(ms)),
           "ms_p95": float(np.percentile(ms, 95)), "cpu_ms_per_frame_median": float(np.median(cpu)), "threads": 1,
           "load_avg": os.getloadavg()}
    print(f"| {label}, 1 core | median {res['ms_per_frame_median']:.2f} ms | mean {res['ms_per_frame_mean']:.2f} ms "
          f"| p95 {res['ms_p95']:.2f} ms | CPU time median {res['cpu_ms_per_frame_median']:.2f} ms "
          f"| load {res['load_avg'][0]:.1f} |")
    return res

if __name__ == "__main__":
    main()
