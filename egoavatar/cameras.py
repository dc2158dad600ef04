"""Camera models: pinhole and the OpenCV fisheye (Kannala–Brandt, k1..k4), numpy and torch.

Conventions (OpenCV): camera frame x right, y down, z forward; pixel centres at integer
coordinates + 0.5 is NOT assumed here — these are OpenCV's continuous pixel coordinates, where
the centre of pixel (0, 0) is (0, 0). ``world_to_camera`` is a row-major 4×4 rigid transform acting
on column vectors. The fisheye model (cv2.fisheye): θ = atan2(r, z) with r = √(x² + y²),
θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸), (u, v) = K · (θd / r · (x, y), 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
import torch
from torch import Tensor

from egoavatar.errors import InvalidInputError

MODELS = ("pinhole", "opencv_fisheye")


# ----------------------------------------------------------------------------- torch (differentiable)
def fisheye_distort_theta(theta: Tensor, D: Tensor) -> Tensor:
    """θ [...], D [..., 4] broadcastable -> θd [...]"""
    t2 = theta * theta
    return theta * (1 + t2 * (D[..., 0] + t2 * (D[..., 1] + t2 * (D[..., 2] + t2 * D[..., 3]))))


def project_fisheye(points: Tensor, K: Tensor, D: Tensor, eps: float = 1e-9) -> Tensor:
    """points [..., 3] camera frame, K [3, 3], D [4] -> pixels [..., 2] (cv2.fisheye.projectPoints)."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    r = torch.sqrt(x * x + y * y + eps * eps)
    theta = torch.atan2(r, z)
    scale = fisheye_distort_theta(theta, D) / r
    u = K[0, 0] * x * scale + K[0, 1] * y * scale + K[0, 2]
    v = K[1, 1] * y * scale + K[1, 2]
    return torch.stack([u, v], dim=-1)


def project_pinhole(points: Tensor, K: Tensor) -> Tensor:
    """points [..., 3] camera frame (z > 0), K [3, 3] -> pixels [..., 2]."""
    z = points[..., 2:3]
    uv1 = points / z
    return uv1[..., :2] @ K[:2, :2].T + K[:2, 2]


def transform(world_to_camera: Tensor, points: Tensor) -> Tensor:
    """[4, 4] or [..., 4, 4], points [..., 3] -> [..., 3]"""
    return points @ world_to_camera[..., :3, :3].transpose(-1, -2) + world_to_camera[..., None, :3, 3] \
        if world_to_camera.dim() > 2 else points @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]


# ----------------------------------------------------------------------------- numpy
def fisheye_undistort_theta_np(theta_d: np.ndarray, D: np.ndarray, iters: int = 20) -> np.ndarray:
    """Invert θd(θ) by Newton's method (as cv2.fisheye.undistortPoints does)."""
    theta = np.clip(theta_d, -np.pi, np.pi).astype(np.float64).copy()
    k1, k2, k3, k4 = D
    for _ in range(iters):
        t2 = theta * theta
        f = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
        df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + 9 * k4 * t2)))
        theta = theta - f / np.where(np.abs(df) < 1e-12, 1e-12, df)
    return theta


def project_fisheye_np(points: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    return project_fisheye(torch.as_tensor(points, dtype=torch.float64), torch.as_tensor(K, dtype=torch.float64),
                           torch.as_tensor(D, dtype=torch.float64)).numpy()


def unproject_fisheye_np(pixels: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """pixels [..., 2] -> unit ray directions [..., 3] in the camera frame."""
    px = np.asarray(pixels, dtype=np.float64)
    y = (px[..., 1] - K[1, 2]) / K[1, 1]
    x = (px[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    theta_d = np.sqrt(x * x + y * y)
    theta = fisheye_undistort_theta_np(theta_d, np.asarray(D, dtype=np.float64))
    s = np.where(theta_d > 1e-12, np.sin(theta) / np.maximum(theta_d, 1e-12), 1.0)
    return np.stack([x * s, y * s, np.cos(theta)], axis=-1)


def unproject_pinhole_np(pixels: np.ndarray, K: np.ndarray) -> np.ndarray:
    px = np.asarray(pixels, dtype=np.float64)
    y = (px[..., 1] - K[1, 2]) / K[1, 1]
    x = (px[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    d = np.stack([x, y, np.ones_like(x)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def unproject_fisheye(pixels: Tensor, K: Tensor, D: Tensor) -> Tensor:
    """Torch wrapper of the numpy inverse (not differentiable): pixels [..., 2] -> unit rays [..., 3]."""
    out = unproject_fisheye_np(pixels.detach().cpu().double().numpy(), K.detach().cpu().double().numpy(),
                               D.detach().cpu().double().numpy())
    return torch.as_tensor(out, dtype=pixels.dtype, device=pixels.device)


# ----------------------------------------------------------------------------- camera objects
@dataclass
class Camera:
    name: str
    model: str  # "pinhole" | "opencv_fisheye"
    width: int
    height: int
    K: np.ndarray  # [3, 3]
    world_to_camera: np.ndarray  # [4, 4]
    D: np.ndarray = field(default_factory=lambda: np.zeros(4))  # [4] fisheye k1..k4
    fov_deg: float | None = None  # for fisheye: rays beyond half this angle are invalid

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise InvalidInputError(f"camera model must be one of {MODELS}, got {self.model!r}")
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.world_to_camera = np.asarray(self.world_to_camera, dtype=np.float64).reshape(4, 4)
        self.D = np.asarray(self.D, dtype=np.float64).reshape(4)

    @property
    def camera_to_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_to_camera)

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """[..., 3] world -> [..., 2] pixels."""
        pc = points_world @ self.world_to_camera[:3, :3].T + self.world_to_camera[:3, 3]
        if self.model == "pinhole":
            return pc[..., :2] / pc[..., 2:3] @ self.K[:2, :2].T + self.K[:2, 2]
        return project_fisheye_np(pc, self.K, self.D)

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> (origins [H*W, 3], unit directions [H*W, 3], valid [H*W]) in world, through pixel centres."""
        d, valid = _camera_rays(self.model, self.width, self.height, self.K.tobytes(), self.D.tobytes(), self.fov_deg)
        c2w = self.camera_to_world
        dirs = d @ c2w[:3, :3].T
        origins = np.broadcast_to(c2w[:3, 3], dirs.shape).copy()
        return origins, dirs, valid.copy()

    def scaled(self, factor: float) -> Camera:
        """Same camera at another resolution (K scaled about the OpenCV pixel grid)."""
        K = self.K.copy()
        K[0, :] *= factor
        K[1, :] *= factor
        K[0, 2] = (self.K[0, 2] + 0.5) * factor - 0.5
        K[1, 2] = (self.K[1, 2] + 0.5) * factor - 0.5
        return Camera(self.name, self.model, round(self.width * factor), round(self.height * factor), K,
                      self.world_to_camera, self.D, self.fov_deg)

    def to_json(self) -> dict[str, Any]:
        out = {"name": self.name, "model": self.model, "width": self.width, "height": self.height,
               "K": self.K.tolist(), "D": self.D.tolist(), "world_to_camera": self.world_to_camera.tolist()}
        if self.fov_deg is not None:
            out["fov_deg"] = self.fov_deg
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Camera:
        try:
            return cls(d["name"], d["model"], int(d["width"]), int(d["height"]), np.array(d["K"]),
                       np.array(d.get("world_to_camera", np.eye(4))), np.array(d.get("D", [0, 0, 0, 0])),
                       d.get("fov_deg"))
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidInputError(f"invalid camera description: {exc}") from None


def pinhole_K(f: float, width: int, height: int) -> np.ndarray:
    """K [3, 3] of focal length ``f`` pixels with the principal point at the image centre (OpenCV grid)."""
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 1.0, 0.0])) -> np.ndarray:
    """world_to_camera [4, 4] of an OpenCV camera at ``eye`` looking at ``target`` (y down in image)."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:
        x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.asarray(eye, float)
    return T


@lru_cache(maxsize=8)
def _camera_rays(model: str, width: int, height: int, K: bytes, D: bytes,
                 fov_deg: float | None) -> tuple[np.ndarray, np.ndarray]:  # -> [H*W, 3] camera frame, [H*W] valid
    """The intrinsics' unit rays through the pixel centres (read-only; cached: a moving camera of fixed intrinsics,
    the headset's, unprojects the same pixels every frame, and the fisheye's inverse is iterative)."""
    Km, Dm = np.frombuffer(K).reshape(3, 3).copy(), np.frombuffer(D).copy()
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    px = np.stack([u.ravel() - 0.5, v.ravel() - 0.5], -1)  # OpenCV: centre of pixel (0,0) is (0,0)
    if model == "pinhole":
        d = unproject_pinhole_np(px, Km)
        valid = np.ones(len(d), dtype=bool)
    else:
        d = unproject_fisheye_np(px, Km, Dm)
        theta = np.arccos(np.clip(d[:, 2], -1, 1))
        valid = theta <= np.deg2rad((fov_deg or 360.0) / 2)
        # beyond the monotonic range of θd(θ) the inverse is meaningless
        valid &= np.abs(project_fisheye_np(d, Km, Dm) - px).max(-1) < 0.05
    d.flags.writeable = valid.flags.writeable = False
    return d, valid
