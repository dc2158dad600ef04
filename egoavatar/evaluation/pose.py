"""The EgoPoseDetector's evaluation (``egoavatar eval pose``, Table 2's shape): generic against personalised on a test
capture (a studio dataset or the finished parts of a parted one) — MPJPE and PA-MPJPE in the ego camera frame,
overall, per joint group and per clip, silhouette IoU, ms per frame."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from egoavatar.bundle import AvatarBundle
from egoavatar.character.skeleton import KEYPOINT_GROUPS
from egoavatar.dataset import StudioDataset, body_mask, find_datasets
from egoavatar.evaluation.metrics import mpjpe, pa_mpjpe
from egoavatar.pose_detector import NUM_JOINTS, Detections, EgoPoseDetector, generic_model_path


def detect_dataset(det: EgoPoseDetector, dataset: Path) -> list[Detections]:
    """A detector over every ego frame of a studio dataset -> its Detections, in frame order."""
    ds = StudioDataset(dataset)
    cam = ds.ego_camera
    _, _, c2w = ds.ego_joints()
    return [det.detect(np.ascontiguousarray(ds.image("ego", i)), cam, c2w[i]) for i in range(len(c2w))]


def frame_clips(meta: dict, frames: np.ndarray) -> list[str]:
    """The clip each recorded frame of a studio dataset shows (``meta``: its dataset.json; the clip spans count 25
    fps motion frames, recorded frame i is motion frame offset + i·stride); "" for the blends between clips."""
    stride, offset = int(meta.get("stride", 1)), int(meta.get("config", {}).get("offset", 0))
    spans = meta.get("clips") or []
    motion = offset + np.asarray(frames) * stride
    out = np.full(len(motion), "", dtype=object)
    for sp in spans:
        out[(motion >= sp["start"]) & (motion < sp["start"] + sp["frames"])] = sp["clip"]
    return [str(c) for c in out]


def evaluate_model(model: Path, dataset: Path, threads: int = 1, every: int = 1,
                   limit: int | None = None, flip_test: bool | None = None) -> dict:
    """Run an exported detector over a studio dataset or a parted capture (every finished part): MPJPE / PA-MPJPE
    (camera frame, cm) overall, per joint group and per clip, silhouette IoU, ms per frame."""
    det = EgoPoseDetector(model, threads=threads, providers=["CPUExecutionProvider"], flip_test=flip_test)
    preds, gts, clip_of, world_err, inter, union, ms = [], [], [], [], 0, 0, []
    for part in find_datasets(Path(dataset)):
        ds = StudioDataset(part)
        cam = ds.ego_camera
        joints_cam, _, c2w = ds.ego_joints()
        frames = np.arange(0, len(joints_cam), max(1, every))[:limit]
        for i in frames:
            d = det.detect(np.ascontiguousarray(ds.image("ego", i)), cam, c2w[i])
            preds.append(d.joints_cam)
            ms.append(d.ms)
            gt_world = (c2w[i, :3, :3] @ joints_cam[i].T).T + c2w[i, :3, 3]
            world_err.append(np.linalg.norm(d.joints_world - gt_world, axis=-1).mean())
            sil, gt = d.silhouette >= 0.5, body_mask(ds.labels("ego", i))
            inter += int((sil & gt).sum())
            union += int((sil | gt).sum())
        gts.append(joints_cam[frames].astype(np.float64))
        clip_of += frame_clips(ds.meta, frames)
    pred, gt = np.stack(preds).astype(np.float64).reshape(-1, NUM_JOINTS, 3), np.concatenate(gts)
    err = np.linalg.norm(pred - gt, axis=-1) * 100  # [F, J] cm
    clip_of = np.array(clip_of)
    timed = ms[min(5, len(ms) - 1):]  # the first runs warm the session up
    return {"mpjpe_cm": float(np.mean(mpjpe(pred, gt)) * 100), "pa_mpjpe_cm": float(np.mean(pa_mpjpe(pred, gt)) * 100),
            "mpjpe_world_cm": float(np.mean(world_err) * 100), "silhouette_iou": inter / max(union, 1),
            "groups_cm": {g: float(err[:, list(idx)].mean()) for g, idx in KEYPOINT_GROUPS.items()},
            "clips_cm": {c: float(err[clip_of == c].mean()) for c in dict.fromkeys(clip_of) if c},
            "frames": len(pred), "ms_per_frame_onnx": float(np.mean(timed)), "threads": threads,
            "flip_test": det.flip_test}


def eval_pose(avatar: str | Path, dataset: str | Path, json_out: str | Path | None = None,
              generic: str | Path | None = None, threads: int = 1, every: int = 1, flip_test: bool | None = None) -> dict:
    """Generic vs personalised detector on a test_hmd dataset -> the metrics dict (also written as JSON)."""
    bundle = AvatarBundle.open(avatar)
    personal = evaluate_model(bundle.path("pose_detector"), Path(dataset), threads, every, flip_test=flip_test)
    gen = evaluate_model(Path(generic) if generic else generic_model_path(), Path(dataset), threads, every,
                         flip_test=flip_test)
    result = {"avatar": bundle.subject, "dataset": str(dataset),
              "mpjpe_cm_generic": gen["mpjpe_cm"], "mpjpe_cm_personalized": personal["mpjpe_cm"],
              "pa_mpjpe_cm_generic": gen["pa_mpjpe_cm"], "pa_mpjpe_cm_personalized": personal["pa_mpjpe_cm"],
              "mpjpe_world_cm_personalized": personal["mpjpe_world_cm"],
              "silhouette_iou": personal["silhouette_iou"], "silhouette_iou_generic": gen["silhouette_iou"],
              "groups_cm_personalized": personal["groups_cm"], "groups_cm_generic": gen["groups_cm"],
              "clips_cm_personalized": personal["clips_cm"], "clips_cm_generic": gen["clips_cm"],
              "frames": personal["frames"], "ms_per_frame_onnx": personal["ms_per_frame_onnx"], "threads": threads,
              "flip_test": personal["flip_test"]}
    if json_out:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(json.dumps(result, indent=1) + "\n")
    return result
