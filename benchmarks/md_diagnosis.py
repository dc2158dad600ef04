"""MotionDeformer diagnosis on S1 test_hmd with detector + IK motion (docs/BENCHMARKS.md, issue #6): P2SD
without the EgoDeformer of LBS and of the MotionDeformer, with the MotionDeformer's velocity inputs zeroed
(static windows), for ground-truth θ, and per body part (every 4th frame, head excluded from the total).

Run: .venv/bin/python benchmarks/md_diagnosis.py [--dataset data/s1_test_hmd]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from egoavatar.bundle import AvatarBundle
from egoavatar.character import skeleton as S
from egoavatar.dataset import StudioDataset
from egoavatar.evaluation.detections import detector_joints
from egoavatar.evaluation.geometry import SurfaceDistance
from egoavatar.evaluation.paper import stream_ik
from egoavatar.ik_solver import IKSolver
from egoavatar.motion_deformer import MotionDeformer, motion_windows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", type=Path, default=Path("data/s1_test_hmd"))
    p.add_argument("--avatar", default="s1")
    p.add_argument("--every", type=int, default=4)
    args = p.parse_args()
    torch.set_num_threads(1)
    t0 = time.time()
    bundle = AvatarBundle.open(args.avatar)
    char = bundle.character()
    data = StudioDataset(args.dataset)
    det = np.load(detector_joints(args.avatar, args.dataset))
    motion, meshes = data.motion(), data.meshes()
    theta = stream_ik(IKSolver.from_bundle(bundle), det["joints_world"], det["confidence"]).astype(np.float32)
    p2s = SurfaceDistance(data.body_faces(char), meshes["body_vertices"].shape[1])
    parts = char.template.parts.numpy()
    keep = parts != S.PARTS.index("head")
    frames = np.arange(0, len(theta), args.every)
    truth = meshes["body_vertices"]
    md = MotionDeformer.from_bundle(bundle, threads=1)

    def run_md(windows: np.ndarray) -> np.ndarray:
        return np.concatenate([md(windows[i:i + 64])["vertices"] for i in range(0, len(windows), 64)])

    def distances(v: np.ndarray) -> np.ndarray:  # [frames, V] cm
        return np.stack([np.asarray(p2s(v[t], truth[t])) for t in frames]) * 100

    gt = motion["theta"].astype(np.float32)
    rows = {"lbs": char.pose_clip(theta), "motion_deformer": run_md(motion_windows(torch.from_numpy(theta)).numpy()),
            "motion_deformer, velocities zeroed": run_md(np.repeat(theta[:, None], 3, 1)),
            "gt θ: lbs": char.pose_clip(gt), "gt θ: motion_deformer": run_md(motion_windows(torch.from_numpy(gt)).numpy())}
    d = {k: distances(v) for k, v in rows.items()}
    print(f"S1 test_hmd, {len(frames)} frames, detector + IK motion ({time.time() - t0:.0f} s)")
    print("| row | P2SD cm (head excluded) |\n|---|---|")
    for k, x in d.items():
        print(f"| {k} | {x[:, keep].mean():.3f} |")
    print("\n| part | lbs | motion_deformer |\n|---|---|---|")
    for pi, name in enumerate(S.PARTS):
        sel = parts == pi
        if sel.any():
            print(f"| {name} | {d['lbs'][:, sel].mean():.3f} | {d['motion_deformer'][:, sel].mean():.3f} |")


if __name__ == "__main__":
    main()
