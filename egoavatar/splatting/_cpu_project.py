"""numba CPU kernels of the projection stage for renders that need no gradient (inference, evaluation).

The same EWA projection and 3DGS spherical harmonics as ``egoavatar.splatting.projection`` (which autograd
differentiates, and which stays the definition), fused into one pass per Gaussian and camera: torch's
~100 element-wise ops on [C, N] tensors cost almost only their per-op overhead, on one core. Arithmetic is float64 whatever the input dtype. ``tests/test_splatting.py`` holds the
two implementations equal.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from egoavatar.splatting._constants import MAX_EXTEND, SH_C0, SH_C1, SH_C2, SH_C3
from egoavatar.splatting._cpu_kernels import ALPHA_MIN


@njit(cache=True, inline="always")
def _fisheye_dp(x, y, z, k1, k2, k3, k4):
    """-> (u', v', ∂(u', v')/∂(x, y, z) as 6 numbers) of the OpenCV fisheye model in normalised coordinates
    (projection._fisheye_jacobian and cameras.project_fisheye, point by point)."""
    r = math.sqrt(x * x + y * y + 1e-18)
    theta = math.atan2(r, z)
    rho2 = r * r + z * z
    rho = math.sqrt(rho2)
    t2 = theta * theta
    P = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
    dP = k1 + t2 * (2 * k2 + t2 * (3 * k3 + t2 * 4 * k4))
    if theta < 0.3:
        m = -2.0 / 3 + t2 * (2.0 / 15 + t2 * (-4.0 / 315 + t2 * (2.0 / 2835 - t2 * 4.0 / 155925)))
    else:
        m = (math.sin(theta) * math.cos(theta) - theta) / theta**3
    tos = 1.0 + t2 / 6 if theta < 1e-3 else theta / math.sin(theta)
    s = P * tos / rho
    q = (P * m * tos**3 + 2 * dP * (z / rho) * tos**2) / (rho2 * rho)
    dz = -(P + 2 * t2 * dP) / rho2
    scale = theta * P / r
    return x * scale, y * scale, s + q * x * x, q * x * y, dz * x, q * x * y, s + q * y * y, dz * y


@njit(cache=True, parallel=True)
def project_fwd(means, quats, scales, opacities, viewmats, Ks, coeffs, fisheye, width, height, near, far, eps2d,
                means2d, conics, depths, radii):
    """[N, 3], [N, 4], [N, 3], [N], [C, 4, 4], [C, 3, 3], [C, 4], bool, ... -> fills means2d [C, N, 2],
    conics [C, N, 3], depths [C, N], radii [C, N, 2] (int32, 0 = culled)."""
    C, N = viewmats.shape[0], means.shape[0]
    for g in prange(N):
        qw, qx, qy, qz = quats[g, 0], quats[g, 1], quats[g, 2], quats[g, 3]
        qn = max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
        qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
        sx, sy, sz = scales[g, 0], scales[g, 1], scales[g, 2]
        # M = R(q) diag(s), as scalars (an array here would be a heap allocation per Gaussian)
        m00, m01, m02 = (1 - 2 * (qy * qy + qz * qz)) * sx, 2 * (qx * qy - qw * qz) * sy, 2 * (qx * qz + qw * qy) * sz
        m10, m11, m12 = 2 * (qx * qy + qw * qz) * sx, (1 - 2 * (qx * qx + qz * qz)) * sy, 2 * (qy * qz - qw * qx) * sz
        m20, m21, m22 = 2 * (qx * qz - qw * qy) * sx, 2 * (qy * qz + qw * qx) * sy, (1 - 2 * (qx * qx + qy * qy)) * sz
        o = opacities[g]
        extend = min(math.sqrt(2 * math.log(max(o / ALPHA_MIN, 1.0))), MAX_EXTEND)
        for c in range(C):
            V = viewmats[c]
            K = Ks[c]
            px = V[0, 0] * means[g, 0] + V[0, 1] * means[g, 1] + V[0, 2] * means[g, 2] + V[0, 3]
            py = V[1, 0] * means[g, 0] + V[1, 1] * means[g, 1] + V[1, 2] * means[g, 2] + V[1, 3]
            pz = V[2, 0] * means[g, 0] + V[2, 1] * means[g, 1] + V[2, 2] * means[g, 2] + V[2, 3]
            depths[c, g] = pz
            in_range = near <= pz <= far
            if not in_range:  # projected from a harmless point, as the torch path does
                px, py, pz = 0.0, 0.0, 1.0
            if fisheye:
                un, vn, d00, d01, d02, d10, d11, d12 = _fisheye_dp(px, py, pz, coeffs[c, 0], coeffs[c, 1],
                                                                   coeffs[c, 2], coeffs[c, 3])
            else:
                fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
                tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
                un, vn = px / pz, py / pz
                ux = min(max(un, -(cx / fx + 0.3 * tan_x)), (width - cx) / fx + 0.3 * tan_x)
                uy = min(max(vn, -(cy / fy + 0.3 * tan_y)), (height - cy) / fy + 0.3 * tan_y)
                rz = 1.0 / pz
                d00, d01, d02, d10, d11, d12 = rz, 0.0, -ux * rz, 0.0, rz, -uy * rz
            u = K[0, 0] * un + K[0, 1] * vn + K[0, 2]
            v = K[1, 0] * un + K[1, 1] * vn + K[1, 2]
            means2d[c, g, 0], means2d[c, g, 1] = u, v
            # J = K2 dp (2×3)
            j00, j01, j02 = K[0, 0] * d00 + K[0, 1] * d10, K[0, 0] * d01 + K[0, 1] * d11, K[0, 0] * d02 + K[0, 1] * d12
            j10, j11, j12 = K[1, 0] * d00 + K[1, 1] * d10, K[1, 0] * d01 + K[1, 1] * d11, K[1, 0] * d02 + K[1, 1] * d12
            # W = J R_view (2×3), then A = W M: Σ2d = A Aᵀ
            w00 = j00 * V[0, 0] + j01 * V[1, 0] + j02 * V[2, 0]
            w01 = j00 * V[0, 1] + j01 * V[1, 1] + j02 * V[2, 1]
            w02 = j00 * V[0, 2] + j01 * V[1, 2] + j02 * V[2, 2]
            w10 = j10 * V[0, 0] + j11 * V[1, 0] + j12 * V[2, 0]
            w11 = j10 * V[0, 1] + j11 * V[1, 1] + j12 * V[2, 1]
            w12 = j10 * V[0, 2] + j11 * V[1, 2] + j12 * V[2, 2]
            e00, e01, e02 = (w00 * m00 + w01 * m10 + w02 * m20, w00 * m01 + w01 * m11 + w02 * m21,
                             w00 * m02 + w01 * m12 + w02 * m22)
            e10, e11, e12 = (w10 * m00 + w11 * m10 + w12 * m20, w10 * m01 + w11 * m11 + w12 * m21,
                             w10 * m02 + w11 * m12 + w12 * m22)
            a = e00 * e00 + e01 * e01 + e02 * e02
            b = e00 * e10 + e01 * e11 + e02 * e12
            cc = e10 * e10 + e11 * e11 + e12 * e12
            a += eps2d
            cc += eps2d
            det = a * cc - b * b
            ds = det if det > 0 else 1.0
            conics[c, g, 0], conics[c, g, 1], conics[c, g, 2] = cc / ds, -b / ds, a / ds
            rx = math.ceil(extend * math.sqrt(max(a, 0.0)))
            ry = math.ceil(extend * math.sqrt(max(cc, 0.0)))
            ok = (det > 0 and in_range and o >= ALPHA_MIN and rx > 0 and ry > 0 and u + rx > 0 and u - rx < width
                  and v + ry > 0 and v - ry < height and math.isfinite(u) and math.isfinite(v))
            radii[c, g, 0] = rx if ok else 0
            radii[c, g, 1] = ry if ok else 0


@njit(cache=True, parallel=True)
def sh_colors(means, coeffs, centres, degree, out):  # [N, 3], [N, K, 3], [C, 3], int -> out [C, N, 3]
    """clamp_min(SH(dir) + 0.5, 0) with 3DGS's real basis, dir = camera centre -> Gaussian (normalised)."""
    C, N = centres.shape[0], means.shape[0]
    nb = (degree + 1) * (degree + 1)
    for g in prange(N):
        basis = np.empty(nb)
        for c in range(C):
            dx, dy, dz = means[g, 0] - centres[c, 0], means[g, 1] - centres[c, 1], means[g, 2] - centres[c, 2]
            n = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
            x, y, z = dx / n, dy / n, dz / n
            xx, yy, zz = x * x, y * y, z * z
            basis[0] = SH_C0
            if degree >= 1:
                basis[1] = -SH_C1 * y
                basis[2] = SH_C1 * z
                basis[3] = -SH_C1 * x
            if degree >= 2:
                basis[4] = SH_C2[0] * x * y
                basis[5] = SH_C2[1] * y * z
                basis[6] = SH_C2[2] * (2.0 * zz - xx - yy)
                basis[7] = SH_C2[3] * x * z
                basis[8] = SH_C2[4] * (xx - yy)
            if degree >= 3:
                basis[9] = SH_C3[0] * y * (3.0 * xx - yy)
                basis[10] = SH_C3[1] * x * y * z
                basis[11] = SH_C3[2] * y * (4.0 * zz - xx - yy)
                basis[12] = SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy)
                basis[13] = SH_C3[4] * x * (4.0 * zz - xx - yy)
                basis[14] = SH_C3[5] * z * (xx - yy)
                basis[15] = SH_C3[6] * x * (xx - 3.0 * yy)
            for ch in range(3):
                s = 0.0
                for k in range(nb):
                    s += basis[k] * coeffs[g, k, ch]
                out[c, g, ch] = max(s + 0.5, 0.0)
