"""Differentiable silhouettes of a triangle mesh in pinhole and OpenCV-fisheye cameras.

Soft rasterisation (in the spirit of SoftRas): vertices are projected with the exact camera model
(``cameras.project_pinhole`` / ``cameras.project_fisheye``), each face is a straight-edged 2-D
triangle; a pixel centre inside any face has coverage 1, one outside sigmoid(−d / σ), d (pixels)
its distance to the nearest face, and 0 beyond ``reach`` — the gradient moves the contour. Only
(face, pixel) pairs within ``reach`` pixels of a face's bounding box are evaluated, so the cost
scales with the projected area, not faces × pixels; the numba kernels first mark the covered
pixels, then measure distances only around faces whose reach holds uncovered ones (the contour).
Pixel convention (OpenCV): the centre of pixel (col, row) is at (col, row). A face counts only if
all its vertices are in front of a pinhole camera (z > near) or inside a fisheye's field of view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import torch
from torch import Tensor

from egoavatar.cameras import Camera, project_fisheye, project_pinhole, transform
from egoavatar.errors import InvalidInputError


@dataclass(frozen=True)
class SoftRasterSettings:
    sigma_px: float = 0.5  # sharpness of the edge: D = sigmoid(signed distance / σ)
    reach_px: float = 2.0  # outside pixels farther than this from every face get coverage 0
    near_m: float = 0.02  # pinhole near plane
    max_face_px: int = 96  # faces whose bounding box is wider or taller than this are dropped (degenerate)
    min_area_px2: float = 1e-6  # zero-area faces are dropped


@dataclass
class RenderCameras:
    """One camera model and intrinsics shared by N extrinsics (a dome at one size, or an ego track)."""

    model: str  # "pinhole" | "opencv_fisheye"
    width: int
    height: int
    K: Tensor  # [3, 3]
    D: Tensor  # [4]
    world_to_camera: Tensor  # [N, 4, 4]
    max_theta: float = math.pi  # fisheye: half the field of view (radians)

    @classmethod
    def from_cameras(cls, cams: list[Camera], world_to_camera: np.ndarray | None = None,
                     dtype: torch.dtype = torch.float32) -> RenderCameras:
        """Cameras sharing a model and intrinsics; ``world_to_camera`` [N, 4, 4] overrides their extrinsics."""
        if not cams:
            raise InvalidInputError("no cameras")
        c0 = cams[0]
        for c in cams[1:]:
            if (c.model, c.width, c.height) != (c0.model, c0.width, c0.height) or not np.allclose(c.K, c0.K):
                raise InvalidInputError("RenderCameras needs cameras with one model, size and K")
        w2c = np.stack([c.world_to_camera for c in cams]) if world_to_camera is None else np.asarray(world_to_camera)
        if w2c.ndim != 3 or w2c.shape[1:] != (4, 4):
            raise InvalidInputError(f"world_to_camera must be [N, 4, 4], got {w2c.shape}")
        max_theta = math.radians(c0.fov_deg / 2) if c0.fov_deg else math.pi
        return cls(c0.model, c0.width, c0.height, torch.as_tensor(c0.K, dtype=dtype),
                   torch.as_tensor(c0.D, dtype=dtype), torch.as_tensor(w2c, dtype=dtype), max_theta)

    def __len__(self) -> int:
        return int(self.world_to_camera.shape[0])

    def select(self, index: Tensor | list[int]) -> RenderCameras:
        """The subset of extrinsics at ``index``."""
        return RenderCameras(self.model, self.width, self.height, self.K, self.D,
                             self.world_to_camera[torch.as_tensor(index, dtype=torch.long)], self.max_theta)

    def scaled(self, factor: float) -> RenderCameras:
        """Same cameras at another resolution (K scaled about the OpenCV pixel grid, as Camera.scaled)."""
        K = self.K.clone()
        K[0, :] *= factor
        K[1, :] *= factor
        K[0, 2] = (self.K[0, 2] + 0.5) * factor - 0.5
        K[1, 2] = (self.K[1, 2] + 0.5) * factor - 0.5
        return RenderCameras(self.model, round(self.width * factor), round(self.height * factor), K, self.D,
                             self.world_to_camera, self.max_theta)


def project_vertices(
    vertices: Tensor,  # [N, V, 3] world
    cameras: RenderCameras,  # N extrinsics
    near: float = 0.02,
) -> tuple[Tensor, Tensor]:  # pixels [N, V, 2], valid [N, V] bool
    """World vertices -> pixels and a visibility-in-principle flag (in front / inside the field of view)."""
    w2c = cameras.world_to_camera.to(vertices)
    pc = transform(w2c, vertices)
    K, D = cameras.K.to(vertices), cameras.D.to(vertices)
    if cameras.model == "pinhole":
        valid = pc[..., 2] > near
        safe = torch.where(valid[..., None], pc, torch.ones_like(pc))
        return project_pinhole(safe, K), valid
    if cameras.model == "opencv_fisheye":
        theta = torch.atan2(pc[..., :2].norm(dim=-1), pc[..., 2])
        return project_fisheye(pc, K, D), theta <= cameras.max_theta
    raise InvalidInputError(f"unknown camera model {cameras.model!r}")


def _pairs(
    tri: Tensor,  # [N, F, 3, 2] detached pixels
    face_ok: Tensor,  # [N, F] bool
    height: int, width: int, reach: float, s: SoftRasterSettings,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # image [M], face [M] of kept faces; pair -> kept face [P], pixel [P]
    """Enumerate (face, pixel) pairs with the pixel centre in the face's bounding box grown by ``reach``."""
    lo = torch.ceil(tri.amin(dim=2) - reach)
    hi = torch.floor(tri.amax(dim=2) + reach)
    lo_x, lo_y = lo[..., 0].clamp(0, width - 1), lo[..., 1].clamp(0, height - 1)
    hi_x, hi_y = hi[..., 0].clamp(0, width - 1), hi[..., 1].clamp(0, height - 1)
    e1, e2 = tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :]
    area = 0.5 * (e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]).abs()
    span = (tri.amax(dim=2) - tri.amin(dim=2)).amax(dim=-1)
    ok = (face_ok & torch.isfinite(area) & (area > s.min_area_px2) & (span <= s.max_face_px)
          & (hi_x >= lo_x) & (hi_y >= lo_y) & (hi[..., 0] >= 0) & (lo[..., 0] <= width - 1)
          & (hi[..., 1] >= 0) & (lo[..., 1] <= height - 1))
    img, face = ok.nonzero(as_tuple=True)
    x0, y0 = lo_x[img, face].long(), lo_y[img, face].long()
    nw = hi_x[img, face].long() - x0 + 1
    nh = hi_y[img, face].long() - y0 + 1
    counts = nw * nh
    pair_face = torch.repeat_interleave(torch.arange(len(img), device=tri.device), counts)
    start = torch.cumsum(counts, 0) - counts
    k = torch.arange(int(counts.sum()), device=tri.device) - start[pair_face]
    px = x0[pair_face] + k % nw[pair_face]
    py = y0[pair_face] + k // nw[pair_face]
    pixel = img[pair_face] * (height * width) + py * width + px
    return img, face, pair_face, pixel


def _pixel_centres(pixel: Tensor, height: int, width: int, dtype: torch.dtype) -> Tensor:
    """Flat pixel index [P] (image-major) -> centre coordinates [P, 2] (x = column, y = row)."""
    local = pixel % (height * width)
    return torch.stack([local % width, local // width], dim=-1).to(dtype)


def _edges(tri: Tensor, p: Tensor) -> tuple[Tensor, Tensor]:
    """Triangles [P, 3, 2], points [P, 2] -> edge vectors ab [P, 3, 2] and a→p vectors ap [P, 3, 2]."""
    ab = tri.roll(-1, dims=1) - tri
    return ab, p[:, None, :] - tri


def inside_triangle(
    p: Tensor,  # [P, 2]
    tri: Tensor,  # [P, 3, 2] either orientation
) -> Tensor:  # [P] bool
    """Whether each point lies inside (or on) its triangle."""
    ab, ap = _edges(tri, p)
    cross = ab[..., 0] * ap[..., 1] - ab[..., 1] * ap[..., 0]
    return (cross >= 0).all(dim=1) | (cross <= 0).all(dim=1)


def signed_distance(
    p: Tensor,  # [P, 2] query points
    tri: Tensor,  # [P, 3, 2] triangles (either orientation)
) -> Tensor:  # [P] distance to the triangle's boundary, positive inside
    """Signed distance from 2-D points to 2-D triangles."""
    ab, ap = _edges(tri, p)
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)).clamp(0.0, 1.0)
    d = (ap - t[..., None] * ab).square().sum(-1).clamp_min(1e-12).sqrt().amin(dim=1)
    return torch.where(inside_triangle(p, tri), d, -d)


def soft_silhouette_torch(
    pixels: Tensor,  # [N, V, 2]
    valid: Tensor,  # [N, V] bool
    faces: Tensor,  # [F, 3] long
    height: int,
    width: int,
    settings: SoftRasterSettings | None = None,
) -> Tensor:  # [N, H, W] in [0, 1]
    """The plain PyTorch soft rasteriser (test oracle of ``soft_silhouette``; autograd through pairs)."""
    s = settings or SoftRasterSettings()
    _check(pixels, valid, faces)
    N, hw = pixels.shape[0], height * width
    tri = pixels[:, faces]  # [N, F, 3, 2]
    face_ok = valid[:, faces].all(dim=-1)
    with torch.no_grad():
        # pass 1, hard: which pixel centres lie inside any face
        td = tri.detach()
        img, face, pf, pixel = _pairs(td, face_ok, height, width, 0.0, s)
        hit = inside_triangle(_pixel_centres(pixel, height, width, td.dtype), td[img, face][pf])
        covered = torch.zeros(N * hw, dtype=torch.bool, device=pixels.device)
        covered[pixel[hit]] = True
        # pass 2, soft: pairs within reach of a face whose pixel is not covered
        img, face, pf, pixel = _pairs(td, face_ok, height, width, s.reach_px, s)
        keep = ~covered[pixel]
        pf, pixel = pf[keep], pixel[keep]
    sd = signed_distance(_pixel_centres(pixel, height, width, pixels.dtype), tri[img, face][pf])
    nearest = torch.full((N * hw,), NO_FACE, dtype=pixels.dtype, device=pixels.device)
    nearest = nearest.scatter_reduce(0, pixel, sd, reduce="amax", include_self=False)
    return _coverage(nearest, covered, s).reshape(N, height, width)


def _check(pixels: Tensor, valid: Tensor, faces: Tensor) -> None:
    if pixels.ndim != 3 or pixels.shape[-1] != 2 or valid.shape != pixels.shape[:2]:
        raise InvalidInputError(f"pixels must be [N, V, 2] with valid [N, V], got {tuple(pixels.shape)}, "
                                f"{tuple(valid.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InvalidInputError(f"faces must be [F, 3], got {tuple(faces.shape)}")


def _coverage(nearest: Tensor, covered: Tensor, s: SoftRasterSettings) -> Tensor:
    """Signed distance to the nearest face (≤ 0 outside) and the covered flag -> coverage in [0, 1]."""
    soft = torch.sigmoid(nearest / s.sigma_px)
    return torch.where(covered, torch.ones_like(soft), soft)


def soft_silhouette(
    pixels: Tensor,  # [N, V, 2]
    valid: Tensor,  # [N, V] bool
    faces: Tensor,  # [F, 3] long
    height: int,
    width: int,
    settings: SoftRasterSettings | None = None,
) -> Tensor:  # [N, H, W] in [0, 1]
    """Coverage 1 inside the projected mesh, sigmoid(−distance to it / σ) outside (differentiable outside)."""
    s = settings or SoftRasterSettings()
    _check(pixels, valid, faces)
    nearest, covered = _NearestFace.apply(pixels, valid, faces, height, width, s)
    return _coverage(nearest, covered, s).reshape(pixels.shape[0], height, width)


class _NearestFace(torch.autograd.Function):
    """Numba kernels: per pixel, inside-any-face and the signed distance to the nearest face (+ its gradient)."""

    @staticmethod
    def forward(ctx, pixels, valid, faces, height, width, s):
        pix = pixels.detach().double().cpu().numpy()
        fc = np.ascontiguousarray(faces.cpu().numpy(), dtype=np.int64)
        vis = valid.cpu().numpy()
        N, hw = pix.shape[0], height * width
        covered = np.zeros((N, hw), dtype=np.bool_)
        best = np.full((N, hw), NO_FACE, dtype=np.float64)
        best_face = np.full((N, hw), -1, dtype=np.int64)
        best_edge = np.zeros((N, hw), dtype=np.int64)
        best_t = np.zeros((N, hw), dtype=np.float64)
        _raster_forward(pix, fc, vis, height, width, float(s.reach_px), float(s.min_area_px2), float(s.max_face_px),
                        covered, best, best_face, best_edge, best_t)
        ctx.saved = (pix, fc, covered, best_face, best_edge, best_t, width, pixels.dtype, pixels.device)
        nearest = torch.from_numpy(best).to(pixels.dtype).reshape(-1)
        cov = torch.from_numpy(covered).reshape(-1)
        ctx.mark_non_differentiable(cov)
        return nearest.to(pixels.device), cov.to(pixels.device)

    @staticmethod
    def backward(ctx, grad_nearest, _grad_covered):
        pix, fc, covered, best_face, best_edge, best_t, width, dtype, device = ctx.saved
        g = grad_nearest.detach().double().cpu().numpy().reshape(covered.shape)
        out = np.zeros(pix.shape, dtype=np.float64)
        _raster_backward(pix, fc, g, covered, best_face, best_edge, best_t, width, out)
        return torch.from_numpy(out).to(dtype=dtype, device=device), None, None, None, None, None


NO_FACE = -1e4  # "signed distance" of pixels with no face within reach (coverage exactly 0)


@numba.njit(cache=True, nogil=True)
def _face_table(pix, faces, valid, n, min_area, max_span, tri, box):
    """Image n's 2-D triangles -> tri [F, 6] (x0, y0, x1, y1, x2, y2), box [F, 4] (min x, max x, min y,
    max y); returns which faces count: all vertices visible, not degenerate, not huge."""
    F = faces.shape[0]
    usable = np.zeros(F, dtype=np.bool_)
    for f in range(F):
        a0x, a0y = pix[n, faces[f, 0], 0], pix[n, faces[f, 0], 1]
        a1x, a1y = pix[n, faces[f, 1], 0], pix[n, faces[f, 1], 1]
        a2x, a2y = pix[n, faces[f, 2], 0], pix[n, faces[f, 2], 1]
        tri[f, 0], tri[f, 1], tri[f, 2], tri[f, 3], tri[f, 4], tri[f, 5] = a0x, a0y, a1x, a1y, a2x, a2y
        area = 0.5 * abs((a1x - a0x) * (a2y - a0y) - (a1y - a0y) * (a2x - a0x))
        box[f, 0], box[f, 1] = min(a0x, a1x, a2x), max(a0x, a1x, a2x)
        box[f, 2], box[f, 3] = min(a0y, a1y, a2y), max(a0y, a1y, a2y)
        visible = valid[n, faces[f, 0]] and valid[n, faces[f, 1]] and valid[n, faces[f, 2]]
        usable[f] = visible and area > min_area and max(box[f, 1] - box[f, 0], box[f, 3] - box[f, 2]) <= max_span
    return usable  # (area > min_area also rejects NaN)


@numba.njit(cache=True, nogil=True)
def _raster_forward(pix, faces, valid, H, W, reach, min_area, max_span, covered, best, best_face, best_edge, best_t):
    """Per image: pass 1 marks the pixel centres inside any face (covered); pass 2 visits, per face, the
    uncovered pixel centres of its bounding box grown by ``reach`` for the nearest face (see soft_silhouette_torch)."""
    N, F = valid.shape[0], faces.shape[0]
    tri = np.empty((F, 6))
    box = np.empty((F, 4))
    for n in range(N):
        usable = _face_table(pix, faces, valid, n, min_area, max_span, tri, box)
        for f in range(F):  # pass 1: only the face's own bounding box can hold centres inside it
            if not usable[f]:
                continue
            a0x, a0y, a1x, a1y, a2x, a2y = tri[f, 0], tri[f, 1], tri[f, 2], tri[f, 3], tri[f, 4], tri[f, 5]
            x0, x1 = max(int(np.ceil(box[f, 0])), 0), min(int(np.floor(box[f, 1])), W - 1)
            y0, y1 = max(int(np.ceil(box[f, 2])), 0), min(int(np.floor(box[f, 3])), H - 1)
            for y in range(y0, y1 + 1):
                for x in range(x0, x1 + 1):
                    idx = y * W + x
                    if covered[n, idx]:
                        continue
                    c0 = (a1x - a0x) * (y - a0y) - (a1y - a0y) * (x - a0x)  # edge × (centre − its start)
                    c1 = (a2x - a1x) * (y - a1y) - (a2y - a1y) * (x - a1x)
                    c2 = (a0x - a2x) * (y - a2y) - (a0y - a2y) * (x - a2x)
                    if (c0 >= 0 and c1 >= 0 and c2 >= 0) or (c0 <= 0 and c1 <= 0 and c2 <= 0):
                        covered[n, idx] = True
        free = np.zeros((H + 1, W + 1), dtype=np.int32)  # integral image of the uncovered pixels
        for y in range(H):
            for x in range(W):
                free[y + 1, x + 1] = free[y + 1, x] + free[y, x + 1] - free[y, x] + (not covered[n, y * W + x])
        for f in range(F):  # pass 2: every pixel visited is outside every face
            if not usable[f]:
                continue
            x0, x1 = max(int(np.ceil(box[f, 0] - reach)), 0), min(int(np.floor(box[f, 1] + reach)), W - 1)
            y0, y1 = max(int(np.ceil(box[f, 2] - reach)), 0), min(int(np.floor(box[f, 3] + reach)), H - 1)
            if x1 < x0 or y1 < y0 or free[y1 + 1, x1 + 1] - free[y0, x1 + 1] - free[y1 + 1, x0] + free[y0, x0] == 0:
                continue  # off the image, or an interior face: everything within its reach is covered
            xs, ys = (tri[f, 0], tri[f, 2], tri[f, 4]), (tri[f, 1], tri[f, 3], tri[f, 5])
            exs = (xs[1] - xs[0], xs[2] - xs[1], xs[0] - xs[2])  # edge e runs from vertex e to e + 1
            eys = (ys[1] - ys[0], ys[2] - ys[1], ys[0] - ys[2])
            dens = (max(exs[0] * exs[0] + eys[0] * eys[0], 1e-12), max(exs[1] * exs[1] + eys[1] * eys[1], 1e-12),
                    max(exs[2] * exs[2] + eys[2] * eys[2], 1e-12))
            for y in range(y0, y1 + 1):
                for x in range(x0, x1 + 1):
                    idx = y * W + x
                    if covered[n, idx]:
                        continue
                    dmin = 1e30
                    emin = 0
                    tmin = 0.0
                    for e in range(3):
                        ex, ey = exs[e], eys[e]
                        px, py = x - xs[e], y - ys[e]
                        t = min(max((px * ex + py * ey) / dens[e], 0.0), 1.0)
                        dx, dy = px - t * ex, py - t * ey
                        d2 = dx * dx + dy * dy
                        if d2 < dmin:
                            dmin, emin, tmin = d2, e, t
                    sd = -np.sqrt(max(dmin, 1e-24))
                    if sd > best[n, idx]:
                        best[n, idx] = sd
                        best_face[n, idx] = f
                        best_edge[n, idx] = emin
                        best_t[n, idx] = tmin


@numba.njit(cache=True, nogil=True)
def _raster_backward(pix, faces, g, covered, best_face, best_edge, best_t, W, out):
    """d(nearest signed distance)/d(pixels): by the envelope theorem only the closest point c = a + t (b − a) moves."""
    N, HW = g.shape
    for n in range(N):
        for idx in range(HW):
            f = best_face[n, idx]
            if f < 0 or covered[n, idx] or g[n, idx] == 0.0:
                continue
            e, t = best_edge[n, idx], best_t[n, idx]
            va, vb = faces[f, e], faces[f, (e + 1) % 3]
            cx = pix[n, va, 0] + t * (pix[n, vb, 0] - pix[n, va, 0])
            cy = pix[n, va, 1] + t * (pix[n, vb, 1] - pix[n, va, 1])
            dx, dy = (idx % W) - cx, (idx // W) - cy
            dist = np.sqrt(dx * dx + dy * dy)
            if dist < 1e-12:
                continue
            gx, gy = g[n, idx] * dx / dist, g[n, idx] * dy / dist  # ∂(−|p − c|)/∂c = (p − c)/|p − c|
            out[n, va, 0] += (1.0 - t) * gx
            out[n, va, 1] += (1.0 - t) * gy
            out[n, vb, 0] += t * gx
            out[n, vb, 1] += t * gy


def render_silhouettes(
    vertices: Tensor,  # [N, V, 3] world (one mesh per camera) or [V, 3] (the same mesh in every camera)
    faces: Tensor,  # [F, 3]
    cameras: RenderCameras,
    settings: SoftRasterSettings | None = None,
) -> Tensor:  # [N, H, W]
    """Project and soft-rasterise a mesh into N cameras."""
    s = settings or SoftRasterSettings()
    if vertices.ndim == 2:
        vertices = vertices.expand(len(cameras), -1, -1)
    if vertices.ndim != 3 or vertices.shape[0] != len(cameras) or vertices.shape[-1] != 3:
        raise InvalidInputError(f"vertices must be [V, 3] or [N={len(cameras)}, V, 3], got {tuple(vertices.shape)}")
    pix, valid = project_vertices(vertices, cameras, s.near_m)
    return soft_silhouette(pix, valid, faces, cameras.height, cameras.width, s)


def silhouette_loss(
    rendered: Tensor,  # [N, H, W] in [0, 1]
    target: Tensor,  # [N, H, W] in [0, 1]
    weight: Tensor | None = None,  # [N, H, W] pixels that count (e.g. 0 on the headset), default all
) -> Tensor:  # []
    """Mean squared silhouette difference over the counted pixels."""
    diff = (rendered - target).square()
    if weight is None:
        return diff.mean()
    return (diff * weight).sum() / weight.sum().clamp_min(1.0)


def iou(a: np.ndarray | Tensor, b: np.ndarray | Tensor) -> float:
    """Intersection over union of two boolean masks [..., H, W] (1.0 when both are empty)."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
