"""Virtual output cameras: the named views (front, orbit, side, back, ego) and JSON/protobuf camera descriptions."""

from __future__ import annotations

import numpy as np

from egoavatar.cameras import Camera, look_at, pinhole_K
from egoavatar.errors import InvalidInputError

NAMED_VIEWS = ("front", "orbit", "ego", "side", "back")
DEFAULT_SIZE = 256
ORBIT_DEG_PER_FRAME = 3.0
REST_ROOT = np.array([0.0, 0.9, 0.0])  # the root of a standing avatar: the views' target before the first pose


def _pinhole(name: str, size: int, eye: np.ndarray, target: np.ndarray, fov_deg: float = 40.0) -> Camera:
    f = 0.5 * size / np.tan(np.deg2rad(fov_deg) / 2)
    return Camera(name, "pinhole", size, size, pinhole_K(f, size, size), look_at(eye, target))


def named_view(name: str, root: np.ndarray, seq: int, ego: Camera | None = None, size: int = DEFAULT_SIZE) -> Camera:
    """A named view following the avatar: root [3] is the skeleton root (pelvis) position in world."""
    target = np.array([root[0], max(root[1], 0.5), root[2]])
    dist = 3.0
    if name == "ego":
        if ego is None:
            raise InvalidInputError("the ego view needs the headset camera")
        return ego
    if name == "orbit":
        a = np.deg2rad(ORBIT_DEG_PER_FRAME * seq)
        eye = target + np.array([dist * np.sin(a), 0.3, dist * np.cos(a)])
    elif name == "front":
        eye = target + np.array([0.0, 0.3, dist])
    elif name == "side":
        eye = target + np.array([dist, 0.3, 0.0])
    elif name == "back":
        eye = target + np.array([0.0, 0.3, -dist])
    else:
        raise InvalidInputError(f"unknown named view {name!r}; known: {', '.join(NAMED_VIEWS)}")
    return _pinhole(name, size, eye, target)


def camera_from_proto(vc) -> Camera:
    """egoavatar.v1.VirtualCamera -> Camera, with clear errors."""
    if vc.model not in ("pinhole", "opencv_fisheye"):
        raise InvalidInputError(f"view {vc.name!r}: model must be pinhole or opencv_fisheye")
    if not (8 <= vc.width <= 4096 and 8 <= vc.height <= 4096):
        raise InvalidInputError(f"view {vc.name!r}: size must be within 8..4096 pixels")
    if len(vc.K) != 9 or len(vc.world_to_camera) != 16:
        raise InvalidInputError(f"view {vc.name!r}: K needs 9 values and world_to_camera 16")
    vals = np.array([*vc.K, *vc.world_to_camera, *vc.D], dtype=np.float64)
    if not np.isfinite(vals).all():
        raise InvalidInputError(f"view {vc.name!r}: non-finite camera values")
    return Camera(vc.name or "view", vc.model, vc.width, vc.height, np.array(vc.K).reshape(3, 3),
                  np.array(vc.world_to_camera).reshape(4, 4), np.array(list(vc.D) or [0, 0, 0, 0]))


def camera_to_proto(cam: Camera, vc) -> None:
    vc.name, vc.model, vc.width, vc.height = cam.name, cam.model, cam.width, cam.height
    vc.K[:] = cam.K.ravel().tolist()
    vc.D[:] = cam.D.ravel().tolist() if cam.model == "opencv_fisheye" else []
    vc.world_to_camera[:] = cam.world_to_camera.ravel().tolist()
