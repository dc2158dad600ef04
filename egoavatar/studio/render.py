"""Embree ray casting of a studio scene into pinhole or fisheye cameras.

Outputs per camera: RGB, alpha (body + headset), ray depth (metres along the ray, 0 where
nothing is hit), part labels (0 background/room, 1 + skeleton.PARTS index on the body,
scene.LABEL_HEADSET on the headset). Shading: Lambert with a few directional lights, shadow rays
for the key light, an ambient and a sky (hemisphere) term, so shading changes with pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from egoavatar.cameras import Camera
from egoavatar.studio.appearance import Appearance, Lighting, floor_albedo, headset_albedo, wall_albedo
from egoavatar.studio.scene import MAT_HEADSET, MAT_ROOM_FLOOR, MAT_ROOM_WALL, Scene

SHADOW_BIAS = 2e-3


@dataclass
class Render:
    rgb: np.ndarray  # [H, W, 3] uint8
    alpha: np.ndarray  # [H, W] uint8 (255 = body or headset)
    depth: np.ndarray  # [H, W] float32 metres along the ray
    label: np.ndarray  # [H, W] uint8


class Raycaster:
    """One scene (one frame), many cameras: the Embree BVH is built once."""

    def __init__(self, scene: Scene, appearance: Appearance, lighting: Lighting):
        self.scene, self.appearance, self.lighting = scene, appearance, lighting
        self.mesh = trimesh.Trimesh(scene.vertices, scene.faces, process=False)
        self.rays = RayMeshIntersector(self.mesh)
        hair = np.zeros(len(scene.vertices))
        hair[: len(appearance.hair_vertices)] = appearance.hair_vertices
        self.vertex_hair = hair

    def render(self, camera: Camera) -> Render:
        H, W = camera.height, camera.width
        origins, dirs, valid = camera.pixel_rays()
        sel = np.flatnonzero(valid)
        tri, ray, loc = self.rays.intersects_id(origins[sel], dirs[sel], multiple_hits=False, return_locations=True)
        pix = sel[ray]
        bg = np.array(self.lighting.background)
        rgb = np.tile(bg, (H * W, 1))
        rgb[~valid] = 0.0
        depth = np.zeros(H * W, dtype=np.float32)
        label = np.zeros(H * W, dtype=np.uint8)
        if len(tri):
            rgb[pix] = self._shade(tri, loc, dirs[pix])
            depth[pix] = np.linalg.norm(loc - origins[pix], axis=1)
            label[pix] = self.scene.face_label[tri]
        alpha = (label > 0).astype(np.uint8) * 255
        out = np.clip(rgb, 0.0, 1.0) ** (1 / 2.2)
        return Render((out.reshape(H, W, 3) * 255 + 0.5).astype(np.uint8), alpha.reshape(H, W),
                      depth.reshape(H, W), label.reshape(H, W))

    def _shade(self, tri: np.ndarray, loc: np.ndarray, view: np.ndarray) -> np.ndarray:
        s = self.scene
        corners = s.faces[tri]
        bary = trimesh.triangles.points_to_barycentric(s.vertices[corners], loc)
        bary = np.clip(bary, 0, 1)
        bary /= np.maximum(bary.sum(1, keepdims=True), 1e-12)
        mat = s.face_material[tri]
        body = tri < s.num_body_faces
        n = np.einsum("nc,ncd->nd", bary, s.normals[corners])
        fn = self.mesh.face_normals[tri]
        n = np.where(body[:, None], n, fn)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        n = np.where(((n * view).sum(1) > 0)[:, None], -n, n)
        rest = np.einsum("nc,ncd->nd", bary, s.rest[corners])
        albedo = np.zeros((len(tri), 3))
        if body.any():
            uv = np.einsum("nc,ncd->nd", bary[body], s.uv[tri[body]])
            hair = (bary[body] * self.vertex_hair[corners[body]]).sum(1)
            albedo[body] = self.appearance.albedo(mat[body], rest[body], uv, hair)
        for m, fn_ in ((MAT_ROOM_FLOOR, lambda p: floor_albedo(self.lighting.floor, p)), (MAT_ROOM_WALL, wall_albedo),
                       (MAT_HEADSET, lambda p: headset_albedo(len(p)))):
            k = mat == m
            if k.any():
                albedo[k] = fn_(rest[k])
        light = np.tile(np.array(self.lighting.ambient), (len(tri), 1))
        light += np.array(self.lighting.sky) * (0.5 + 0.5 * n[:, 1:2])
        for L in self.lighting.lights:
            d = np.array(L.direction, dtype=np.float64)
            d /= np.linalg.norm(d)
            ndl = np.clip(n @ d, 0, None)
            if L.shadows:
                lit = ndl > 0
                if lit.any():
                    occluded = self.rays.intersects_any(loc[lit] + n[lit] * SHADOW_BIAS, np.tile(d, (lit.sum(), 1)))
                    ndl[np.flatnonzero(lit)[occluded]] = 0.0
            light += ndl[:, None] * np.array(L.colour)
        return albedo * light
