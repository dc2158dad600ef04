"""Geometry stage speeds: MotionDeformer ONNX (1 core), the soft rasteriser, the EgoDeformer presets.

Run: .venv/bin/python benchmarks/bench_geometry.py [--dataset data/s1_test_hmd] [--frames 20]
Uses the S1 bundle's ``motion_deformer`` component when present (else a randomly initialised export)
and, when a test_hmd dataset is given, its real ego masks and headset poses; prints one JSON object."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from egoavatar.bundle import AvatarBundle
from egoavatar.cameras import Camera
from egoavatar.character import skeleton as S
from egoavatar.ego_deformer import EgoDeformerSession, body_target, ego_camera_at, preset
from egoavatar.errors import BundleError
from egoavatar.motion_deformer import MotionDeformer, MotionDeformerNet, export_onnx, motion_windows
from egoavatar.silhouette import RenderCameras, render_silhouettes
from egoavatar.studio.rig import dome_cameras, ego_camera, head_poses


def median_ms(fn, repeat: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts))


def frames_from(dataset: Path | None, char, n: int):
    """(θ [n, 54], ego masks, ignore masks, ego cameras) from a dataset, or a synthetic walk-in-place."""
    if dataset is not None and (dataset / "dataset.json").is_file():
        motion = np.load(dataset / "motion.npz")
        cams = [Camera.from_json(c) for c in json.loads((dataset / "cameras.json").read_text())["cameras"]]
        ego = next(c for c in cams if c.name == "ego")
        idx = np.arange(min(n, len(motion["theta"])))
        masks, ignores, egos = [], [], []
        for t in idx:
            body, ignore = body_target(cv2.imread(str(dataset / "labels" / "ego" / f"{t:06d}.png"), 0))
            masks.append(body)
            ignores.append(ignore)
            egos.append(ego_camera_at(ego, motion["head_pose"][t]))
        return motion["theta"][idx].astype(np.float32), masks, ignores, egos
    theta = char.named_pose("apose")[None].repeat(n, 1)
    theta[:, S.DOF_NAMES.index("left_shoulder_x")] = torch.linspace(0, 0.8, n)
    c2w = head_poses(char, theta)
    ego = ego_camera(0.25)
    egos = [ego_camera_at(ego, c) for c in c2w]
    with torch.no_grad():
        v = char.pose(theta)
    masks = [render_silhouettes(v[i], char.template.faces, RenderCameras.from_cameras([egos[i]]))[0].numpy() >= 0.5
             for i in range(n)]
    return theta.numpy(), masks, [None] * n, egos


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--avatar", default="s1")
    ap.add_argument("--dataset", type=Path, default=Path("data/s1_test_hmd"))
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--quality-iterations", type=int, default=100, help="timed, then scaled to the preset's 1000")
    args = ap.parse_args()
    bundle = AvatarBundle.open(args.avatar)
    char = bundle.character()
    out: dict = {"machine": {"torch_threads_default": torch.get_num_threads()}}
    try:
        md = MotionDeformer.from_bundle(bundle, threads=1)
        out["motion_deformer_model"] = str(bundle.path("motion_deformer"))
    except BundleError:
        tmp = Path(tempfile.mkdtemp()) / "md.onnx"
        export_onnx(MotionDeformerNet(char), tmp)
        md = MotionDeformer(tmp, threads=1)
        out["motion_deformer_model"] = "random initialisation (no bundle component)"
    theta, masks, ignores, egos = frames_from(args.dataset, char, args.frames)
    windows = motion_windows(torch.from_numpy(theta)).numpy()
    out["motion_deformer_onnx_ms_per_frame_1_thread"] = median_ms(lambda: md(windows[:1]), 50, 5)
    out["motion_deformer_onnx_ms_per_frame_batch16_1_thread"] = median_ms(lambda: md(windows[:16]), 5) / 16
    verts = md.clip(theta)

    torch.set_num_threads(2)
    v = torch.from_numpy(verts[0]).requires_grad_(True)
    ego_rc = RenderCameras.from_cameras([egos[0]])
    out["silhouette_ego_forward_ms"] = median_ms(lambda: render_silhouettes(v.detach(), char.template.faces, ego_rc), 10)
    out["silhouette_ego_forward_backward_ms"] = median_ms(
        lambda: render_silhouettes(v, char.template.faces, ego_rc).sum().backward(), 10)
    dome = RenderCameras.from_cameras(dome_cameras(128)[:8])
    out["silhouette_8_dome_views_128_forward_backward_ms"] = median_ms(
        lambda: render_silhouettes(v, char.template.faces, dome).sum().backward(), 5)

    for name in ("realtime", "quality"):
        iters = None if name == "realtime" else args.quality_iterations
        cfg = preset(name) if iters is None else preset(name, iterations=iters)
        sess = EgoDeformerSession(char, cfg)
        n = len(masks) if name == "realtime" else min(3, len(masks))
        ms = [sess.step(verts[i], masks[i], egos[i], ignores[i]).ms for i in range(n)]
        per = float(np.median(ms[1:] if len(ms) > 1 else ms))
        entry = {"iterations": cfg.iterations, "ms_per_frame": per, "threads": cfg.threads}
        if iters is not None:
            entry = {"iterations": preset(name).iterations, "ms_per_iteration": per / iters,
                     "ms_per_frame": per / iters * preset(name).iterations, "threads": cfg.threads,
                     "timed_iterations": iters}
        out[f"ego_deformer_{name}"] = entry
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
