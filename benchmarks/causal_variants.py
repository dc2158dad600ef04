"""The causal MotionPrior without retraining (issue #23): variants of how its output and input are used, each
+ IK, on the detector's joints and on noisy ground truth (2 cm per axis, 10 % dropped, as `eval ik`).

Run: .venv/bin/python benchmarks/causal_variants.py --avatar s1 --dataset data/s1_prior_val [--json OUT]
(a validation capture: this chooses nothing on a test).

Variants, each at the committed blends:
- feedback m: the window's past frames hold m · the prior's blended joints + (1 − m) · the detector's (the
  network sees its own, cleaner past);
- confidence blend c0: the detector's share of a joint scales with its confidence, min(1, conf / c0);
- drop τ: joints under confidence τ count as missing (the prior fills them);
- alpha-beta a/b [clip]: a constant-velocity filter over the blended joints (no lag at constant speed, unlike a
  low-pass); with clip, residuals above it (metres) pass through."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from prior_ablation import load_capture, print_table, scores

from egoavatar.evaluation.ik import noisy_joints
from egoavatar.evaluation.paper import stream_ik
from egoavatar.ik_solver import IKSolver
from egoavatar.motion_prior import MotionPrior, blend_refined, refined_confidence


def feedback(prior: MotionPrior, joints: np.ndarray, conf: np.ndarray, head: np.ndarray,
             mix: float) -> np.ndarray:  # [T, 25, 3], [T, 25], [T, 4, 4] -> [T, 25, 3]
    """The causal prior frame by frame, its window's past holding ``mix`` of its own blended joints."""
    W, w = prior.window, prior.weights
    out = np.empty_like(joints)
    wj = np.repeat(np.nan_to_num(joints[:1]), W, 0)
    wc, wh, wp = np.repeat(conf[:1], W, 0), np.repeat(head[:1], W, 0), np.zeros(W, np.float32)
    for t in range(len(joints)):
        j, c = joints[t:t + 1], conf[t:t + 1]
        wj, wc = np.concatenate([wj[1:], j]), np.concatenate([wc[1:], c])
        wh, wp = np.concatenate([wh[1:], head[t:t + 1]]), np.concatenate([wp[1:], [1.0]]).astype(np.float32)
        out[t] = blend_refined(prior.run_windows(wj[None], wc[None], wh[None], wp[None]), j, c, w)[0]
        seen = (np.isfinite(j[0]).all(-1) & (c[0] > 0))[:, None]
        wj = wj.copy()
        wj[-1] = np.where(seen, mix * out[t] + (1 - mix) * np.nan_to_num(j[0]), out[t])
    return out


def confidence_blend(prior: MotionPrior, net: np.ndarray, joints: np.ndarray, conf: np.ndarray,
                     c0: float) -> np.ndarray:
    share = np.clip(np.nan_to_num(conf) / c0, 0.0, 1.0)  # the detector's share of its weight
    w = 1.0 - (1.0 - prior.weights[None]) * share
    seen = (np.nan_to_num(conf) > 0) & np.isfinite(joints).all(-1)
    return np.where(seen[..., None], w[..., None] * net + (1 - w[..., None]) * np.nan_to_num(joints), net)


def alpha_beta(z: np.ndarray, a: float, b: float, clip: float | None = None) -> np.ndarray:  # [T, 25, 3]
    out = np.empty_like(z)
    x, v = z[0].copy(), np.zeros_like(z[0])
    out[0] = x
    for t in range(1, len(z)):
        pred = x + v
        r = z[t] - pred
        g = np.minimum(1.0, np.linalg.norm(r, axis=-1, keepdims=True) / clip) if clip else 0.0
        x, v = pred + (a + (1 - a) * g) * r, v + b * r
        out[t] = x
    return out


def variants(solver: IKSolver, prior: MotionPrior, joints, conf, head) -> dict[str, np.ndarray]:
    ik = lambda j, c=None: solver.keypoints(stream_ik(solver, j, refined_confidence(  # noqa: E731
        conf if c is None else c, solver.config.min_valid_joints)))
    base = prior.refine(joints, conf, head)
    net = prior.network(joints, conf, head)
    rows = {"IK without the prior": solver.keypoints(stream_ik(solver, joints, conf)), "causal (committed)": ik(base)}
    for m in (0.5, 1.0):
        rows[f"feedback {m:g}"] = ik(feedback(prior, joints, conf, head, m))
    for c0 in (0.2, 0.4, 0.6):
        rows[f"confidence blend {c0:g}"] = ik(confidence_blend(prior, net, joints, conf, c0))
    for tau in (0.1, 0.2):
        c = np.where(np.nan_to_num(conf) < tau, 0.0, conf)
        rows[f"drop under {tau:g}"] = ik(prior.refine(joints, c, head), c)
    for a, b, clip in ((0.7, 0.3, None), (0.85, 0.3, None), (0.5, 0.1, 0.05), (0.7, 0.3, 0.05)):
        rows[f"alpha-beta {a:g}/{b:g}" + (f" clip {clip:g} m" if clip else "")] = ik(alpha_beta(base, a, b, clip))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--avatar", default="s1")
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    gt, head, dj, dc, bundle = load_capture(a.avatar, a.dataset)
    solver, prior = IKSolver.from_bundle(bundle), MotionPrior.load("causal")
    tables = {"detector": scores(variants(solver, prior, dj, dc, head), gt)}
    nj, nc = noisy_joints(gt, np.random.default_rng(0))
    tables["noisy_gt"] = scores(variants(solver, prior, nj, nc, head), gt)
    for name, t in tables.items():
        print_table(f"MPJPE (cm) + IK, {name} joints, {a.dataset} ({len(gt)} frames)", t)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(tables, indent=1))


if __name__ == "__main__":
    main()
