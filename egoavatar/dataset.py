"""The reader of a studio capture (the dataset format of docs/STUDIO.md): metadata, cameras, motion, meshes and the
per-camera images, masks and part labels, for every training and evaluation path."""

from __future__ import annotations

import itertools
import json
import os
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from egoavatar.cameras import Camera
from egoavatar.character.model import Character
from egoavatar.errors import InvalidInputError

BODY_LABELS = (1, 10)  # part-label values of the body (the headset's label is above them)


def body_mask(labels: np.ndarray) -> np.ndarray:
    """Part labels [H, W] uint8 -> [H, W] bool: the body without the headset."""
    return (labels >= BODY_LABELS[0]) & (labels <= BODY_LABELS[1])


def find_datasets(root: str | Path) -> list[Path]:
    """A studio dataset, or a directory of them (a parted capture, ``studio generic`` output) -> the finished ones."""
    root = Path(root)
    if (root / "dataset.json").is_file():
        return [root]
    found = sorted(p.parent for p in root.glob("*/dataset.json"))
    if not found:
        raise InvalidInputError(f"{root} holds no studio dataset (no dataset.json in it or its subfolders)")
    return found


def full_rate_sequences(root: str | Path) -> list[list[Path]]:
    """A studio dataset or a parted capture -> its 25 fps sequences, each as the datasets whose frames interleave
    into it (one dataset; or every phase of one chunk, phase order, when all of the chunk's phases are finished).

    Temporal models (the MotionPrior, the IK's temporal term) need every frame: a chunk with a phase missing is
    left out, and so is a capture that holds none complete."""
    parts = find_datasets(root)
    if len(parts) == 1 and parts[0] == Path(root):
        stride = int(StudioDataset(root).meta.get("stride", 1))
        if stride != 1:
            raise InvalidInputError(f"{root} holds every {stride}th frame; this needs a 25 fps capture")
        return [parts]
    chunks: dict[str, list[tuple[int, int, Path]]] = {}  # <clip>_<start> -> (offset, stride, part)
    for part in parts:
        cfg = StudioDataset(part).meta.get("config", {})
        key = part.name.rsplit("_p", 1)[0].split("_", 2)[-1]  # part_NNNN_<clip>_<start>_p<phase> -> <clip>_<start>
        chunks.setdefault(key, []).append((int(cfg.get("offset", 0)), int(cfg.get("stride", 1)), part))
    out = []
    for found in chunks.values():
        found.sort()
        if [o for o, _, _ in found] == list(range(found[0][1])):
            out.append([part for _, _, part in found])
    if not out:
        raise InvalidInputError(f"{root}: no chunk of this parted capture has every phase finished (25 fps "
                                "sequences need them all: rerun the capture without --phase)")
    return out


def write_npz(path: str | Path, **arrays: np.ndarray) -> Path:
    """A compressed .npz written whole or not at all (a temporary file beside it, then renamed): a process
    reading the cache beside the one writing it never sees half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    try:
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def interleave(arrays: list[np.ndarray]) -> np.ndarray:
    """Per-phase arrays [T_p, ...] of one chunk (phase order) -> the full-rate array [Σ T_p, ...]."""
    out = np.empty((sum(len(a) for a in arrays), *arrays[0].shape[1:]), arrays[0].dtype)
    for k, a in enumerate(arrays):
        out[k::len(arrays)] = a
    return out


class StudioDataset:
    """One studio capture directory (``dataset.json`` is written last: a directory without it is unfinished)."""

    def __init__(self, root: str | Path, hint: str = ""):
        """``hint``: what to run to make a missing dataset, added to the error."""
        self.root = Path(root)
        if not (self.root / "dataset.json").is_file():
            raise InvalidInputError(f"{self.root} is not a finished studio dataset (no dataset.json){hint}")

    @cached_property
    def meta(self) -> dict[str, Any]:
        """``dataset.json``: subject, sequence, frames, fps, views, clips, configuration."""
        return json.loads((self.root / "dataset.json").read_text())

    @property
    def frames(self) -> int:
        return int(self.meta["frames"])

    @property
    def segments(self) -> list[slice]:
        """The dataset's stretches of continuous motion: the whole capture, or one per chunk of a parted capture
        merged by ``studio merge-parts`` (chunk after chunk, without a transition: a temporal model must start
        afresh at each)."""
        starts = {0}
        if "merged_from" in self.meta:
            starts |= {int(c["first_frame"]) for c in self.meta["clips"] if "first_frame" in c}
        bounds = [*sorted(s for s in starts if s < self.frames), self.frames]
        return [slice(a, b) for a, b in itertools.pairwise(bounds)]

    @cached_property
    def cameras(self) -> list[Camera]:
        """Every camera of ``cameras.json``: the dome's and ``ego`` (its per-frame pose is ``head_pose``)."""
        return [Camera.from_json(c) for c in json.loads((self.root / "cameras.json").read_text())["cameras"]]

    @property
    def dome_cameras(self) -> list[Camera]:
        """The studio views (every camera but the ego one)."""
        return [c for c in self.cameras if c.name != "ego"]

    @property
    def ego_camera(self) -> Camera:
        """The fisheye's intrinsics (world_to_camera: identity; ``headset.ego_camera_at`` places it per frame)."""
        for c in self.cameras:
            if c.name == "ego":
                return c
        raise InvalidInputError(f"{self.root}/cameras.json has no ego camera")

    def motion(self) -> dict[str, np.ndarray]:
        """``motion.npz``: theta [T, 54], joints_world [T, 25, 3], head_pose [T, 4, 4] (camera_to_world), ..."""
        with np.load(self.root / "motion.npz") as m:
            return dict(m)

    def ego_joints(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> joints in the ego camera frame [T, 25, 3] float32 (m), ego keypoints [T, 25, 2] float32 (pixels),
        head_pose [T, 4, 4] (ego camera_to_world)."""
        try:
            m = self.motion()
            joints_world, kp2d, c2w = m["joints_world"], m["ego_keypoints_2d"], m["head_pose"]
        except (OSError, KeyError, ValueError) as exc:
            raise InvalidInputError(f"{self.root}: cannot read motion.npz ({exc})") from None
        if joints_world.ndim != 3 or joints_world.shape[2] != 3 or c2w.shape != (len(joints_world), 4, 4):
            raise InvalidInputError(f"{self.root}: joints_world {joints_world.shape} / head_pose {c2w.shape} are not "
                                    "[T, J, 3] / [T, 4, 4]")
        w2c = np.linalg.inv(c2w)
        joints_cam = np.einsum("tij,tkj->tki", w2c[:, :3, :3], joints_world) + w2c[:, None, :3, 3]
        return joints_cam.astype(np.float32), kp2d.astype(np.float32), c2w

    def meshes(self) -> np.lib.npyio.NpzFile:
        """``meshes.npz`` (each array read when first indexed): body_vertices [T, Vb, 3], body_faces,
        template_vertices [T, V, 3], template_faces, template_body_vertex."""
        return np.load(self.root / "meshes.npz")

    def body_faces(self, char: Character) -> np.ndarray:
        """The ground-truth body's faces without its small disconnected pieces (the character's ``body_main_faces``),
        the surface P2SD measures to."""
        return self.meshes()["body_faces"][: char.meta.get("body_main_faces") or None]

    def _read(self, kind: str, camera: str, frame: int, ext: str, flags: int) -> np.ndarray:
        img = cv2.imread(str(self.root / kind / camera / f"{frame:06d}.{ext}"), flags)
        if img is None:
            raise InvalidInputError(f"{self.root}: missing {kind}/{camera}/{frame:06d}.{ext}")
        return img

    def image(self, camera: str, frame: int) -> np.ndarray:
        """RGB uint8 [H, W, 3]."""
        return self._read("images", camera, frame, "jpg", cv2.IMREAD_COLOR)[:, :, ::-1]

    def mask(self, camera: str, frame: int) -> np.ndarray:
        """Alpha uint8 [H, W]: 255 on the body and headset."""
        return self._read("masks", camera, frame, "png", cv2.IMREAD_GRAYSCALE)

    def labels(self, camera: str, frame: int) -> np.ndarray:
        """Part labels uint8 [H, W]: 0 background, 1 + part index on the body, ``headset.LABEL_HEADSET``."""
        return self._read("labels", camera, frame, "png", cv2.IMREAD_GRAYSCALE)
