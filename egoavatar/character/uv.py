"""UV-space rasterisation: which triangle covers each texel, and where (barycentrics)."""

from __future__ import annotations

import numpy as np


def rasterize_uv(
    uv: np.ndarray,  # [F, 3, 2] per-corner UVs in [0, 1]
    resolution: int,
) -> tuple[np.ndarray, np.ndarray]:  # face index [R, R] (-1 = empty), barycentrics [R, R, 3]
    """Texel (row, col) centre is ((col + 0.5) / R, 1 - (row + 0.5) / R) in UV (v up, image rows down)."""
    R = resolution
    face_idx = -np.ones((R, R), dtype=np.int64)
    bary = np.zeros((R, R, 3), dtype=np.float32)
    px = uv[..., 0] * R - 0.5  # column coordinate of each corner
    py = (1.0 - uv[..., 1]) * R - 0.5  # row coordinate
    for f in range(uv.shape[0]):
        x, y = px[f], py[f]
        x0, x1 = max(int(np.ceil(x.min())), 0), min(int(np.floor(x.max())), R - 1)
        y0, y1 = max(int(np.ceil(y.min())), 0), min(int(np.floor(y.max())), R - 1)
        if x1 < x0 or y1 < y0:
            continue
        gx, gy = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
        d = (y[1] - y[2]) * (x[0] - x[2]) + (x[2] - x[1]) * (y[0] - y[2])
        if abs(d) < 1e-12:
            continue
        l0 = ((y[1] - y[2]) * (gx - x[2]) + (x[2] - x[1]) * (gy - y[2])) / d
        l1 = ((y[2] - y[0]) * (gx - x[2]) + (x[0] - x[2]) * (gy - y[2])) / d
        l2 = 1.0 - l0 - l1
        inside = (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9)
        rows, cols = gy[inside], gx[inside]
        face_idx[rows, cols] = f
        bary[rows, cols] = np.stack([l0[inside], l1[inside], l2[inside]], -1)
    return face_idx, bary


def uv_coverage(uv: np.ndarray, resolution: int = 256) -> float:
    """Fraction of texel centres of an R×R grid covered by a triangle."""
    face_idx, _ = rasterize_uv(uv, resolution)
    return float((face_idx >= 0).mean())
