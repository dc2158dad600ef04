"""The pipeline's motion on a studio capture, cached: the bundle's EgoPoseDetector over every ego frame
(``detections_<subject>.npz`` next to the dataset), then the streaming IKSolver."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from egoavatar.bundle import AvatarBundle, sha256_file
from egoavatar.dataset import StudioDataset, write_npz
from egoavatar.evaluation.pose import detect_dataset
from egoavatar.ik_solver import IKSolver
from egoavatar.pose_detector import EgoPoseDetector


def cached_detections(model_file: Path, dataset: Path, out: Path) -> Path:
    """A detector model file over a dataset's ego frames -> .npz ``out`` (joints_world, confidence, silhouette,
    flip_test, model_sha256), reused when it was made by this model file (its sha256: another detector of the
    same subject, e.g. a copy of an earlier bundle, has its own) with the same flip test."""
    det = EgoPoseDetector(model_file, threads=1)
    digest = sha256_file(model_file)
    if out.is_file():
        with np.load(out) as cached:
            if {"silhouette", "flip_test", "model_sha256"} <= set(cached.files) and \
                    str(cached["model_sha256"]) == digest and bool(cached["flip_test"]) == det.flip_test:
                return out
    found = detect_dataset(det, Path(dataset))
    joints, conf = [d.joints_world for d in found], [d.confidence for d in found]
    sil = [(d.silhouette >= 0.5).astype(np.uint8) for d in found]
    return write_npz(out, joints_world=np.stack(joints), confidence=np.stack(conf), silhouette=np.stack(sil),
                     flip_test=np.array(det.flip_test), model_sha256=np.array(digest))


def detector_joints(avatar: str | Path, dataset: Path) -> Path:
    """The bundle's EgoPoseDetector over a dataset (``cached_detections``, as ``detections_<subject>.npz`` next
    to it)."""
    bundle = AvatarBundle.open(avatar)
    return cached_detections(bundle.path("pose_detector"), Path(dataset),
                             Path(dataset) / f"detections_{bundle.subject}.npz")


def detector_theta(avatar: str | Path, dataset: Path) -> np.ndarray:
    """θ [T, 54] of the streaming IKSolver on the bundle's detections of a dataset (the pipeline's motion; one
    session per stretch of continuous motion, ``StudioDataset.segments``)."""
    det = np.load(detector_joints(avatar, dataset))
    solver = IKSolver.from_bundle(AvatarBundle.open(avatar))
    out = []
    for seg in StudioDataset(dataset).segments:
        sess = solver.session()
        out += [sess.step(j, c).theta[0] for j, c in zip(det["joints_world"][seg], det["confidence"][seg], strict=True)]
    return np.stack(out)
