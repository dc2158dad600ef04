"""MotionPrior ablation per joint group (issue #23): detector, IK without the prior, the prior alone and
prior + IK (causal and windowed), and blends of prior and detector before the IK.

Run: .venv/bin/python benchmarks/prior_ablation.py --avatar s1 --dataset data/s1_prior_val [--json OUT]
(choose on a validation capture such as data/s1_prior_val; a test capture only reports)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from egoavatar.bundle import AvatarBundle
from egoavatar.character.skeleton import KEYPOINT_GROUPS
from egoavatar.dataset import StudioDataset
from egoavatar.evaluation.paper import stream_ik
from egoavatar.ik_solver import IKSolver
from egoavatar.motion_prior import MODES, MotionPrior, prior_path, refined_confidence
from egoavatar.training.motion_prior import detections


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--avatar", default="s1")
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--blends", default="0.5,0.75", help="weights of the causal prior against the detector")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    m = StudioDataset(a.dataset).motion()
    gt, head = m["joints_world"].astype(np.float64), m["head_pose"].astype(np.float64)
    bundle = AvatarBundle.open(a.avatar)
    det = detections(bundle.path("pose_detector"), a.dataset, log=lambda m: None)
    dj, dc = det["joints"].astype(np.float64), det["conf"].astype(np.float64)
    solver = IKSolver.from_bundle(bundle)
    rows: dict[str, np.ndarray] = {"detector": dj, "IK without the prior": solver.keypoints(stream_ik(solver, dj, dc))}
    for mode in MODES:
        if not prior_path(mode).is_file():
            continue
        prior = MotionPrior.load(mode)
        refined = prior.refine(dj, dc, head, blend=1.0)
        rows[f"{mode} prior alone"] = refined
        for w in sorted({1.0, prior.blend, *(float(x) for x in a.blends.split(",") if x)}, reverse=True):
            theta = stream_ik(solver, prior.refine(dj, dc, head, blend=w),
                              refined_confidence(dc, solver.config.min_valid_joints))
            rows[f"{mode} prior {w:g} + detector {1 - w:g}, + IK" + (" (the model's)" if w == prior.blend else "")] = \
                solver.keypoints(theta)
        theta = stream_ik(solver, prior.refine(dj, dc, head), dc)
        rows[f"{mode} prior + IK with the detector's confidences"] = solver.keypoints(theta)
    table: dict[str, dict[str, float]] = {}
    for name, kp in rows.items():
        e = np.linalg.norm(np.nan_to_num(kp) - gt, axis=-1) * 100
        table[name] = {"all": float(e.mean()), **{g: float(e[:, idx].mean()) for g, idx in KEYPOINT_GROUPS.items()}}
    groups = ["all", *KEYPOINT_GROUPS]
    print(f"MPJPE (cm), {a.dataset} ({len(gt)} frames), avatar {a.avatar}\n")
    print("| | " + " | ".join(groups) + " |")
    print("|---" * (len(groups) + 1) + "|")
    for name, r in table.items():
        print(f"| {name} | " + " | ".join(f"{r[g]:.2f}" for g in groups) + " |")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(table, indent=1))


if __name__ == "__main__":
    main()
