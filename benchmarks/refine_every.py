"""Issue #25: the realtime EgoDeformer optimising every k-th frame, and only below a silhouette IoU — P2SD, ego IoU,
ms per frame and the fraction of frames optimised for each setting.

Run: .venv/bin/python benchmarks/refine_every.py --dataset data/s1_prior_val [--k 1 2 3] [--iou 1.0 0.9]
     [--spread 0 1] [--theta gt] [--json OUT]
Each (k, IoU) streams the whole sequence through one realtime session (``evaluate_geometry``, realtime preset with
``refine_every`` = k, ``refine_below_iou`` = IoU and, with --spread 1, ``spread_iterations``), against the detector's silhouettes; the figures are
``eval geometry``'s. Choose on validation motions (``prior_val``), not on a test sequence."""

from __future__ import annotations

import argparse
import itertools
import json
from dataclasses import replace
from pathlib import Path

from egoavatar import ego_deformer
from egoavatar.evaluation.geometry import evaluate_geometry


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--avatar", default="s1")
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--k", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--iou", type=float, nargs="+", default=[1.0],
                    help="refine_below_iou values (1.0: optimise every due frame)")
    ap.add_argument("--spread", type=int, nargs="+", default=[0],
                    help="spread_iterations values (1: a cycle's iterations one per frame)")
    ap.add_argument("--theta", default="gt", help="gt or detector (detector + IK, the pipeline's)")
    ap.add_argument("--every", type=int, default=4, help="evaluate every N-th frame (all frames are refined)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    base = ego_deformer.PRESETS["realtime"]
    out = {}
    try:
        for k, g, sp in itertools.product(a.k, a.iou, a.spread):
            ego_deformer.PRESETS["realtime"] = replace(base, refine_every=k, refine_below_iou=g,
                                                       spread_iterations=bool(sp))
            r = evaluate_geometry(a.avatar, a.dataset, preset_name="realtime", theta=a.theta, every=a.every)
            e = r["presets"]["realtime"]
            key = f"k{k}_iou{g:g}" + ("_spread" if sp else "")
            out[key] = {"refine_every": k, "refine_below_iou": g, "spread_iterations": bool(sp),
                        "p2sd_cm": e["p2sd_cm"]["motion_deformer+ego_deformer"],
                        "p2sd_cm_motion_deformer": e["p2sd_cm"]["motion_deformer"],
                        "silhouette_iou_before": e["silhouette_iou_before"],
                        "silhouette_iou_after": e["silhouette_iou_after"],
                        "ms_per_frame_mean": e["ms_per_frame_mean"], "ms_per_frame_p99": e["ms_per_frame_p99"],
                        "ms_per_frame_max": e["ms_per_frame_max"], "optimised_fraction": e["optimised_fraction"],
                        "frames": e["frames"]}
            o = out[key]
            print(f"refine_every {k}, below IoU {g:g}{', spread' if sp else ''}: P2SD {o['p2sd_cm']:.4f} cm "
                  f"(MotionDeformer {o['p2sd_cm_motion_deformer']:.4f}), IoU {o['silhouette_iou_before']:.4f} -> "
                  f"{o['silhouette_iou_after']:.4f}, optimised {o['optimised_fraction']:.2f} of the frames, "
                  f"ms/frame mean {o['ms_per_frame_mean']:.1f}, p99 {o['ms_per_frame_p99']:.1f}, "
                  f"max {o['ms_per_frame_max']:.1f}", flush=True)
    finally:
        ego_deformer.PRESETS["realtime"] = base
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"avatar": a.avatar, "dataset": str(a.dataset), "theta": a.theta, "settings": out}, indent=1))


if __name__ == "__main__":
    main()
