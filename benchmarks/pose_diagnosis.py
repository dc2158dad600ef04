"""EgoPoseDetector diagnosis on a test_hmd dataset (docs/BENCHMARKS.md, issue #4): camera-frame MPJPE per
joint group and per clip, split into the direction error (the heatmap's 2D position, as the angle between
the predicted and true rays times the true distance) and the distance error along the ray.

Run: .venv/bin/python benchmarks/pose_diagnosis.py [--dataset data/s1_test_hmd_ego] [--model ONNX ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from egoavatar.bundle import AvatarBundle
from egoavatar.character.skeleton import KEYPOINT_GROUPS, KEYPOINT_NAMES
from egoavatar.dataset import StudioDataset
from egoavatar.pose_detector import EgoPoseDetector, generic_model_path


def group_of(name: str) -> str:
    i = KEYPOINT_NAMES.index(name)
    return next((g for g, idx in KEYPOINT_GROUPS.items() if i in idx), "other")


def diagnose(model: Path, dataset: Path, every: int, flip_test: bool | None = None) -> dict:
    det = EgoPoseDetector(model, threads=1, providers=["CPUExecutionProvider"], flip_test=flip_test)
    cam = StudioDataset(dataset).ego_camera
    joints_cam, _, c2w = StudioDataset(dataset).ego_joints()
    meta = json.loads((dataset / "dataset.json").read_text())
    stride = int(meta.get("stride", 1))
    frames = np.arange(0, len(joints_cam), every)
    pred = np.empty((len(frames), len(KEYPOINT_NAMES), 3))
    for k, i in enumerate(frames):
        bgr = cv2.imread(str(dataset / "images" / "ego" / f"{i:06d}.jpg"), cv2.IMREAD_COLOR)
        pred[k] = det.detect(np.ascontiguousarray(bgr[:, :, ::-1]), cam, c2w[i]).joints_cam
    gt = joints_cam[frames].astype(np.float64)
    err = np.linalg.norm(pred - gt, axis=-1) * 100  # [F, J] cm
    d_gt, d_pr = np.linalg.norm(gt, axis=-1), np.linalg.norm(pred, axis=-1)
    cos = np.clip((pred * gt).sum(-1) / np.maximum(d_gt * d_pr, 1e-9), -1, 1)
    direction = np.arccos(cos) * d_gt * 100  # cm at the true distance
    distance = np.abs(d_pr - d_gt) * 100
    groups = {}
    for g in [*KEYPOINT_GROUPS, "other"]:
        idx = [j for j, n in enumerate(KEYPOINT_NAMES) if group_of(n) == g]
        if idx:
            groups[g] = {"mpjpe_cm": float(err[:, idx].mean()), "direction_cm": float(direction[:, idx].mean()),
                         "distance_cm": float(distance[:, idx].mean())}
    clips = {}
    for c in meta.get("clips", []):
        lo, hi = c["start"] // stride, (c["start"] + c["frames"]) // stride
        m = (frames >= lo) & (frames < hi)
        if m.any():
            clips[c["clip"]] = float(err[m].mean())
    return {"model": str(model), "flip_test": det.flip_test, "frames": len(frames), "mpjpe_cm": float(err.mean()),
            "direction_cm": float(direction.mean()), "distance_cm": float(distance.mean()),
            "groups": groups, "clips": clips}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", type=Path, default=Path("data/s1_test_hmd_ego"))
    p.add_argument("--model", type=Path, action="append", help="ONNX detector(s); default: generic + S1's")
    p.add_argument("--every", type=int, default=2)
    p.add_argument("--json", type=Path)
    p.add_argument("--no-flip-test", action="store_true",
                   help="one network pass per frame (default: as each model was made to run, usually the flip test)")
    args = p.parse_args()
    models = args.model or [generic_model_path(), AvatarBundle.open("s1").path("pose_detector")]
    out = [diagnose(m, args.dataset, args.every, False if args.no_flip_test else None) for m in models]
    for r in out:
        print(f"\n{r['model']} (flip test {'on' if r['flip_test'] else 'off'}): MPJPE {r['mpjpe_cm']:.2f} cm (direction {r['direction_cm']:.2f}, "
              f"distance {r['distance_cm']:.2f}) over {r['frames']} frames")
        print("| joints | MPJPE | direction | distance |\n|---|---|---|---|")
        for g, v in r["groups"].items():
            print(f"| {g} | {v['mpjpe_cm']:.2f} | {v['direction_cm']:.2f} | {v['distance_cm']:.2f} |")
        print("clips: " + ", ".join(f"{c} {v:.2f}" for c, v in r["clips"].items()))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
