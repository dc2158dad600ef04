"""The geometry stages' evaluation on a studio capture (``egoavatar eval geometry``): P2SD (cm, head excluded, to
the full-resolution ground truth) of LBS, the MotionDeformer and the EgoDeformer, and the egocentric silhouette IoU."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from egoavatar.bundle import AvatarBundle
from egoavatar.character import skeleton as S
from egoavatar.character.model import Character
from egoavatar.dataset import StudioDataset
from egoavatar.ego_deformer import EgoDeformerSession, body_target
from egoavatar.ego_deformer import preset as ego_preset
from egoavatar.errors import InvalidInputError
from egoavatar.evaluation.detections import detector_joints, detector_theta
from egoavatar.headset import ego_camera_at
from egoavatar.ik_solver import IKSolver
from egoavatar.motion_deformer import MotionDeformer, motion_windows
from egoavatar.silhouette import RenderCameras, render_silhouettes
from egoavatar.silhouette import iou as mask_iou

Log = Callable[[str], None]


def closest_point_on_triangles(
    p: np.ndarray,  # [P, 3]
    a: np.ndarray, b: np.ndarray, c: np.ndarray,  # [P, 3] triangle corners
) -> np.ndarray:  # [P, 3]
    """Closest point of each triangle to each point (Ericson, Real-Time Collision Detection §5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) < 1e-30, 1e-30, denom)
    v, w = vb / denom, vc / denom
    out = a + ab * v[:, None] + ac * w[:, None]  # interior
    eps = 1e-30
    # edges (checked before vertices, which override them)
    m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    t = (d4 - d3) / np.maximum((d4 - d3) + (d5 - d6), eps)
    out = np.where(m[:, None], b + (c - b) * t[:, None], out)
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t = d2 / np.maximum(d2 - d6, eps)
    out = np.where(m[:, None], a + ac * t[:, None], out)
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t = d1 / np.maximum(d1 - d3, eps)
    out = np.where(m[:, None], a + ab * t[:, None], out)
    out = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, out)
    out = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, out)
    return out


class SurfaceDistance:
    """Point-to-surface distance to one triangle mesh topology (the ground-truth body), many frames."""

    def __init__(self, faces: np.ndarray, num_vertices: int, k: int = 12):
        self.faces = np.asarray(faces, dtype=np.int64)
        self.k = k
        inc: list[list[int]] = [[] for _ in range(num_vertices)]
        for f, tri in enumerate(self.faces):
            for v in tri:
                inc[int(v)].append(f)
        self.used = np.array([v for v, x in enumerate(inc) if x], dtype=np.int64)  # vertices on some face
        dmax = max(len(x) for x in inc)
        self.vertex_faces = np.full((len(self.used), dmax), -1, dtype=np.int64)
        for i, v in enumerate(self.used):
            self.vertex_faces[i, : len(inc[v])] = inc[v]

    def __call__(self, points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """points [P, 3], this frame's mesh vertices [Vb, 3] -> distances [P] (metres)."""
        # the closest point lies on a face around one of the k nearest mesh vertices (for the studio's
        # dense, regular meshes; tested against trimesh)
        pts = np.asarray(points, dtype=np.float64)
        verts = np.asarray(vertices, dtype=np.float64)
        _, nn = cKDTree(verts[self.used]).query(pts, k=self.k)
        cand = self.vertex_faces[nn].reshape(len(pts), -1)  # [P, k·dmax]
        best = np.full(len(pts), np.inf)
        for j in range(cand.shape[1]):
            f = cand[:, j]
            ok = f >= 0
            if not ok.any():
                continue
            tri = self.faces[f[ok]]
            q = closest_point_on_triangles(pts[ok], verts[tri[:, 0]], verts[tri[:, 1]], verts[tri[:, 2]])
            best[ok] = np.minimum(best[ok], np.linalg.norm(q - pts[ok], axis=1))
        return best


IK_NOISE_M = 0.02  # ik-gt-noisy: Gaussian noise on the ground-truth joints (as egoavatar.evaluation.ik)
IK_DROP = 0.10  # ... and this fraction of the joints missing


def theta_source(source: str, char: Character, motion: dict, seed: int = 0, avatar: str | Path | None = None,
                 dataset: Path | None = None) -> np.ndarray:
    """θ [T, 54] for an evaluation: "gt", "ik-gt-noisy" (IKSolver on perturbed GT joints), "detector"
    (detector + streaming IK on the dataset's ego frames) or a .npy file."""
    gt = np.asarray(motion["theta"], dtype=np.float32)
    if source == "gt":
        return gt
    if source == "ik-gt-noisy":
        solver = None
        if avatar is not None:
            try:
                solver = IKSolver.from_bundle(AvatarBundle.open(avatar))
            except Exception:  # no ik component in the bundle (yet): the solver's defaults
                solver = None
        solver = solver or IKSolver(char)
        joints = np.asarray(motion["joints_world"], dtype=np.float64)
        rng = np.random.default_rng(seed)
        noisy = joints + rng.normal(scale=IK_NOISE_M, size=joints.shape)
        conf = (rng.random(joints.shape[:2]) > IK_DROP).astype(np.float64)
        return solver.solve_batch(noisy, conf).theta.astype(np.float32)
    if source == "detector":  # the pipeline's motion: the bundle's EgoPoseDetector, then the streaming IKSolver

        if avatar is None or dataset is None:
            raise InvalidInputError("θ source 'detector' needs the avatar and the dataset")
        return detector_theta(str(avatar), Path(dataset)).astype(np.float32)
    path = Path(source)
    if path.suffix == ".npy" and path.is_file():
        th = np.load(path).astype(np.float32)
        if th.shape != gt.shape:
            raise InvalidInputError(f"{path}: θ must be {gt.shape}, got {th.shape}")
        return th
    raise InvalidInputError(f"unknown θ source {source!r}: gt, ik-gt-noisy, detector or an existing .npy file [T, 54]")


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts[1:] if len(ts) > 1 else ts))


def evaluate_geometry(avatar: str | Path, dataset: Path, json_out: Path | None = None, preset_name: str = "both",
                      theta: str = "gt", every: int = 4, quality_frames: int = 4, seed: int = 0,
                      log: Log = lambda m: None, mask: str = "detector") -> dict:
    """P2SD (cm, head excluded, to the full-resolution ground truth) and ego IoU of each geometry stage."""
    if preset_name not in ("realtime", "quality", "both"):
        raise InvalidInputError(f"preset must be realtime, quality or both, got {preset_name!r}")
    if every < 1:
        raise InvalidInputError("every must be ≥ 1")
    if mask not in ("detector", "gt"):
        raise InvalidInputError(f"mask must be 'detector' or 'gt', got {mask!r}")
    data = StudioDataset(dataset)
    dataset = data.root
    bundle = AvatarBundle.open(avatar)
    char = bundle.character()
    md = MotionDeformer.from_bundle(bundle, threads=1, character=char)
    motion = data.motion()
    body_v = data.meshes()["body_vertices"]
    body_f = data.body_faces(char)
    ego0 = data.ego_camera
    T = len(motion["theta"])
    frames = np.arange(0, T, every)
    keep = (char.template.parts != S.PARTS.index("head")).numpy()
    p2s = SurfaceDistance(body_f, body_v.shape[1])

    def p2sd_cm(verts: np.ndarray, idx: np.ndarray) -> float:
        return float(np.mean([p2s(verts[k][keep], body_v[t]).mean() for k, t in enumerate(idx)]) * 100)

    detected = None
    if mask == "detector":  # the EgoDeformer's target is what the pipeline has: the detector's silhouette

        detected = np.load(detector_joints(str(avatar), dataset))["silhouette"]

    def ego_labels(t: int):
        return body_target(data.labels("ego", t))

    def ego_inputs(t: int):
        body, ignore = ego_labels(t)
        if detected is not None:
            body = detected[t] > 0
        return body, ignore, ego_camera_at(ego0, motion["head_pose"][t])

    def ego_iou(verts: np.ndarray, t: int) -> float:  # against the ground-truth silhouette, always

        body, ignore = ego_labels(t)
        cam = ego_camera_at(ego0, motion["head_pose"][t])
        sil = render_silhouettes(torch.from_numpy(np.asarray(verts, np.float32)), char.template.faces,
                                 RenderCameras.from_cameras([cam]))[0].numpy() >= 0.5
        return mask_iou(sil & ~ignore, body)

    def run_ego(verts_all: np.ndarray, cfg, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Refine the frames ``idx`` in order with one session -> refined [len(idx), V, 3], ms of each frame,
        the fraction of frames that ran the optimisation."""
        sess = EgoDeformerSession(char, cfg)
        out, ms, optimised = [], [], 0
        for t in idx:
            body, ignore, cam = ego_inputs(int(t))
            r = sess.step(verts_all[t], body, cam, ignore)
            out.append(r.vertices)
            ms.append(r.ms)
            optimised += r.iterations > 0
        return np.stack(out), np.asarray(ms), optimised / max(1, len(idx))

    t0 = time.perf_counter()
    th = theta_source(theta, char, motion, seed, avatar, dataset)
    log(f"θ source {theta}: {time.perf_counter() - t0:.1f} s")
    windows = motion_windows(torch.from_numpy(th))
    lbs = char.pose_clip(th)
    md_v = md.clip(th)
    ms = {"lbs_only": _median_ms(lambda: char.pose(windows[:1, -1]), 20),
          "motion_deformer": _median_ms(lambda: md(windows[:1].numpy()), 50)}
    presets = ["realtime", "quality"] if preset_name == "both" else [preset_name]
    result: dict = {"avatar": bundle.subject, "dataset": str(dataset), "theta_source": theta, "mask_source": mask,
                    "every": every,
                    "frames_evaluated": len(frames), "head_excluded": True, "p2sd_to": "full-resolution ground truth",
                    "presets": {}}
    md_p2sd = p2sd_cm(md_v[frames], frames)
    p2sd = {"lbs_only": p2sd_cm(lbs[frames], frames), "motion_deformer": md_p2sd}
    iou_before = float(np.mean([ego_iou(md_v[t], int(t)) for t in frames]))
    log(f"lbs {p2sd['lbs_only']:.3f} cm, motion_deformer {md_p2sd:.3f} cm, IoU {iou_before:.4f}")
    main_preset = presets[0]
    for name in presets:
        if name == "realtime":  # streaming over every frame (warm start and filter need consecutive frames)
            cfg = ego_preset("realtime")
            refined_all, ms_ego, optimised = run_ego(md_v, cfg, np.arange(T))
            refined, idx = refined_all[frames], frames
        else:  # 1000 iterations per frame on a few frames spread over the sequence; no temporal filter
            cfg = ego_preset("quality", filter_cutoff_hz=0.0)
            idx = frames[np.unique(np.linspace(0, len(frames) - 1, max(1, quality_frames)).round().astype(int))]
            refined, ms_ego, optimised = run_ego(md_v, cfg, idx)
        entry = {"frames": len(idx), "iterations": cfg.iterations, "ms_per_frame": float(np.median(ms_ego)),
                 "ms_per_frame_mean": float(np.mean(ms_ego)), "ms_per_frame_p99": float(np.percentile(ms_ego, 99)),
                 "ms_per_frame_max": float(np.max(ms_ego)), "optimised_fraction": optimised,
                 "p2sd_cm": {"motion_deformer": p2sd_cm(md_v[idx], idx),
                             "motion_deformer+ego_deformer": p2sd_cm(refined, idx)},
                 "silhouette_iou_before": float(np.mean([ego_iou(md_v[t], int(t)) for t in idx])),
                 "silhouette_iou_after": float(np.mean([ego_iou(refined[k], int(t)) for k, t in enumerate(idx)]))}
        result["presets"][name] = entry
        ms[f"ego_deformer_{name}"] = entry["ms_per_frame"]
        log(f"{name}: {entry}")
    p2sd["motion_deformer+ego_deformer"] = result["presets"][main_preset]["p2sd_cm"]["motion_deformer+ego_deformer"]
    iou_after = result["presets"][main_preset]["silhouette_iou_after"] if main_preset == "realtime" else None
    if theta == "gt":
        p2sd["gt_motion"] = p2sd["motion_deformer+ego_deformer"]
        gt_stages = {"lbs_only": p2sd["lbs_only"], "motion_deformer": md_p2sd}
    else:
        gt_th = np.asarray(motion["theta"], dtype=np.float32)
        gt_md = md.clip(gt_th)
        gt_ref, _, _ = run_ego(gt_md, ego_preset("realtime"), np.arange(T))
        gt_lbs = char.pose_clip(gt_th)
        p2sd["gt_motion"] = p2sd_cm(gt_ref[frames], frames)
        gt_stages = {"lbs_only": p2sd_cm(gt_lbs[frames], frames), "motion_deformer": p2sd_cm(gt_md[frames], frames)}
    result["p2sd_cm"] = p2sd
    result["p2sd_cm_gt_motion_stages"] = gt_stages
    result["ego_deformer_preset"] = main_preset
    result["silhouette_iou_before"] = iou_before if main_preset == "realtime" else \
        result["presets"][main_preset]["silhouette_iou_before"]
    result["silhouette_iou_after"] = iou_after if iou_after is not None else \
        result["presets"][main_preset]["silhouette_iou_after"]
    result["ms_per_frame"] = ms
    result["threads"] = {"motion_deformer": 1, "ego_deformer": 2}
    result["seconds"] = time.perf_counter() - t0
    if json_out:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(json.dumps(result, indent=1) + "\n")
    return result
