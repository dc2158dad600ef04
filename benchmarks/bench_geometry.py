"""Geometry stage speeds: MotionDeformer ONNX (1 core), the soft rasteriser, the EgoDeformer presets.

Run: .venv/bin/python benchmarks/bench_geometry.py [--dataset data/s1_test_hmd] [--frames 20] [--accuracy-frames 120]
Uses the S1 bundle's ``motion_deformer`` component when present (else a randomly initialised export)
and, when a test_hmd dataset is given, its real ego masks and headset poses; prints one JSON object.
Every time is a median of wall clock (``*_ms``) with the process's CPU time next to it (``*_cpu_ms``,
all threads): on a shared machine the wall clock is inflated by the load (``machine.loadavg``), the
CPU time much less so; with 2 threads the CPU time can be up to twice the unloaded wall clock."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from egoavatar.bundle import AvatarBundle
from egoavatar.character import skeleton as S
from egoavatar.dataset import StudioDataset
from egoavatar.ego_deformer import EgoDeformerSession, body_target, preset
from egoavatar.errors import BundleError
from egoavatar.evaluation.geometry import SurfaceDistance
from egoavatar.headset import ego_camera, ego_camera_at, head_poses
from egoavatar.motion_deformer import MotionDeformer, MotionDeformerNet, export_onnx, motion_windows
from egoavatar.silhouette import RenderCameras, iou, render_silhouettes
from egoavatar.studio.rig import dome_cameras


def median_ms(fn, repeat: int, warmup: int = 2) -> tuple[float, float]:
    """Median (wall ms, process CPU ms) of ``repeat`` calls after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        cpu.append((time.process_time() - c0) * 1e3)
        wall.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(wall)), float(np.median(cpu))


def record(out: dict, key: str, times: tuple[float, float], per: int = 1) -> None:
    """``key`` (wall ms) and ``key`` with ``_ms`` -> ``_cpu_ms`` (process CPU ms), each divided by ``per``."""
    out[key] = times[0] / per
    out[key.replace("_ms", "_cpu_ms", 1)] = times[1] / per


def frames_from(dataset: Path | None, char, n: int):
    """(θ [n, 54], ego masks, ignore masks, ego cameras) from a dataset, or a synthetic walk-in-place."""
    if dataset is not None and (dataset / "dataset.json").is_file():
        data = StudioDataset(dataset)
        motion, ego = data.motion(), data.ego_camera
        idx = np.arange(min(n, len(motion["theta"])))
        masks, ignores, egos = [], [], []
        for t in idx:
            body, ignore = body_target(data.labels("ego", int(t)))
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


def realtime_accuracy(char, md: MotionDeformer, dataset: Path, n: int) -> dict:
    """The realtime EgoDeformer over the first n frames with ground-truth θ and masks (``eval geometry
    --theta gt --mask gt``, shortened): P2SD (cm, head excluded, every 2nd frame) and ego IoU before/after."""
    theta, masks, ignores, egos = frames_from(dataset, char, n)
    data = StudioDataset(dataset)
    gt_v, gt_f = data.meshes()["body_vertices"], data.body_faces(char)
    p2s, keep = SurfaceDistance(gt_f, gt_v.shape[1]), (char.template.parts != S.PARTS.index("head")).numpy()
    md_v = md.clip(theta)
    sess = EgoDeformerSession(char, "realtime")
    refined = np.stack([sess.step(md_v[t], masks[t], egos[t], ignores[t]).vertices for t in range(len(theta))])

    def ego_iou(verts: np.ndarray) -> float:  # against the ground-truth silhouette, headset pixels left out
        scores = []
        for t in range(len(theta)):
            rc = RenderCameras.from_cameras([egos[t]])
            sil = render_silhouettes(torch.from_numpy(verts[t]), char.template.faces, rc)[0].numpy() >= 0.5
            scores.append(iou(sil & ~ignores[t], masks[t]))
        return float(np.mean(scores))

    def p2sd_cm(verts: np.ndarray) -> float:
        return float(np.mean([p2s(verts[t][keep], gt_v[t]).mean() for t in range(0, len(theta), 2)]) * 100)

    return {"frames": len(theta), "p2sd_cm": {"motion_deformer": p2sd_cm(md_v), "motion_deformer+ego_deformer":
            p2sd_cm(refined)}, "silhouette_iou_before": ego_iou(md_v), "silhouette_iou_after": ego_iou(refined)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--avatar", default="s1")
    ap.add_argument("--dataset", type=Path, default=Path("data/s1_test_hmd"))
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--quality-iterations", type=int, default=100, help="timed, then scaled to the preset's 1000")
    ap.add_argument("--accuracy-frames", type=int, default=0,
                    help="also P2SD and IoU of the realtime preset over this many frames (ground-truth θ and masks)")
    args = ap.parse_args()
    bundle = AvatarBundle.open(args.avatar)
    char = bundle.character()
    out: dict = {"machine": {"torch_threads_default": torch.get_num_threads(), "cpus": os.cpu_count(),
                             "loadavg_start": [round(x, 2) for x in os.getloadavg()]}}
    try:
        md_path = bundle.path("motion_deformer")
        md = MotionDeformer(md_path, threads=1)
        out["motion_deformer_model"] = str(md_path)
        split = MotionDeformer.from_bundle(bundle, threads=1)  # EGNet in ONNX Runtime, the rest in numba
    except BundleError:
        md_path = export_onnx(MotionDeformerNet(char), Path(tempfile.mkdtemp()) / "md.onnx")
        md = MotionDeformer(md_path, threads=1)
        out["motion_deformer_model"] = "random initialisation (no bundle component)"
        split = MotionDeformer(md_path, threads=1, character=char)
    theta, masks, ignores, egos = frames_from(args.dataset, char, args.frames)
    windows = motion_windows(torch.from_numpy(theta)).numpy()
    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
    plain = ort.InferenceSession(str(md_path), opts, providers=["CPUExecutionProvider"])  # no load-time rewrite
    ours, theirs, halves = [], [], []
    for _ in range(10):  # interleaved, so that all three see the same load
        ours.append(median_ms(lambda: md(windows[:1]), 5, 1))
        theirs.append(median_ms(lambda: plain.run(None, {"theta_window": windows[:1]}), 5, 1))
        halves.append(median_ms(lambda: split(windows[:1]), 5, 1))
    record(out, "motion_deformer_onnx_ms_per_frame_1_thread", tuple(np.median(ours, axis=0)))
    record(out, "motion_deformer_onnx_plain_session_ms_per_frame_1_thread", tuple(np.median(theirs, axis=0)))
    record(out, "motion_deformer_split_ms_per_frame_1_thread", tuple(np.median(halves, axis=0)))
    out["motion_deformer_split_active"] = split._split is not None
    out["motion_deformer_split_max_abs_m"] = float(np.abs(split(windows[:8])["vertices"] - md(windows[:8])["vertices"]).max())
    record(out, "motion_deformer_onnx_ms_per_frame_batch16_1_thread", median_ms(lambda: md(windows[:16]), 5), 16)
    verts = md.clip(theta)

    v = torch.from_numpy(verts[0]).requires_grad_(True)
    ego_rc = RenderCameras.from_cameras([egos[0]])
    dome = RenderCameras.from_cameras(dome_cameras(128)[:8])
    for threads in (1, 2):  # torch's; the rasteriser's kernels are single-threaded
        torch.set_num_threads(threads)
        sfx = f"_{threads}_thread" + ("s" if threads > 1 else "")
        record(out, "silhouette_ego_forward_ms" + sfx,
               median_ms(lambda: render_silhouettes(v.detach(), char.template.faces, ego_rc), 10))
        record(out, "silhouette_ego_forward_backward_ms" + sfx,
               median_ms(lambda: render_silhouettes(v, char.template.faces, ego_rc).sum().backward(), 10))
        record(out, "silhouette_8_dome_views_128_forward_backward_ms" + sfx,
               median_ms(lambda: render_silhouettes(v, char.template.faces, dome).sum().backward(), 5))
    torch.set_num_threads(out["machine"]["torch_threads_default"])

    runs = [("realtime", preset("realtime"), len(masks)), ("quality", preset("quality", iterations=args.quality_iterations),
            min(3, len(masks))), ("realtime_2_threads", preset("realtime", threads=2), min(4, len(masks)))]
    for name, cfg, n in runs:
        sess = EgoDeformerSession(char, cfg)
        wall, cpu = [], []
        for i in range(n):
            c0 = time.process_time()
            wall.append(sess.step(verts[i], masks[i], egos[i], ignores[i]).ms)
            cpu.append((time.process_time() - c0) * 1e3)
        per = float(np.median(wall[1:] if n > 1 else wall))  # the first frame pays the cold start
        per_cpu = float(np.median(cpu[1:] if n > 1 else cpu))
        scale = preset(name.split("_")[0]).iterations / cfg.iterations  # quality: timed on fewer, scaled up
        entry = {"iterations": round(cfg.iterations * scale), "ms_per_frame": per * scale,
                 "cpu_ms_per_frame": per_cpu * scale, "threads": cfg.threads, "frames": n}
        if scale != 1:
            entry.update(timed_iterations=cfg.iterations, ms_per_iteration=per / cfg.iterations)
        out[f"ego_deformer_{name}"] = entry
    if args.accuracy_frames and (args.dataset / "meshes.npz").is_file():
        out["ego_deformer_realtime_accuracy"] = realtime_accuracy(char, md, args.dataset, args.accuracy_frames)
    out["machine"]["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
