"""The studio's cameras: a dome of pinhole cameras and the head-mounted, down-facing fisheye.

The ego camera is rigidly attached to the head joint: mounted 12 cm from the top of the head and
17.5 cm in front of the face (paper supp. "Camera Setup"; we read "12 cm from the top" as 12 cm
below the crown, i.e. at brow height on a stick in front of the face, the EgoCap / mo2cap2 rig — a
camera above the crown would see mostly its wearer's scalp), its optical axis pointing down and
tilted towards the body, so that its image shows the shoulders at the top and the feet towards the
centre (the mo2cap2 / EgoWholeMocap look). Its camera-to-world pose per frame is the "tracked
headset pose".
"""

from __future__ import annotations

import numpy as np
import torch

from egoavatar.cameras import Camera, look_at
from egoavatar.character import skeleton as S
from egoavatar.character.model import Character

EGO_NATIVE = (1280, 1024)
EGO_FOCAL_PX = 330.0  # at native resolution: the 1024-px image height spans ~178° (image circle ≈ the short side)
EGO_D = np.array([0.018, -0.0045, 0.0011, -0.00012])  # k1..k4, monotone up to θ = 100°
EGO_FOV_DEG = 190.0
EGO_BELOW_CROWN_M = 0.12
EGO_FRONT_OF_FACE_M = 0.175
EGO_TILT_DEG = 20.0  # optical axis tilted from straight down towards the body
DOME_RADIUS_M = 4.0
DOME_CENTRE = np.array([0.0, 1.0, 0.0])
DOME_FOV_DEG = 46.0
NUM_TRAIN_VIEWS, NUM_HOLDOUT_VIEWS = 32, 5


def ego_camera(scale: float = 0.25) -> Camera:
    """The fisheye intrinsics at ``scale`` × the native 1280×1024 (pose set per frame)."""
    w, h = EGO_NATIVE
    K = np.array([[EGO_FOCAL_PX, 0.0, (w - 1) / 2], [0.0, EGO_FOCAL_PX, (h - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera("ego", "opencv_fisheye", w, h, K, np.eye(4), EGO_D, EGO_FOV_DEG).scaled(scale)


def ego_mount(char: Character) -> np.ndarray:
    """The ego camera's camera-to-world pose [4, 4] in the rest pose (θ = 0)."""
    v = char.template.vertices.numpy()
    head = char.template.parts.numpy() == S.PARTS.index("head")
    top = v[head, 1].max()
    front = v[head, 2].max()
    centre_x = float(char.joint_centers[S.JOINT_NAMES.index("head"), 0])
    eye = np.array([centre_x, top - EGO_BELOW_CROWN_M, front + EGO_FRONT_OF_FACE_M])
    tilt = np.deg2rad(EGO_TILT_DEG)
    z = np.array([0.0, -np.cos(tilt), -np.sin(tilt)])  # down, towards the body (-z)
    y = np.array([0.0, 0.0, 1.0]) - z[2] * z  # image "down" points forwards: feet below shoulders
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, y, z], axis=1)
    c2w[:3, 3] = eye
    return c2w


def head_poses(char: Character, theta: torch.Tensor) -> np.ndarray:
    """θ [T, 54] -> ego camera-to-world poses [T, 4, 4] (the headset tracking)."""
    with torch.no_grad():
        T_head = char.forward_kinematics(theta.float())[:, S.JOINT_NAMES.index("head")].double().numpy()
    return T_head @ ego_mount(char)


def dome_cameras(size: int, num_train: int = NUM_TRAIN_VIEWS, num_holdout: int = NUM_HOLDOUT_VIEWS) -> list[Camera]:
    """Pinhole cameras uniformly on the walls and ceiling; the hold-out views are interleaved."""
    n = num_train + num_holdout
    golden = np.pi * (3.0 - np.sqrt(5.0))
    lo, hi = np.sin(np.deg2rad(-5.0)), np.sin(np.deg2rad(72.0))
    cams = []
    f = 0.5 * size / np.tan(np.deg2rad(DOME_FOV_DEG) / 2)
    K = np.array([[f, 0.0, (size - 1) / 2], [0.0, f, (size - 1) / 2], [0.0, 0.0, 1.0]])
    holdout = set(np.round(np.linspace(0, n - 1, num_holdout + 2)[1:-1]).astype(int).tolist()) if num_holdout else set()
    while len(holdout) < num_holdout:
        holdout.add(max(set(range(n)) - holdout))
    ti = hi_ = 0
    for i in range(n):
        s = lo + (hi - lo) * (i + 0.5) / n
        r = np.sqrt(1 - s * s)
        eye = DOME_CENTRE + DOME_RADIUS_M * np.array([r * np.cos(golden * i), s, r * np.sin(golden * i)])
        eye[1] = max(eye[1], 0.25)
        if i in holdout:
            name, hi_ = f"holdout{hi_}", hi_ + 1
        else:
            name, ti = f"cam{ti:02d}", ti + 1
        cams.append(Camera(name, "pinhole", size, size, K, look_at(eye, DOME_CENTRE)))
    return cams
