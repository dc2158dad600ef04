"""The headset: its down-facing fisheye (the ego camera), where it sits on the head, and its tracked pose.

The ego camera is rigidly attached to the head joint: mounted 12 cm from the top of the head and
17.5 cm in front of the face (paper supp. "Camera Setup"; we read "12 cm from the top" as 12 cm
below the crown, i.e. at brow height on a stick in front of the face, the EgoCap / mo2cap2 rig — a
camera above the crown would see mostly its wearer's scalp), its optical axis pointing down and
tilted towards the body, so that its image shows the shoulders at the top and the feet towards the
centre (the mo2cap2 / EgoWholeMocap look). Its camera-to-world pose per frame is the "tracked
headset pose". The studio renders with it, the pipeline and the gateway read frames with it.
"""

from __future__ import annotations

import numpy as np
import torch

from egoavatar.cameras import Camera, pinhole_K
from egoavatar.character import skeleton as S
from egoavatar.character.model import Character
from egoavatar.errors import InvalidInputError

EGO_NATIVE = (1280, 1024)
EGO_FOCAL_PX = 330.0  # at native resolution: the 1024-px image height spans ~178° (image circle ≈ the short side)
EGO_D = np.array([0.018, -0.0045, 0.0011, -0.00012])  # k1..k4, monotone up to θ = 100°
EGO_FOV_DEG = 190.0
EGO_BELOW_CROWN_M = 0.12
EGO_FRONT_OF_FACE_M = 0.175
EGO_TILT_DEG = 20.0  # optical axis tilted from straight down towards the body
LABEL_HEADSET = len(S.PARTS) + 1  # part-label image value of headset pixels (body parts are 1..len(PARTS))


def ego_camera(scale: float = 0.25) -> Camera:
    """The fisheye intrinsics at ``scale`` × the native 1280×1024 (pose set per frame)."""
    w, h = EGO_NATIVE
    K = pinhole_K(EGO_FOCAL_PX, w, h)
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


def headset_camera(width: int, height: int, camera_to_world) -> Camera:
    """The headset's fisheye at this frame size and pose (``camera_to_world``: 16 values or [4, 4]), checked."""
    if width <= 0 or height <= 0 or abs(width / height - EGO_NATIVE[0] / EGO_NATIVE[1]) > 0.01:
        raise InvalidInputError(f"the headset camera is {EGO_NATIVE[0]}×{EGO_NATIVE[1]} (5:4); got {width}×{height}")
    c2w = np.asarray(camera_to_world, dtype=np.float64)
    if c2w.size != 16:
        raise InvalidInputError(f"expected 16 values for a (4, 4) matrix, got {c2w.size}")
    c2w = c2w.reshape(4, 4)
    if not np.isfinite(c2w).all():
        raise InvalidInputError("headset pose contains NaN or inf")
    R = c2w[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or abs(np.linalg.det(R) - 1) > 1e-3:
        raise InvalidInputError("headset pose rotation is not orthonormal")
    cam = ego_camera(width / EGO_NATIVE[0])
    cam.world_to_camera = np.linalg.inv(c2w)
    return cam


def ego_camera_at(ego: Camera, camera_to_world: np.ndarray) -> Camera:
    """The ego intrinsics ``ego`` at one frame's headset pose."""
    return Camera(ego.name, ego.model, ego.width, ego.height, ego.K, np.linalg.inv(camera_to_world), ego.D, ego.fov_deg)
