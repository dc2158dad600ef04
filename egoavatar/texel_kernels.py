"""numba CPU kernels of the GaussianPredictor's per-frame texel geometry, for inference (no gradients).

The same math as ``gaussian_predictor.texel_geometry`` (the differentiable torch definition training uses, and the
reference ``tests/test_gaussian_predictor.py`` checks these against): area-weighted vertex normals, then per texel
its barycentric position and normal, the tangent frame (first triangle edge made orthogonal to the normal) and that
frame as a unit quaternion (Markley's variant of Shepperd's method, as roma's ``rotmat_to_unitquat``). One pass over
the texels instead of ~40 tensor operations on [N, 3, 3] arrays, most of whose time was per-op overhead."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# the Gaussians' parametrisation, shared with ``gaussian_predictor.assemble`` (its comments say why these values)
SCALE_UNIT = 0.6  # × √(texel area): a texel's scale unit
LOG_SCALE_MIN = (-0.2, -0.2, -3.0)  # tangential, tangential, normal
LOG_SCALE_MAX = 1.5
OPACITY_MIN = 0.7  # opacity = OPACITY_MIN + (1 − OPACITY_MIN)·σ(raw + OPACITY_BIAS)
OPACITY_BIAS = 3.0


@njit(cache=True, nogil=True)
def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """vertices [V, 3] float32, faces [F, 3] int64 -> unit area-weighted vertex normals [V, 3] float32."""
    n = np.zeros_like(vertices)
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        e1x, e1y, e1z = vertices[b, 0] - vertices[a, 0], vertices[b, 1] - vertices[a, 1], vertices[b, 2] - vertices[a, 2]
        e2x, e2y, e2z = vertices[c, 0] - vertices[a, 0], vertices[c, 1] - vertices[a, 1], vertices[c, 2] - vertices[a, 2]
        cx, cy, cz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
        for k in (a, b, c):
            n[k, 0] += cx
            n[k, 1] += cy
            n[k, 2] += cz
    for v in range(n.shape[0]):
        s = max(math.sqrt(n[v, 0] ** 2 + n[v, 1] ** 2 + n[v, 2] ** 2), 1e-12)
        n[v, 0] /= s
        n[v, 1] /= s
        n[v, 2] /= s
    return n


@njit(cache=True, nogil=True)
def texel_frames(vertices: np.ndarray, normals: np.ndarray, corners: np.ndarray, bary: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """vertices, normals [V, 3], corners [N, 3] (each texel's triangle's vertex indices), bary [N, 3] ->
    position [N, 3], unit normal [N, 3], rotation quaternion wxyz [N, 4] (columns tangent, bitangent, normal)."""
    N = corners.shape[0]
    pos = np.empty((N, 3), np.float32)
    nrm = np.empty((N, 3), np.float32)
    quat = np.empty((N, 4), np.float32)
    R = np.empty((3, 3), np.float32)
    x = np.empty(4, np.float32)
    for i in range(N):
        i0, i1, i2 = corners[i, 0], corners[i, 1], corners[i, 2]
        w0, w1, w2 = bary[i, 0], bary[i, 1], bary[i, 2]
        for d in range(3):
            pos[i, d] = w0 * vertices[i0, d] + w1 * vertices[i1, d] + w2 * vertices[i2, d]
            nrm[i, d] = w0 * normals[i0, d] + w1 * normals[i1, d] + w2 * normals[i2, d]
        s = max(math.sqrt(nrm[i, 0] ** 2 + nrm[i, 1] ** 2 + nrm[i, 2] ** 2), 1e-12)
        nx, ny, nz = nrm[i, 0] / s, nrm[i, 1] / s, nrm[i, 2] / s
        nrm[i, 0], nrm[i, 1], nrm[i, 2] = nx, ny, nz
        tx, ty, tz = vertices[i1, 0] - vertices[i0, 0], vertices[i1, 1] - vertices[i0, 1], vertices[i1, 2] - vertices[i0, 2]
        dot = tx * nx + ty * ny + tz * nz
        tx, ty, tz = tx - dot * nx, ty - dot * ny, tz - dot * nz
        s = max(math.sqrt(tx * tx + ty * ty + tz * tz), 1e-12)
        tx, ty, tz = tx / s, ty / s, tz / s
        bx, by, bz = ny * tz - nz * ty, nz * tx - nx * tz, nx * ty - ny * tx
        R[0, 0], R[1, 0], R[2, 0] = tx, ty, tz
        R[0, 1], R[1, 1], R[2, 1] = bx, by, bz
        R[0, 2], R[1, 2], R[2, 2] = nx, ny, nz
        # Markley: of the four candidate vectors 4·q_k·q, normalise the one with the largest 4·q_k² (xyzw order)
        tr = R[0, 0] + R[1, 1] + R[2, 2]
        best, k = 1 + R[0, 0] - R[1, 1] - R[2, 2], 0
        for j, cand in ((1, 1 + R[1, 1] - R[2, 2] - R[0, 0]), (2, 1 + R[2, 2] - R[0, 0] - R[1, 1]), (3, 1 + tr)):
            if cand > best:
                best, k = cand, j
        if k == 0:
            x[0], x[1], x[2], x[3] = best, R[1, 0] + R[0, 1], R[2, 0] + R[0, 2], R[2, 1] - R[1, 2]
        elif k == 1:
            x[0], x[1], x[2], x[3] = R[0, 1] + R[1, 0], best, R[2, 1] + R[1, 2], R[0, 2] - R[2, 0]
        elif k == 2:
            x[0], x[1], x[2], x[3] = R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], best, R[1, 0] - R[0, 1]
        else:
            x[0], x[1], x[2], x[3] = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], best
        s = math.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2 + x[3] ** 2)
        quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3] = x[3] / s, x[0] / s, x[1] / s, x[2] / s
    return pos, nrm, quat


@njit(cache=True, nogil=True)
def gaussians_from_maps(raw: np.ndarray, flat: np.ndarray, base: np.ndarray, pos: np.ndarray, quat: np.ndarray,
                        max_offset_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The UNet's raw maps [59, R·R] at the covered texels ``flat`` [N] -> (means [N, 3], quats wxyz [N, 4],
    scales [N, 3], opacities [N], sh [N, 16, 3]): ``gaussian_predictor.assemble``'s Gaussians, without the
    texture-only case. ``base`` [N] is each texel's scale unit (SCALE_UNIT·√area), pos / quat its surface frame."""
    N = flat.shape[0]
    means = np.empty((N, 3), np.float32)
    quats = np.empty((N, 4), np.float32)
    scales = np.empty((N, 3), np.float32)
    opac = np.empty(N, np.float32)
    sh = np.empty((N, 16, 3), np.float32)
    lo = LOG_SCALE_MIN
    for i in range(N):
        t = flat[i]
        for d in range(3):
            means[i, d] = pos[i, d] + math.tanh(raw[d, t]) * max_offset_m
            scales[i, d] = base[i] * math.exp(min(max(raw[55 + d, t], lo[d]), LOG_SCALE_MAX))
        bw, bx, by, bz = raw[3, t] + 1.0, raw[4, t], raw[5, t], raw[6, t]
        s = max(math.sqrt(bw * bw + bx * bx + by * by + bz * bz), 1e-12)
        bw, bx, by, bz = bw / s, bx / s, by / s, bz / s
        aw, ax, ay, az = quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3]
        quats[i, 0] = aw * bw - ax * bx - ay * by - az * bz
        quats[i, 1] = aw * bx + ax * bw + ay * bz - az * by
        quats[i, 2] = aw * by - ax * bz + ay * bw + az * bx
        quats[i, 3] = aw * bz + ax * by - ay * bx + az * bw
        opac[i] = OPACITY_MIN + (1.0 - OPACITY_MIN) / (1.0 + math.exp(-(raw[58, t] + OPACITY_BIAS)))
        for k in range(16):
            for c in range(3):
                sh[i, k, c] = raw[7 + 3 * k + c, t]
    return means, quats, scales, opac, sh
