"""The causal MotionPrior with L frames of look-ahead, probed without training one (issue #23): the committed
windowed network (trained with a video's end flagged as padding) with only L frames after each frame real and
the rest flagged padding, blended as the priors are, + IK, against the committed causal prior; on the detector's
joints and on noisy ground truth (2 cm per axis, 10 % dropped, as `eval ik`).

Run: .venv/bin/python benchmarks/prior_lookahead.py --dataset data/s1_prior_val [--avatar s1] [--lookahead 0 1 2 4]
(a validation capture: this chooses nothing on a test)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from prior_ablation import load_capture, print_table, scores

from egoavatar.evaluation.ik import noisy_joints
from egoavatar.evaluation.paper import stream_ik
from egoavatar.ik_solver import IKSolver
from egoavatar.motion_prior import MotionPrior, blend_refined, joint_blend, refined_confidence

BLENDS = ((0.6, 0.85), (0.5, 0.85), (0.7, 0.9))  # (blend, legs' blend): around both priors' chosen settings


def truncated(prior: MotionPrior, joints: np.ndarray, conf: np.ndarray, head: np.ndarray,
              lookahead: int) -> np.ndarray:  # [T, 25, 3], [T, 25], [T, 4, 4] -> [T, 25, 3]
    """The windowed network's joints of every frame, its window's frames after frame t + L flagged padding."""
    T, W, ref = len(joints), prior.window, prior.ref
    out = np.empty_like(joints)
    for s in range(0, T, 256):
        fr = np.arange(s, min(T, s + 256))
        last = np.minimum(fr + lookahead, T - 1)[:, None]
        pos = fr[:, None] - ref + np.arange(W)[None]  # [B, W]
        present = ((pos >= 0) & (pos <= last)).astype(np.float32)
        idx = np.clip(pos, 0, last)
        out[fr] = prior.run_windows(joints[idx], conf[idx], head[idx], present)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--avatar", default="s1")
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--lookahead", type=int, nargs="+", default=[0, 1, 2, 4])
    a = ap.parse_args()
    gt, head, dj, dc, bundle = load_capture(a.avatar, a.dataset)
    solver = IKSolver.from_bundle(bundle)
    causal, windowed = MotionPrior.load("causal"), MotionPrior.load("windowed")
    for name, (J, C) in {"the detector's joints": (dj, dc), "noisy ground truth": noisy_joints(gt, np.random.default_rng(0))}.items():
        ik_conf = refined_confidence(C, solver.config.min_valid_joints)
        rows = {"IK without the prior": solver.keypoints(stream_ik(solver, J, C)),
                "causal prior (committed) + IK": solver.keypoints(stream_ik(solver, causal.refine(J, C, head), ik_conf))}
        for L in a.lookahead:
            net = truncated(windowed, J, C, head, L)
            for w, wl in BLENDS:
                blended = blend_refined(net, J, C, joint_blend(w, wl))
                rows[f"windowed network, look-ahead {L}, blend {w:g} / legs {wl:g}, + IK"] = \
                    solver.keypoints(stream_ik(solver, blended, ik_conf))
        print_table(f"MPJPE (cm) on {name}, {a.dataset} ({len(gt)} frames), avatar {a.avatar}", scores(rows, gt))


if __name__ == "__main__":
    main()
