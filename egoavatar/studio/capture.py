"""`egoavatar studio capture`: a whole studio dataset for one subject and sequence.

Motion (retargeted CMU clips) → clothed ground-truth surfaces (ClothSimulator) → the ego fisheye
video and the studio dome views by Embree ray casting → files on disk (layout in
docs/STUDIO.md and in the README.md written into every dataset).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import roma
import torch
from trimesh.ray.ray_pyembree import RayMeshIntersector

from egoavatar.bundle import AvatarBundle
from egoavatar.cameras import Camera
from egoavatar.character import skeleton as S
from egoavatar.character.model import Character
from egoavatar.errors import InvalidInputError
from egoavatar.head_pose import read_head_pose_csv, write_head_pose_csv  # noqa: F401  (re-exported)
from egoavatar.headset import ego_camera, ego_mount, head_poses
from egoavatar.studio.appearance import OUTDOOR, STUDIO, Appearance
from egoavatar.studio.clothing import ClothSimulator
from egoavatar.studio.mocap import load_clip, sequence_clips
from egoavatar.studio.render import Raycaster
from egoavatar.studio.retarget import retarget
from egoavatar.studio.rig import dome_cameras
from egoavatar.studio.scene import LABEL_HEADSET, build_scene, room_mesh
from egoavatar.video import write_video

SEQUENCES = ("train_nohmd", "train_hmd", "test_hmd", "generic", "prior_pairs", "prior_val")
HMD_SEQUENCES = ("train_hmd", "test_hmd", "prior_pairs", "prior_val")  # recorded with the headset on
FPS = 25.0
WARMUP_S = 1.0  # cloth simulated from rest into the first frame, not recorded
CLIP_BLEND_S = 0.6  # transition between consecutive clips of a sequence
OCCLUSION_MARGIN_M = 0.12  # a keypoint is visible if the first surface on its ray is this close to it
CALIBRATION_POSES = ("tpose", "apose")
DATASET_FORMAT = "egoavatar.studio-dataset"
DATASET_VERSION = 1

Progress = Callable[[int, int], None]


@dataclass
class CaptureConfig:
    subject: str
    sequence: str
    motion: list[str] = field(default_factory=list)  # clip names or BVH paths; empty = the sequence's clips
    frames: int | None = None  # first N frames at 25 fps (None = all)
    views: str = "holdout"  # "0", N, "holdout", "train", "all", or comma-separated camera names
    size: int = 512  # studio view resolution (square)
    ego_scale: float = 0.25  # ego image = scale × 1280×1024
    outdoor: bool = False
    seed: int = 0
    workers: int = 2
    jpeg_quality: int = 92
    hmd: bool | None = None  # headset on (default: HMD_SEQUENCES)
    stride: int = 1  # record every k-th 25 fps frame (the motion and cloth still run at 25 fps)
    offset: int = 0  # the first recorded frame (0 ≤ offset < stride): strided captures that interleave
    command: str = ""


# ----------------------------------------------------------------------------- motion
def _blend(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """n frames from pose a [54] to pose b [54]: root rotations by slerp, the rest linearly."""
    if n <= 0:
        return np.zeros((0, S.NUM_DOF), dtype=np.float32)
    w = (np.arange(1, n + 1) / (n + 1))[:, None]
    out = a[None] * (1 - w) + b[None] * w
    qa = roma.rotvec_to_unitquat(torch.tensor(a[3:6], dtype=torch.float64))
    qb = roma.rotvec_to_unitquat(torch.tensor(b[3:6], dtype=torch.float64))
    q = roma.unitquat_slerp(qa, qb, torch.tensor(w[:, 0], dtype=torch.float64))
    out[:, 3:6] = roma.unitquat_to_rotvec(q).numpy()
    return out.astype(np.float32)


def sequence_motion(char: Character, clips: list[str]) -> tuple[np.ndarray, list[dict]]:
    """Retarget and concatenate clips: -> θ [T, 54] at 25 fps and per-clip spans."""
    thetas, spans, t = [], [], 0
    for name in clips:
        if name in CALIBRATION_POSES:  # a calibration pose on its own, held for two seconds
            th = np.repeat(char.named_pose(name).numpy()[None], int(2 * FPS), 0).astype(np.float32)
        else:
            th = retarget(load_clip(name), char, fps=FPS).numpy().astype(np.float32)
        if not np.isfinite(th).all():
            raise InvalidInputError(f"motion {name}: retargeting produced non-finite values")
        th[:, [0, 2]] -= th[:, [0, 2]].mean(0, keepdims=True)  # keep each clip around the studio centre
        if thetas:
            b = _blend(thetas[-1][-1], th[0], int(CLIP_BLEND_S * FPS))
            thetas.append(b)
            t += len(b)
        spans.append({"clip": Path(name).stem, "start": t, "frames": len(th)})
        thetas.append(th)
        t += len(th)
    return np.concatenate(thetas).astype(np.float32), spans


def warmup_motion(char: Character, first: np.ndarray) -> np.ndarray:
    """Frames leading from the rest pose (at the first frame's root) into the first frame."""
    rest = np.zeros(S.NUM_DOF, dtype=np.float32)
    rest[:6] = first[:6]
    n = int(WARMUP_S * FPS)
    return np.concatenate([np.repeat(rest[None], n // 2, 0), _blend(rest, first, n - n // 2)])


# ----------------------------------------------------------------------------- cameras
def select_views(spec: str, size: int) -> list[Camera]:
    cams = dome_cameras(size)
    train = [c for c in cams if c.name.startswith("cam")]
    holdout = [c for c in cams if c.name.startswith("holdout")]
    spec = str(spec).strip().lower()
    if spec in ("0", "none", "ego"):
        return []
    if spec == "holdout":
        return holdout
    if spec == "train":
        return train
    if spec == "all":
        return train + holdout
    if spec.isdigit():
        n = int(spec)
        if n > len(train):
            raise InvalidInputError(f"--views {n}: the dome has {len(train)} training views (or 'all' for 37)")
        return [train[i] for i in np.round(np.linspace(0, len(train), n, endpoint=False)).astype(int)]
    by_name = {c.name: c for c in cams}
    names = [s.strip() for s in spec.split(",") if s.strip()]
    missing = [n for n in names if n not in by_name]
    if missing:
        raise InvalidInputError(f"unknown camera(s) {missing}; use 0, N, holdout, train, all or names like cam03")
    return [by_name[n] for n in names]


# ----------------------------------------------------------------------------- rendering workers
_W: dict = {}


def _worker_init(state: dict) -> None:
    _W.update(state)
    torch.set_num_threads(1)


def _render_frame(i: int) -> dict:
    char: Character = _W["char"]
    out: Path = _W["out"]
    hmd = _W["hmd"]
    body = _W["body"][i]
    T_head = _W["T_head"][i] if hmd else None
    lighting = _W["lighting"]
    stats = {}
    # studio views: body (+ headset) only, against the backdrop; the ego view also sees the room
    for cams, room in ((_W["views"], None), ([_W["ego"][i]], _W["room"])):
        if not cams:
            continue
        rc = Raycaster(build_scene(char, body, T_head, room), _W["appearance"], lighting)
        for cam in cams:
            r = rc.render(cam)
            name = cam.name
            cv2.imwrite(str(out / "images" / name / f"{i:06d}.jpg"), r.rgb[:, :, ::-1],
                        [cv2.IMWRITE_JPEG_QUALITY, _W["jpeg_quality"]])
            cv2.imwrite(str(out / "masks" / name / f"{i:06d}.png"), r.alpha)
            cv2.imwrite(str(out / "labels" / name / f"{i:06d}.png"), r.label)
            if name == "ego":
                cv2.imwrite(str(out / "depth" / name / f"{i:06d}.png"),
                            np.clip(r.depth * 1000.0, 0, 65535).astype(np.uint16))
                stats["ego_rgb"] = r.rgb
                stats["ego_label"] = r.label
                stats["ego_depth"] = r.depth
    return stats


def _keypoint_visibility(char, body: np.ndarray, T_head, ego: Camera, joints: np.ndarray, pix: np.ndarray,
                         hmd: bool) -> np.ndarray:
    scene = build_scene(char, body, T_head if hmd else None, None)
    rays = RayMeshIntersector(scene.mesh())
    c2w = ego.camera_to_world
    pc = (joints - c2w[:3, 3]) @ c2w[:3, :3]
    inside = (pc[:, 2] > 0) & (pix[:, 0] >= 0) & (pix[:, 0] < ego.width) & (pix[:, 1] >= 0) & (pix[:, 1] < ego.height)
    d = joints - c2w[:3, 3]
    dist = np.linalg.norm(d, axis=1)
    _tri, ray, loc = rays.intersects_id(np.repeat(c2w[None, :3, 3], len(d), 0), d / dist[:, None],
                                       multiple_hits=False, return_locations=True)
    first = np.full(len(d), np.inf)
    first[ray] = np.linalg.norm(loc - c2w[:3, 3], axis=1)
    return inside & (first >= dist - OCCLUSION_MARGIN_M)


# ----------------------------------------------------------------------------- the capture
def capture(cfg: CaptureConfig, out: Path, progress: Progress | None = None, char: Character | None = None,
            look=None, lighting=None, style: str | None = None, motion: tuple[np.ndarray, list[dict]] | None = None) -> dict:
    """Write one dataset. ``char``/``look``/``lighting``/``style`` override the subject's and ``motion`` (θ [T, 54],
    clip spans) the retargeted ``cfg.motion`` clips (generic studio: a perturbed motion built from them)."""
    if cfg.sequence not in SEQUENCES:
        raise InvalidInputError(f"unknown sequence {cfg.sequence!r}; known: {', '.join(SEQUENCES)}")
    if cfg.size < 16 or cfg.size > 4096:
        raise InvalidInputError("--size must be between 16 and 4096 (4K)")
    if not 0.05 <= cfg.ego_scale <= 1.0:
        raise InvalidInputError("--ego-scale must be in [0.05, 1]")
    t0 = time.perf_counter()
    views = select_views(cfg.views, cfg.size)
    char = char or AvatarBundle.open(cfg.subject).character()
    clips = cfg.motion or sequence_clips(cfg.sequence)
    if motion is None:
        theta, spans = sequence_motion(char, clips)
    else:
        theta, spans = np.asarray(motion[0], dtype=np.float32), motion[1]
        if theta.ndim != 2 or theta.shape[1] != S.NUM_DOF or not np.isfinite(theta).all():
            raise InvalidInputError(f"motion override must be a finite [T, {S.NUM_DOF}], got {theta.shape}")
    if cfg.frames is not None:
        if cfg.frames < 1:
            raise InvalidInputError("--frames must be ≥ 1")
        theta = theta[: cfg.frames].copy()
        theta[:, [0, 2]] -= theta[:, [0, 2]].mean(0, keepdims=True)  # the excerpt stays in the dome's centre
    T = len(theta)
    hmd = cfg.sequence in HMD_SEQUENCES if cfg.hmd is None else cfg.hmd
    warm = warmup_motion(char, theta[0])
    sim = ClothSimulator(char, style or cfg.subject, fps=FPS, seed=cfg.seed)
    for th in warm:
        sim.step(th)
    if cfg.stride < 1 or not 0 <= cfg.offset < cfg.stride:
        raise InvalidInputError(f"--stride must be ≥ 1 and the offset in [0, stride), got {cfg.stride}, {cfg.offset}")
    keep = np.arange(cfg.offset, T, cfg.stride)  # recorded frames; the cloth is simulated at every 25 fps frame
    theta_25fps = theta
    body = np.empty((len(keep), char.body.vertices.shape[0], 3), dtype=np.float32)
    lbs = np.empty_like(body)
    k = 0
    for i, th in enumerate(theta):
        b, l_ = sim.step(th)
        if k < len(keep) and keep[k] == i:
            body[k], lbs[k] = b, l_
            k += 1
    theta = theta[keep]
    T = len(theta)
    fps = FPS / cfg.stride
    theta_t = torch.from_numpy(theta)
    with torch.no_grad():
        joints = char.keypoints(theta_t).numpy()
        T_head_all = char.forward_kinematics(theta_t)[:, S.JOINT_NAMES.index("head")].double().numpy()
    c2w = head_poses(char, theta_t)
    ego0 = ego_camera(cfg.ego_scale)
    egos = []
    for i in range(T):
        cam = Camera("ego", ego0.model, ego0.width, ego0.height, ego0.K, np.linalg.inv(c2w[i]), ego0.D, ego0.fov_deg)
        egos.append(cam)
    kp2d = np.stack([egos[i].project(joints[i]) for i in range(T)]).astype(np.float32)
    vis = np.stack([_keypoint_visibility(char, body[i], T_head_all[i], egos[i], joints[i], kp2d[i], hmd)
                    for i in range(T)])

    out.mkdir(parents=True, exist_ok=True)
    for cam in [*views, ego0]:
        for sub in ("images", "masks", "labels"):
            (out / sub / cam.name).mkdir(parents=True, exist_ok=True)
    (out / "depth" / "ego").mkdir(parents=True, exist_ok=True)
    state = dict(char=char, out=out, hmd=hmd, body=body, T_head=T_head_all, views=views, ego=egos,
                 room=room_mesh(outdoor=cfg.outdoor), lighting=lighting or (OUTDOOR if cfg.outdoor else STUDIO),
                 appearance=Appearance.for_character(char, look),
                 jpeg_quality=cfg.jpeg_quality)
    ego_frames = [None] * T
    t_render = time.perf_counter()
    if cfg.workers > 1 and T > 1:
        ctx = mp.get_context("fork")
        with ctx.Pool(cfg.workers, initializer=_worker_init, initargs=(state,)) as pool:
            for k, (i, st) in enumerate(zip(range(T), pool.imap(_render_frame, range(T), chunksize=1), strict=True)):
                ego_frames[i] = st["ego_rgb"]
                if progress:
                    progress(k + 1, T)
    else:
        _worker_init(state)
        for i in range(T):
            ego_frames[i] = _render_frame(i)["ego_rgb"]
            if progress:
                progress(i + 1, T)
    render_s = time.perf_counter() - t_render

    write_video(out / "ego.mp4", ego_frames, fps)
    write_head_pose_csv(out / "head_pose.csv", c2w)
    tmpl_idx = char.template_body_vertex.numpy()
    np.savez_compressed(
        out / "motion.npz", theta=theta, joints_world=joints, head_pose=c2w.astype(np.float64),
        ego_keypoints_2d=kp2d, ego_keypoints_visible=vis, fps=np.float32(fps),
        frame_index=keep.astype(np.int32), theta_25fps=theta_25fps,
        dof_names=np.array(S.DOF_NAMES), keypoint_names=np.array(S.KEYPOINT_NAMES),
    )
    np.savez_compressed(
        out / "meshes.npz", body_vertices=body, body_faces=char.body.faces.numpy().astype(np.int32),
        template_vertices=body[:, tmpl_idx], template_faces=char.template.faces.numpy().astype(np.int32),
        template_body_vertex=tmpl_idx.astype(np.int32),
    )
    cameras = {"fps": fps, "cameras": [c.to_json() for c in views] + [ego0.to_json()],
               "ego_mount_camera_to_head": ego_mount(char).tolist()}
    (out / "cameras.json").write_text(json.dumps(cameras, indent=1))
    loose = sim.body_looseness > 0.5
    diff = np.linalg.norm(body - lbs, axis=-1)
    meta = {
        "format": DATASET_FORMAT, "version": DATASET_VERSION, "subject": cfg.subject, "sequence": cfg.sequence,
        "hmd": hmd, "frames": T, "fps": fps, "stride": cfg.stride, "clips": spans, "views": [c.name for c in views],
        "lighting": lighting.name if lighting else ("outdoor" if cfg.outdoor else "studio"), "config": asdict(cfg),
        "phenotype": char.meta.get("phenotype"),
        "cloth_minus_lbs_cm": {"loose_mean": float(diff[:, loose].mean() * 100), "loose_max": float(diff[:, loose].max() * 100),
                               "all_mean": float(diff.mean() * 100)},
        "seconds": {"total": time.perf_counter() - t0, "render": render_s},
        "python": platform.python_version(), "label_values": {"background": 0, "headset": LABEL_HEADSET,
                                                                **{p: i + 1 for i, p in enumerate(S.PARTS)}},
    }
    (out / "dataset.json").write_text(json.dumps(meta, indent=1))
    (out / "README.md").write_text(dataset_readme(meta))
    return meta


def dataset_readme(meta: dict) -> str:
    views = ", ".join(meta["views"]) or "none (ego only)"
    return f"""# egoavatar studio dataset — subject {meta['subject']}, sequence {meta['sequence']}

Written by egoavatar's virtual studio (`{meta['config'].get('command') or 'egoavatar studio capture'}`).
{meta['frames']} frames at {meta['fps']:g} fps; headset: {'yes' if meta['hmd'] else 'no'}; lighting: {meta['lighting']}.
Studio views: {views}; plus the egocentric fisheye camera `ego`.

Units: metres, radians, seconds. World: y up, the studio floor is y = 0. Cameras: OpenCV
conventions (x right, y down, z forward); `world_to_camera` is a row-major 4×4.

| file | content |
|------|---------|
| `dataset.json` | metadata: clips and their frame spans, configuration, cloth-minus-LBS statistics, timings |
| `cameras.json` | every camera: `name`, `model` (`pinhole`/`opencv_fisheye`), `width`, `height`, `K` (3×3), `D` (k1..k4), `world_to_camera` (4×4; the ego camera's per-frame pose is `head_pose` in motion.npz) |
| `motion.npz` | `theta` [T,54] (docs/SKELETON.md), `joints_world` [T,25,3], `head_pose` [T,4,4] ego camera-to-world, `ego_keypoints_2d` [T,25,2] pixels (OpenCV fisheye projection), `ego_keypoints_visible` [T,25], `fps`; `frame_index` [T] (index of each recorded frame at 25 fps) and `theta_25fps` (the full 25 fps motion, for motion windows when `--stride` > 1) |
| `meshes.npz` | `body_vertices` [T,Vb,3] clothed ground-truth surfaces (full resolution), `body_faces`; `template_vertices` [T,V,3] the same surfaces registered on the template (for P2SD), `template_faces`, `template_body_vertex` |
| `images/<camera>/NNNNNN.jpg` | RGB |
| `masks/<camera>/NNNNNN.png` | alpha: 255 on the body and headset |
| `labels/<camera>/NNNNNN.png` | part labels: 0 background, 1..10 body parts ({', '.join(f"{k}={v}" for k, v in meta['label_values'].items() if k not in ('background',))}); the head mask for metrics is head + headset |
| `depth/ego/NNNNNN.png` | ego ray depth, uint16 millimetres |
| `ego.mp4` | the egocentric driving video (H.264, {meta['fps']:g} fps) |
| `head_pose.csv` | `frame,tx,ty,tz,qw,qx,qy,qz`: ego camera-to-world per video frame (the gateway's upload format) |

Motion capture: {', '.join(c['clip'] for c in meta['clips'])}. The data used in this project was obtained
from mocap.cs.cmu.edu. The database was created with funding from NSF EIA-0196217.
"""
