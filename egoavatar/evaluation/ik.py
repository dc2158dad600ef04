"""The IKSolver's evaluation on a studio capture (``egoavatar eval ik``): MPJPE and jitter on noisy ground-truth
joints and on the detector's joints, with the MotionPrior (causal, windowed) and without, and without E_Reg."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from egoavatar.bundle import AvatarBundle
from egoavatar.character.skeleton import KEYPOINT_GROUPS
from egoavatar.dataset import StudioDataset
from egoavatar.ik_solver import IKSolver
from egoavatar.motion_prior import MODES, MotionPrior, prior_path, refined_confidence

GROUPS = {"knees": KEYPOINT_GROUPS["knees"], "ankles_toes": KEYPOINT_GROUPS["ankles/toes"]}


def eval_ik(avatar: str, dataset: Path, joints: str = "gt-noisy", seed: int = 0, prior: str = "on") -> dict:
    """MPJPE of IK on a studio dataset, on noisy GT joints (and detector joints when given): with the causal
    MotionPrior (the pipeline's), the windowed one, without the prior, and without E_Reg."""
    m = StudioDataset(dataset).motion()
    gt = m["joints_world"].astype(np.float64)
    head = m["head_pose"].astype(np.float64)
    solver = IKSolver.from_bundle(AvatarBundle.open(avatar))
    priors = {} if prior == "off" else {mode: MotionPrior.load(mode) for mode in MODES if prior_path(mode).is_file()}
    rng = np.random.default_rng(seed)
    noisy = gt + rng.normal(scale=0.02, size=gt.shape)
    conf = (rng.random(gt.shape[:2]) > 0.10).astype(np.float64)  # 10 % of the joints dropped
    conf = conf * 0.5 + 0.5 * (conf > 0)
    out: dict = {"frames": len(gt), "motion_prior": sorted(priors),
                 "jitter_cm_per_frame_gt": float(np.linalg.norm(gt[2:] - 2 * gt[1:-1] + gt[:-2], axis=-1).mean() * 100)}

    def run(s: IKSolver, j, c, mode: str | None) -> tuple[float, float, float, np.ndarray]:
        if mode is not None:
            j, c = priors[mode].refine(j, c, head), refined_confidence(c, s.config.min_valid_joints)
        sess = s.session()
        t = time.perf_counter()
        kp = np.stack([sess.step(j[i], c[i]).keypoints[0] for i in range(len(j))])
        ms = 1e3 * (time.perf_counter() - t) / len(j)
        e = np.linalg.norm(kp - gt, axis=-1) * 100
        jitter = np.linalg.norm(kp[2:] - 2 * kp[1:-1] + kp[:-2], axis=-1).mean() * 100
        return float(e.mean()), float(jitter), ms, e

    no_reg = IKSolver.__new__(IKSolver)
    no_reg.__dict__.update(solver.__dict__)
    no_reg.config = replace(solver.config, w_reg=0.0)
    main = "causal" if "causal" in priors else None
    err, jit, ms, _ = run(solver, noisy, conf, main)
    out["mpjpe_cm_gt_joints_noisy"], out["jitter_cm_per_frame_gt_joints_noisy"], out["ms_per_frame_streaming"] = err, jit, ms
    out["mpjpe_cm_gt_joints_noisy_without_reg"] = run(no_reg, noisy, conf, main)[0]
    if priors:
        out["mpjpe_cm_gt_joints_noisy_without_prior"], out["jitter_cm_per_frame_gt_joints_noisy_without_prior"] = \
            run(solver, noisy, conf, None)[:2]
        if "windowed" in priors:
            out["mpjpe_cm_gt_joints_noisy_windowed"], out["jitter_cm_per_frame_gt_joints_noisy_windowed"] = \
                run(solver, noisy, conf, "windowed")[:2]
    if joints not in ("gt-noisy",):
        det = np.load(joints)
        dj, dc = det["joints_world"], det["confidence"]
        e_det = np.linalg.norm(dj - gt, axis=-1) * 100
        out["mpjpe_cm_detector"] = float(e_det.mean())
        rows = {"": main, "_without_prior": None} | ({"_windowed": "windowed"} if "windowed" in priors else {})
        for suffix, mode in rows.items():
            if suffix == "_without_prior" and not priors:
                continue
            e_mean, jit, _, e = run(solver, dj, dc, mode)
            out[f"mpjpe_cm{suffix}"], out[f"jitter_cm_per_frame{suffix}"] = e_mean, jit
            for g, idx in GROUPS.items():
                out[f"{g}_cm{suffix}"] = float(e[:, idx].mean())
        for g, idx in GROUPS.items():
            out[f"{g}_cm_detector"] = float(e_det[:, idx].mean())
        out["mpjpe_cm_without_reg"] = run(no_reg, dj, dc, main)[0]
    return out
