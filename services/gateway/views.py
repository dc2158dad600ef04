"""Requested output views: the named views of egoavatar.views (front, orbit, ego, side, back) and/or explicit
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
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from egoavatar.cameras import Camera, look_at
from egoavatar.errors import InvalidInputError
from egoavatar.headset import headset_camera
from egoavatar.v1 import egoavatar_pb2 as pb
from egoavatar.views import DEFAULT_SIZE, NAMED_VIEWS, camera_to_proto, named_view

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
    target = np.array([root_hint[0], max(root_hint[1], 0.5), root_hint[2]])
    eye = target + orbit.distance * np.array([math.sin(orbit.azimuth) * math.cos(orbit.elevation),
                                              math.sin(orbit.elevation), math.cos(orbit.azimuth) * math.cos(orbit.elevation)])
    return Camera("viewer", "pinhole", size, size, pinhole_K(size, size), look_at(eye, target))


@dataclass(frozen=True)
class ViewSpec:
    """Named views and/or explicit cameras (dicts in egoavatar.cameras.Camera JSON form)."""

    named: tuple[str, ...] = ("front",)
    cameras: tuple[dict[str, Any], ...] = field(default_factory=tuple)

    def names(self) -> list[str]:
        return list(self.named) + [c["name"] for c in self.cameras]

    def to_json(self) -> str:
        return json.dumps({"named": list(self.named), "cameras": list(self.cameras)})

    @classmethod
    def from_json(cls, text: str) -> ViewSpec:
        d = json.loads(text)
        # "presets": the key of job records written before the rename, still in a durable Redis after an upgrade
        return cls(tuple(d["named"] if "named" in d else d["presets"]), tuple(d["cameras"]))

    def cameras_for(self, seq: int, root_hint: np.ndarray, camera_to_world: np.ndarray, ego_size: tuple[int, int],
                    viewer: Orbit | None = None) -> list[pb.VirtualCamera]:
        """Frame ``seq``'s views given the avatar root hint [3] and the headset pose [4, 4];
        ``viewer`` adds the live viewer's camera."""
        cams = []
        for p in self.named:
            if p == "ego":
                cam = headset_camera(ego_size[0], ego_size[1], np.asarray(camera_to_world, float).ravel().tolist())
                cam.name = "ego"
            else:
                cam = named_view(p, root_hint, seq)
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
    """A form value: view names ("front", "front,ego") or a JSON list of cameras and/or view names."""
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
        raise InvalidInputError(f"views must be view names ({', '.join(NAMED_VIEWS)}) or a JSON list of virtual cameras")
    named, cameras = [], []
    for item in value:
        if isinstance(item, str):
            if item not in NAMED_VIEWS:
                raise InvalidInputError(f"unknown named view {item!r}; use {', '.join(NAMED_VIEWS)} or a JSON camera")
            if item not in named:
                named.append(item)
        elif isinstance(item, dict):
            cameras.append(_check_camera(item, max_pixels))
        else:
            raise InvalidInputError(f"a view must be a view name or a camera object, got {type(item).__name__}")
    names = named + [c["name"] for c in cameras]
    if len(names) > max_views:
        raise InvalidInputError(f"{len(names)} views requested; the limit is {max_views}")
    if len(set(names)) != len(names) or "viewer" in names:
        raise InvalidInputError("view names must be unique (and 'viewer' is reserved for the live viewer)")
    return ViewSpec(tuple(named), tuple(cameras))


def _finite(values: list[float], what: str) -> list[float]:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be finite numbers")
    return values


class CameraSpec(BaseModel):
    """A virtual camera as a client describes it (JSON in ``views``, or a Headset SessionConfig): every
    field checked here, at the edge, so a bad camera is a 4xx with a message and never a late failure."""

    model_config = ConfigDict(extra="forbid", strict=False)

    name: str = Field(pattern=NAME.pattern)
    model: Literal["pinhole", "opencv_fisheye"] = "pinhole"
    width: int = Field(ge=8, le=4096)
    height: int = Field(ge=8, le=4096)
    fov_deg: float | None = Field(default=None, gt=0.0, lt=180.0, allow_inf_nan=False)
    K: list[float] | None = Field(default=None, min_length=9, max_length=9)
    D: list[float] | None = Field(default=None, min_length=4, max_length=4)
    world_to_camera: list[float] = Field(default_factory=lambda: np.eye(4).ravel().tolist(), min_length=16, max_length=16)

    @field_validator("world_to_camera", "K", mode="before")
    @classmethod
    def _flatten(cls, v):
        """Matrices come as a flat list or as rows (K 3×3, world_to_camera 4×4)."""
        if isinstance(v, list | tuple) and v and all(isinstance(r, list | tuple) for r in v):
            return [x for r in v for x in r]
        return v

    @field_validator("world_to_camera", "D")
    @classmethod
    def _finite_values(cls, v, info):
        return None if v is None else _finite(v, info.field_name)

    @field_validator("K")
    @classmethod
    def _intrinsics(cls, v):
        if v is None:
            return v
        _finite(v, "K")
        if not (v[0] > 0 and v[4] > 0):
            raise ValueError("K must have positive focal lengths (K[0][0], K[1][1])")
        if v[6:] != [0.0, 0.0, 1.0]:
            raise ValueError("K's last row must be [0, 0, 1]")
        return v

    @model_validator(mode="after")
    def _rigid(self) -> CameraSpec:
        T = np.asarray(self.world_to_camera).reshape(4, 4)
        R = T[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-6:
            raise ValueError("world_to_camera must be a rigid transform")
        return self


def _check_camera(d: dict[str, Any], max_pixels: int) -> dict[str, Any]:
    """A JSON camera, validated by ``CameraSpec`` and bounded -> Camera JSON."""
    if not isinstance(d.get("name"), str) or not NAME.match(d["name"]):
        raise InvalidInputError(f"camera name {d.get('name')!r} must be 1-32 characters [A-Za-z0-9_-]")
    try:
        spec = CameraSpec.model_validate(d)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "camera"
        detail = "size must be within 8..4096 pixels" if where in ("width", "height") else first["msg"]
        raise InvalidInputError(f"camera {d['name']!r}: {where}: {detail}") from None
    K = spec.K if spec.K is not None else pinhole_K(spec.width, spec.height, spec.fov_deg or FOV_DEG).ravel().tolist()
    cam = Camera(spec.name, spec.model, spec.width, spec.height, np.asarray(K).reshape(3, 3),
                 np.asarray(spec.world_to_camera).reshape(4, 4), np.asarray(spec.D or [0.0, 0.0, 0.0, 0.0]))
    if cam.width * cam.height > max_pixels:
        raise InvalidInputError(f"camera {cam.name!r}: {cam.width}x{cam.height} is over {max_pixels} pixels")
    return cam.to_json()


def views_from_config(views: list[pb.VirtualCamera], named: list[str], max_views: int, max_pixels: int) -> ViewSpec:
    """The views of a Headset SessionConfig."""
    items: list[Any] = list(named)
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
