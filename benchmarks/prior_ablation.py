"""MotionPrior ablation per joint group (issue #23): detector, IK without the prior, the prior alone and
prior + IK (causal and windowed), blends of prior and detector before the IK, on the detector's joints and on noisy ground-truth joints (2 cm per axis, 10 % dropped, as `eval ik`).

Run: .venv/bin/python benchmarks/prior_ablation.py --avatar s1 --dataset data/s1_prior_val [--leg-blends 0.5,0.75,1]
[--json OUT]
(choose on a validation capture such as data/s1_prior_val; a test capture only reports).

The rule (docs/BENCHMARKS.md, MotionPrior): per mode, the lowest MPJPE on the detector's joints among the
settings (blend, the legs' blend; windowed: and the temporal filter; causal: and the One Euro filter) whose noisy-ground-truth MPJPE stays within 5 % of the IK
alone's and whose jitter on noisy ground truth is at most the ground truth's + 20 % (the jitter bound is dropped
where no setting meets it); printed at the end."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from egoavatar.bundle import AvatarBundle
from egoavatar.character.skeleton import KEYPOINT_GROUPS
from egoavatar.dataset import StudioDataset
from egoavatar.evaluation.ik import noisy_joints
from egoavatar.evaluation.metrics import acceleration
from egoavatar.evaluation.paper import stream_ik
from egoavatar.ik_solver import IKSolver
from egoavatar.motion_prior import (
    MODES,
    MotionPrior,
    blend_refined,
    joint_blend,
    prior_path,
    refined_confidence,
    temporal_smooth,
)
from egoavatar.training.motion_prior import detections

NOISY_TOLERANCE = 1.05  # a setting may cost clean-ish input at most 5 % against the IK alone
JITTER_TOLERANCE = 1.2  # issue #23: jitter on noisy ground truth at most the ground truth's + 20 %


def row_name(mode: str, w: float, smooth: float, w_legs: float | None = None, slow: float = 0.0,
             speed: float = 1.0) -> str:
    legs = f", legs {w_legs:g}" if w_legs is not None and w_legs != w else ""
    adaptive = f" (at rest {slow:g}, speed {speed:g} cm/frame)" if slow and slow != smooth else ""
    return f"{mode} prior {w:g} + input {1 - w:g}{legs}" + (f", smooth {smooth:g}{adaptive}" if smooth or adaptive
                                                           else "") + ", + IK"


def filters(prior: MotionPrior, smooths: list[float], slows: list[float],
            speeds: list[float]) -> list[tuple[float, float, float]]:
    """The windowed temporal filters to try: (σ, σ at rest, speed): fixed widths, then each adaptive one."""
    fixed = [(sm, 0.0, 1.0) for sm in sorted({0.0, prior.smooth, *smooths})]
    adaptive = [(sm, sl, sp) for sm in sorted({prior.smooth, *smooths}) for sl in slows if sl > sm for sp in speeds]
    model = (prior.smooth, prior.smooth_slow, prior.smooth_speed)
    return fixed + adaptive + ([model] if prior.smooth_slow and model not in adaptive else [])


def _filter_key(smooth: float, slow: float, speed: float) -> tuple[float, float, float]:
    """One key per distinct filter (a width at rest of 0 or equal to σ is the fixed filter, whatever the speed)."""
    return (smooth, 0.0, 0.0) if slow in (0.0, smooth) else (smooth, slow, speed)


def ablation_rows(solver: IKSolver, joints: np.ndarray, conf: np.ndarray, head: np.ndarray,
                  priors: dict[str, MotionPrior], blends: list[float],
                  smooths: list[float], leg_blends: list[float] = (), slows: list[float] = (),
                  speeds: list[float] = (1.0,), euros: list[tuple[float, float]] = ()) -> dict[str, np.ndarray]:
    """Every variant's world joints [T, 25, 3] on one input ([T, 25, 3], [T, 25], headset poses [T, 4, 4])."""
    rows = {"input": joints, "IK without the prior": solver.keypoints(stream_ik(solver, joints, conf))}
    for sm in smooths:  # the filter alone, to tell what the learned prior adds to it
        rows[f"IK on the input, smooth {sm:g}"] = solver.keypoints(stream_ik(solver, temporal_smooth(joints, sm), conf))
    ik_conf = refined_confidence(conf, solver.config.min_valid_joints)
    for mode, prior in priors.items():
        alone = prior.network(joints, conf, head)  # unblended, unfiltered: each row below blends and filters it
        rows[f"{mode} prior alone"] = alone
        model_filter = _filter_key(prior.smooth, prior.smooth_slow, prior.smooth_speed)
        for w in sorted({1.0, prior.blend, *blends}, reverse=True):
            for wl in sorted({w, *leg_blends} | ({prior.blend_legs} if w == prior.blend else set()), reverse=True):
                blended = blend_refined(alone, joints, conf, joint_blend(w, wl))  # as MotionPrior.refine
                if mode == "causal":
                    for cut, beta in sorted({(0.0, 0.0), (prior.euro_cutoff, prior.euro_beta), *euros}):
                        refined = prior.causal_filter(blended, None, (cut, beta))[0]
                        model = (w, wl, cut, beta) == (prior.blend, prior.blend_legs, prior.euro_cutoff, prior.euro_beta)
                        euro = f", One Euro {cut:g}/{beta:g}" if cut else ""
                        rows[row_name(mode, w, 0.0, wl).replace(", + IK", f"{euro}, + IK")
                             + (" (the model's)" if model else "")] = solver.keypoints(stream_ik(solver, refined, ik_conf))
                    continue
                for sm, sl, sp in filters(prior, smooths, slows, speeds):
                    refined = prior.filter(blended, sm, sl, sp)
                    model = (w, wl) == (prior.blend, prior.blend_legs) and _filter_key(sm, sl, sp) == model_filter
                    rows[row_name(mode, w, sm, wl, sl, sp) + (" (the model's)" if model else "")] = \
                        solver.keypoints(stream_ik(solver, refined, ik_conf))
    return rows


def scores(rows: dict[str, np.ndarray], gt: np.ndarray) -> dict[str, dict[str, float]]:
    table = {}
    for name, kp in rows.items():
        e = np.linalg.norm(np.nan_to_num(kp) - gt, axis=-1) * 100
        table[name] = {"all": float(e.mean()), **{g: float(e[:, idx].mean()) for g, idx in KEYPOINT_GROUPS.items()},
                       "jitter": float(acceleration(np.nan_to_num(kp)).mean())}
    return table


def load_capture(avatar: str, dataset: Path) -> tuple[np.ndarray, ...]:
    """A capture's ground-truth joints [T, 25, 3] and headset poses [T, 4, 4], the avatar's detections of it
    (joints [T, 25, 3], confidences [T, 25]; cached) and the avatar's bundle."""
    m = StudioDataset(dataset).motion()
    bundle = AvatarBundle.open(avatar)
    det = detections(bundle.path("pose_detector"), dataset, log=lambda m: None)
    return (m["joints_world"].astype(np.float64), m["head_pose"].astype(np.float64),
            det["joints"].astype(np.float64), det["conf"].astype(np.float64), bundle)


def print_table(title: str, table: dict[str, dict[str, float]]) -> None:
    groups = ["all", *KEYPOINT_GROUPS, "jitter"]
    print(f"\n{title}\n\n| | " + " | ".join(groups) + " |")
    print("|---" * (len(groups) + 1) + "|")
    for name, r in table.items():
        print(f"| {name} | " + " | ".join(f"{r[g]:.2f}" for g in groups) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--avatar", default="s1")
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--blends", default="0.25,0.5,0.75", help="weights of the prior against the detector")
    ap.add_argument("--leg-blends", default="",
                    help="weights of the prior on the knees, ankles and toes, each with every --blends weight "
                         "(default: the same weight as the rest)")
    ap.add_argument("--smooths", default="0.6,0.8,1.0,1.2",
                    help="windowed: widths (σ, frames) of the temporal filter over the blended joints")
    ap.add_argument("--smooth-slows", default="",
                    help="windowed: widths (σ, frames) at rest of the adaptive filter, each with every --smooths width "
                         "below it (motion_prior.adaptive_smooth)")
    ap.add_argument("--smooth-speeds", default="1",
                    help="windowed: the adaptive filter's speeds (cm/frame) between the two widths")
    ap.add_argument("--euro-cutoffs", default="", help="causal: One Euro cutoffs (cycles/frame) at rest to try")
    ap.add_argument("--euro-betas", default="0", help="causal: One Euro betas, each with every --euro-cutoffs value")
    ap.add_argument("--modes", default=",".join(MODES), help="which committed priors")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    gt, head, dj, dc, bundle = load_capture(a.avatar, a.dataset)
    solver = IKSolver.from_bundle(bundle)
    priors = {mode: MotionPrior.load(mode) for mode in a.modes.split(",") if prior_path(mode).is_file()}
    blends = [float(x) for x in a.blends.split(",") if x]
    smooths = [float(x) for x in a.smooths.split(",") if x]
    leg_blends = [float(x) for x in a.leg_blends.split(",") if x]
    slows = [float(x) for x in a.smooth_slows.split(",") if x]
    speeds = [float(x) for x in a.smooth_speeds.split(",") if x]
    euros = [(float(c), float(b)) for c in a.euro_cutoffs.split(",") if c for b in a.euro_betas.split(",") if b]
    grid = (blends, smooths, leg_blends, slows, speeds, euros)
    det_table = scores(ablation_rows(solver, dj, dc, head, priors, *grid), gt)
    nj, nc = noisy_joints(gt, np.random.default_rng(0))
    noisy_table = scores(ablation_rows(solver, nj, nc, head, priors, *grid), gt)
    gt_jitter = float(acceleration(gt).mean())
    print_table(f"MPJPE (cm) on the detector's joints, {a.dataset} ({len(gt)} frames), avatar {a.avatar}", det_table)
    print_table(f"MPJPE (cm) on noisy ground-truth joints (2 cm per axis, 10 % dropped); ground truth's jitter "
                f"{gt_jitter:.2f} cm/frame", noisy_table)
    limit, jitter_limit = NOISY_TOLERANCE * noisy_table["IK without the prior"]["all"], JITTER_TOLERANCE * gt_jitter
    chosen = {}
    for mode in priors:
        ok = [k for k in det_table if k.startswith(f"{mode} prior ") and "+ IK" in k and noisy_table[k]["all"] <= limit]
        smooth_ok = [k for k in ok if noisy_table[k]["jitter"] <= jitter_limit]
        pool = smooth_ok or ok
        chosen[mode] = min(pool, key=lambda k: det_table[k]["all"]) if pool else None
        bound = f" and jitter within {jitter_limit:.2f} cm/frame" if smooth_ok else ""
        print(f"\n{mode}: {chosen[mode] or 'no setting'} keeps noisy ground truth within {limit:.2f} cm{bound} "
              f"with the lowest detector MPJPE")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"detector": det_table, "noisy_gt": noisy_table, "gt_jitter": gt_jitter,
                                      "chosen": chosen}, indent=1))


if __name__ == "__main__":
    main()
