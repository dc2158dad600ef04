"""Requested output views: the presets of egoavatar.views (front, orbit, ego, side, back) and/or explicit
virtual cameras, made per frame; plus the live viewer's mouse-orbit camera.

Preset cameras follow the avatar (``root_hint``: the skeleton root's world position); the gateway takes
the hint from the headset pose track when there is one (known for every frame before it is
submitted), else from the last result's θ, as the embedded pipeline does.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from egoavatar.errors import InvalidInputError
from egoavatar.v1 import egoavatar_pb2 as pb
from egoavatar.views import DEFAULT_SIZE, PRESETS

ROOT_HEIGHT_M = 0.9  # the hint's height above the floor, as in the embedded pipeline
FOV_DEG = 40.0
NAME = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


@dataclass(frozen=True)
class Orbit:
    """The live viewer's camera around the avatar (browser mouse orbit)."""

    azimuth: float = 0.0  # radians; 0 looks at the avatar's front (camera on +z)
    elevation: float = 0.1
    distance: float = 3.0

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Orbit:
        try:
            az, el, dist = (float(d.get(k, v)) for k, v in (("azimuth", 0.0), ("elevation", 0.1), ("distance", 3.0)))
        except (TypeError, ValueError, AttributeError):
            raise InvalidInputError("orbit needs numbers azimuth, elevation (radians) and distance (metres)") from None
        if not all(math.isfinite(x) for x in (az, el, dist)):
            raise InvalidInputError("orbit values must be finite")
        return cls(az % (2 * math.pi), min(max(el, -1.2), 1.4), min(max(dist, 0.5), 20.0))


def pinhole_K(width: int, height: int, fov_deg: float = FOV_DEG) -> np.ndarray:
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def root_hint_from_head(camera_to_world: np.ndarray) -> np.ndarray:
    head = np.asarray(camera_to_world, float)[:3, 3]
    return np.array([head[0], ROOT_HEIGHT_M, head[2]])


def root_hint_from_theta(theta) -> np.ndarray:
    return np.asarray(theta[:3], float) + np.array([0.0, ROOT_HEIGHT_M, 0.0])


def viewer_camera(root_hint: np.ndarray, orbit: Orbit, size: int = DEFAULT_SIZE):
    from egoavatar.cameras import Camera, look_at

    target = np.array([root_hint[0], max(root_hint[1], 0.5), root_hint[2]])
    eye = target + orbit.distance * np.array([math.sin(orbit.azimuth) * math.cos(orbit.elevation),
                                              math.sin(orbit.elevation), math.cos(orbit.azimuth) * math.cos(orbit.elevation)])
    return Camera("viewer", "pinhole", size, size, pinhole_K(size, size), look_at(eye, target))


@dataclass(frozen=True)
class ViewSpec:
    """Presets by name and/or explicit cameras (dicts in egoavatar.cameras.Camera JSON form)."""

    presets: tuple[str, ...] = ("front",)
    cameras: tuple[dict[str, Any], ...] = field(default_factory=tuple)

    def names(self) -> list[str]:
        return list(self.presets) + [c["name"] for c in self.cameras]

    def to_json(self) -> str:
        return json.dumps({"presets": list(self.presets), "cameras": list(self.cameras)})

    @classmethod
    def from_json(cls, text: str) -> ViewSpec:
        d = json.loads(text)
        return cls(tuple(d["presets"]), tuple(d["cameras"]))

    def cameras_for(self, seq: int, root_hint: np.ndarray, camera_to_world: np.ndarray, ego_size: tuple[int, int],
                    viewer: Orbit | None = None) -> list[pb.VirtualCamera]:
        """Frame ``seq``'s views given the avatar root hint [3] and the headset pose [4, 4];
        ``viewer`` adds the live viewer's camera."""
        from egoavatar.cameras import Camera
        from egoavatar.pipeline.stages import headset_camera
        from egoavatar.views import camera_to_proto, preset_camera

        cams = []
        for p in self.presets:
            if p == "ego":
                cam = headset_camera(ego_size[0], ego_size[1], np.asarray(camera_to_world, float).ravel().tolist())
                cam.name = "ego"
            else:
                cam = preset_camera(p, root_hint, seq)
            cams.append(cam)
        cams += [Camera.from_json(c) for c in self.cameras]
        if viewer is not None:
            cams.append(viewer_camera(root_hint, viewer))
        out = []
        for cam in cams:
            vc = pb.VirtualCamera()
            camera_to_proto(cam, vc)
            out.append(vc)
        return out


def parse_views(value: str | list | None, max_views: int, max_pixels: int) -> ViewSpec:
    """A form value: preset names ("front", "front,ego") or a JSON list of cameras and/or preset names."""
    value = "front" if value is None or (isinstance(value, str) and not value.strip()) else value
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            try:
                value = json.loads(text)
            except json.JSONDecodeError as exc:
                raise InvalidInputError(f"views is not valid JSON: {exc}") from None
        else:
            value = [v.strip() for v in text.split(",") if v.strip()]
    if not isinstance(value, list) or not value:
        raise InvalidInputError(f"views must be preset names ({', '.join(PRESETS)}) or a JSON list of virtual cameras")
    presets, cameras = [], []
    for item in value:
        if isinstance(item, str):
            if item not in PRESETS:
                raise InvalidInputError(f"unknown view preset {item!r}; use {', '.join(PRESETS)} or a JSON camera")
            if item not in presets:
                presets.append(item)
        elif isinstance(item, dict):
            cameras.append(_check_camera(item, max_pixels))
        else:
            raise InvalidInputError(f"a view must be a preset name or a camera object, got {type(item).__name__}")
    names = presets + [c["name"] for c in cameras]
    if len(names) > max_views:
        raise InvalidInputError(f"{len(names)} views requested; the limit is {max_views}")
    if len(set(names)) != len(names) or "viewer" in names:
        raise InvalidInputError("view names must be unique (and 'viewer' is reserved for the live viewer)")
    return ViewSpec(tuple(presets), tuple(cameras))


def _check_camera(d: dict[str, Any], max_pixels: int) -> dict[str, Any]:
    """A JSON camera, validated as the render stage will (egoavatar.views.camera_from_proto) and bounded."""
    from egoavatar.cameras import Camera
    from egoavatar.views import camera_from_proto, camera_to_proto

    d = {"model": "pinhole", "world_to_camera": np.eye(4).tolist(), **d}
    if "K" not in d:
        try:
            d["K"] = pinhole_K(int(d["width"]), int(d["height"]), float(d.get("fov_deg", FOV_DEG))).tolist()
        except (KeyError, TypeError, ValueError):
            raise InvalidInputError("a camera needs width and height (and K, or fov_deg)") from None
    if not isinstance(d.get("name"), str) or not NAME.match(d["name"]):
        raise InvalidInputError(f"camera name {d.get('name')!r} must be 1-32 characters [A-Za-z0-9_-]")
    vc = pb.VirtualCamera()
    try:
        camera_to_proto(Camera.from_json(d), vc)
    except (TypeError, ValueError) as exc:  # InvalidInputError is a ValueError
        raise InvalidInputError(f"camera {d['name']!r}: {exc}") from None
    cam = camera_from_proto(vc)
    if cam.width * cam.height > max_pixels:
        raise InvalidInputError(f"camera {cam.name!r}: {cam.width}x{cam.height} is over {max_pixels} pixels")
    R = cam.world_to_camera[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.abs(cam.world_to_camera[3] - [0, 0, 0, 1]).max() > 1e-6:
        raise InvalidInputError(f"camera {cam.name!r}: world_to_camera must be a rigid transform")
    return cam.to_json()


def views_from_config(views: list[pb.VirtualCamera], presets: list[str], max_views: int, max_pixels: int) -> ViewSpec:
    """The views of a Headset SessionConfig."""
    items: list[Any] = list(presets)
    for v in views:
        d: dict[str, Any] = {"name": v.name, "model": v.model or "pinhole", "width": v.width, "height": v.height}
        if v.K:
            d["K"] = list(v.K)
        if v.D:
            d["D"] = list(v.D)
        if v.world_to_camera:
            d["world_to_camera"] = list(v.world_to_camera)
        items.append(d)
    return parse_views(items or None, max_views, max_pixels)
