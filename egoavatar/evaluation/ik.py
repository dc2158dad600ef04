"""The IKSolver's evaluation on a studio capture (``egoavatar eval ik``): MPJPE and jitter on noisy ground-truth
joints and on the detector's joints, with the MotionPrior (causal, windowed) and without, and without E_Reg.

A parted capture (protocol 2) is read as its 25 fps sequences: every chunk whose phases are all finished,
interleaved (``dataset.full_rate_sequences``); each is its own stream (the IK session and the prior's window
start afresh), and the figures are means over all their frames."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from egoavatar.bundle import AvatarBundle
from egoavatar.character.skeleton import KEYPOINT_GROUPS
from egoavatar.dataset import StudioDataset, full_rate_sequences, interleave
from egoavatar.errors import InvalidInputError
from egoavatar.evaluation.detections import detector_joints
from egoavatar.evaluation.metrics import acceleration
from egoavatar.ik_solver import IKSolver
from egoavatar.motion_prior import MODES, MotionPrior, prior_path, refined_confidence

GROUPS = {"knees": KEYPOINT_GROUPS["knees"], "ankles_toes": KEYPOINT_GROUPS["ankles/toes"]}


def _sequences(avatar: str, dataset: Path, joints: str) -> list[dict[str, np.ndarray]]:
    """Each 25 fps sequence's ground truth (gt, head) and, unless ``joints`` is gt-noisy, detections (dj, dc)."""
    groups = full_rate_sequences(dataset)
    if joints not in ("gt-noisy", "detector") and len(groups) > 1:
        raise InvalidInputError("an .npz of joints needs a single studio dataset, not a parted capture")
    out = []
    for group in groups:
        ms = [StudioDataset(p).motion() for p in group]
        seq = {"gt": interleave([m["joints_world"] for m in ms]).astype(np.float64),
               "head": interleave([m["head_pose"] for m in ms]).astype(np.float64)}
        if joints != "gt-noisy":
            dets = [np.load(detector_joints(avatar, p) if joints == "detector" else joints) for p in group]
            seq["dj"] = interleave([d["joints_world"] for d in dets]).astype(np.float64)
            seq["dc"] = interleave([d["confidence"] for d in dets]).astype(np.float64)
            if seq["dj"].shape != seq["gt"].shape:
                raise InvalidInputError(f"joints {seq['dj'].shape} do not match the capture's {seq['gt'].shape}")
        # a merged parted capture (studio merge-parts) holds its chunks one after another: each its own stream
        segments = StudioDataset(group[0]).segments if len(group) == 1 else [slice(0, len(seq["gt"]))]
        out += [{k: v[sl] for k, v in seq.items()} for sl in segments]
    return out


def noisy_joints(gt: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The noisy ground truth of `eval ik`: joints [T, 25, 3] + 2 cm Gaussian noise per axis, and confidences
    [T, 25] with 10 % of the joints dropped (0; the others 1)."""
    noisy = gt + rng.normal(scale=0.02, size=gt.shape)
    return noisy, (rng.random(gt.shape[:2]) > 0.10).astype(np.float64)


def eval_ik(avatar: str, dataset: Path, joints: str = "gt-noisy", seed: int = 0, prior: str = "on") -> dict:
    """MPJPE of IK on a studio dataset or parted capture, on noisy GT joints (and the detector's joints unless
    ``joints`` is gt-noisy: ``detector`` runs the bundle's, or an .npz): with the causal MotionPrior (the
    pipeline's), the windowed one, without the prior, and without E_Reg."""
    seqs = _sequences(avatar, Path(dataset), joints)
    solver = IKSolver.from_bundle(AvatarBundle.open(avatar))
    priors = {} if prior == "off" else {mode: MotionPrior.load(mode) for mode in MODES if prior_path(mode).is_file()}
    rng = np.random.default_rng(seed)
    for sq in seqs:
        sq["noisy"], sq["noisy_conf"] = noisy_joints(sq["gt"], rng)
    out: dict = {"frames": sum(len(sq["gt"]) for sq in seqs), "sequences": len(seqs), "motion_prior": sorted(priors),
                 "jitter_cm_per_frame_gt": float(np.concatenate([acceleration(sq["gt"]) for sq in seqs]).mean())}

    def run(s: IKSolver, key: str, mode: str | None) -> tuple[float, float, float, np.ndarray]:
        errs, accs, seconds = [], [], 0.0
        for sq in seqs:
            j, c = (sq["noisy"], sq["noisy_conf"]) if key == "noisy" else (sq["dj"], sq["dc"])
            if mode is not None:
                j, c = priors[mode].refine(j, c, sq["head"]), refined_confidence(c, s.config.min_valid_joints)
            sess = s.session()
            t = time.perf_counter()
            kp = np.stack([sess.step(j[i], c[i]).keypoints[0] for i in range(len(j))])
            seconds += time.perf_counter() - t
            errs.append(np.linalg.norm(kp - sq["gt"], axis=-1) * 100)
            accs.append(acceleration(kp))
        e = np.concatenate(errs)
        return float(e.mean()), float(np.concatenate(accs).mean()), 1e3 * seconds / len(e), e

    no_reg = IKSolver.__new__(IKSolver)
    no_reg.__dict__.update(solver.__dict__)
    no_reg.config = replace(solver.config, w_reg=0.0)
    main = "causal" if "causal" in priors else None
    err, jit, ms, _ = run(solver, "noisy", main)
    out["mpjpe_cm_gt_joints_noisy"], out["jitter_cm_per_frame_gt_joints_noisy"], out["ms_per_frame_streaming"] = err, jit, ms
    out["mpjpe_cm_gt_joints_noisy_without_reg"] = run(no_reg, "noisy", main)[0]
    if priors:
        out["mpjpe_cm_gt_joints_noisy_without_prior"], out["jitter_cm_per_frame_gt_joints_noisy_without_prior"] = \
            run(solver, "noisy", None)[:2]
        if "windowed" in priors:
            out["mpjpe_cm_gt_joints_noisy_windowed"], out["jitter_cm_per_frame_gt_joints_noisy_windowed"] = \
                run(solver, "noisy", "windowed")[:2]
    if joints != "gt-noisy":
        e_det = np.concatenate([np.linalg.norm(sq["dj"] - sq["gt"], axis=-1) * 100 for sq in seqs])
        out["mpjpe_cm_detector"] = float(e_det.mean())
        rows = {"": main, "_without_prior": None} | ({"_windowed": "windowed"} if "windowed" in priors else {})
        for suffix, mode in rows.items():
            if suffix == "_without_prior" and not priors:
                continue
            e_mean, jit, _, e = run(solver, "det", mode)
            out[f"mpjpe_cm{suffix}"], out[f"jitter_cm_per_frame{suffix}"] = e_mean, jit
            for g, idx in GROUPS.items():
                out[f"{g}_cm{suffix}"] = float(e[:, idx].mean())
        for g, idx in GROUPS.items():
            out[f"{g}_cm_detector"] = float(e_det[:, idx].mean())
        out["mpjpe_cm_without_reg"] = run(no_reg, "det", main)[0]
    return out
