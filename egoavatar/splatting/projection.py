"""The differentiable projection stage in torch: 3D Gaussians -> 2D means, conics, depths, radii, colours.

Autograd differentiates everything here; only the per-pixel compositing is a custom kernel. A render that
needs no gradient (CPU tensors, grad mode off or no input requiring grad) takes the fused numba kernels of
``_cpu_project`` instead, which compute the same functions (``*_torch`` here remain their definition).
Conventions: quaternions (w, x, y, z), normalised here; ``viewmats`` are row-major world_to_camera
4×4 (OpenCV camera: x right, y down, z forward); pixel (i, j) is sampled at (j + 0.5, i + 0.5) in K's
coordinates, as gsplat does.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from egoavatar.cameras import project_fisheye, project_pinhole
from egoavatar.splatting import _cpu_project
from egoavatar.splatting._constants import MAX_EXTEND, SH_C0, SH_C1, SH_C2, SH_C3
from egoavatar.splatting._cpu_kernels import ALPHA_MIN as ALPHA_THRESHOLD
from egoavatar.splatting.rasterize import _as, _f64, _kernel_threads

GAUSSIAN_WORK = 16  # a Gaussian's projection or colour, in pixels' worth of work (rasterize.PARALLEL_MIN_WORK)


def left_multiply(A: Tensor, X: Tensor) -> Tensor:  # [C, m, k], [C, N, k, n] -> [C, N, m, n]
    """A[c] @ X[c, i] for all i as one GEMM per camera (a batched matmul over N tiny matrices is much slower)."""
    C, N, k, n = X.shape
    return (X.transpose(-1, -2).reshape(C, N * n, k) @ A.transpose(-1, -2)).reshape(C, N, n, A.shape[1]).transpose(-1, -2)


def right_multiply(X: Tensor, A: Tensor) -> Tensor:  # [C, N, m, k], [C, k, n] -> [C, N, m, n]
    """X[c, i] @ A[c] for all i as one GEMM per camera."""
    C, N, m, k = X.shape
    return (X.reshape(C, N * m, k) @ A).reshape(C, N, m, A.shape[2])


def quat_to_rotmat(quats: Tensor) -> Tensor:  # [..., 4] (w, x, y, z) -> [..., 3, 3]
    """Rotation matrices of (not necessarily unit) quaternions (w, x, y, z)."""
    w, x, y, z = torch.nn.functional.normalize(quats, dim=-1).unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, dim=-1).reshape(*quats.shape[:-1], 3, 3)


def covariance_factor(quats: Tensor, scales: Tensor) -> Tensor:  # [N, 4], [N, 3] -> [N, 3, 3]
    """M = R(q) diag(s), so that the 3D covariance is M Mᵀ."""
    return quat_to_rotmat(quats) * scales[..., None, :]


def spherical_harmonics(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:  # [..., 3], [..., K, D] -> [..., D]
    """Evaluate real SH of ``degree`` (0..3) with 3DGS's basis and sign conventions along ``dirs`` (normalised here)."""
    if not 0 <= degree <= 3:
        raise ValueError(f"sh degree must be in 0..3, got {degree}")
    x, y, z = torch.nn.functional.normalize(dirs, dim=-1).unbind(-1)
    basis = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        basis += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        basis += [SH_C2[0] * x * y, SH_C2[1] * y * z, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * x * z,
                  SH_C2[4] * (xx - yy)]
    if degree >= 3:
        basis += [SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * x * y * z, SH_C3[2] * y * (4 * zz - xx - yy),
                  SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy), SH_C3[4] * x * (4 * zz - xx - yy),
                  SH_C3[5] * z * (xx - yy), SH_C3[6] * x * (xx - 3 * yy)]
    b = torch.stack(basis, dim=-1)  # [..., (degree + 1)²]
    return (b[..., None] * coeffs[..., : b.shape[-1], :]).sum(-2)


def _pinhole_jacobian(means_c: Tensor, Ks: Tensor, width: int, height: int) -> Tensor:  # [C, N, 3], [C, 3, 3]
    """∂pixel/∂point [C, N, 2, 3] of the pinhole model, with gsplat's clamp of x/z, y/z to 1.3× the field of view."""
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    x, y, z = means_c.unbind(-1)
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    ux = torch.minimum(torch.maximum(x / z, -(cx / fx + 0.3 * tan_x)), (width - cx) / fx + 0.3 * tan_x)
    uy = torch.minimum(torch.maximum(y / z, -(cy / fy + 0.3 * tan_y)), (height - cy) / fy + 0.3 * tan_y)
    rz = 1.0 / z
    zero = torch.zeros_like(z)
    dp = torch.stack([rz, zero, -ux * rz, zero, rz, -uy * rz], dim=-1).reshape(*z.shape, 2, 3)
    return left_multiply(Ks[:, :2, :2], dp)


def _fisheye_jacobian(means_c: Tensor, Ks: Tensor, coeffs: Tensor) -> Tensor:  # [C, N, 3], [C, 3, 3], [C, 4]
    """∂pixel/∂point [C, N, 2, 3] of the OpenCV fisheye model θd = θ P(θ²), written to stay exact on the optical axis.

    With ρ = |p|, θ = atan2(r, z) and the normalised image point s(r)·(x, y), s = θd/r:
    ∂(s x, s y)/∂(x, y) = s I + q (x, y)(x, y)ᵀ with q = s'(r)/r, and ∂/∂z = -θd'(θ)/ρ² (x, y).
    s and q are rewritten in θ/sin θ and m(θ) = (sin θ cos θ - θ)/θ³ (a series near 0), so no 0/0 occurs.
    """
    x, y, z = means_c.unbind(-1)
    r = torch.sqrt(x * x + y * y + 1e-18)  # the same regularisation as cameras.project_fisheye
    theta = torch.atan2(r, z)
    rho2 = r * r + z * z
    rho = torch.sqrt(rho2)
    k1, k2, k3, k4 = (coeffs[:, i, None] for i in range(4))
    t2 = theta * theta
    P = 1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
    dP = k1 + t2 * (2 * k2 + t2 * (3 * k3 + t2 * 4 * k4))
    small = theta < 0.3
    theta_big = torch.where(small, torch.ones_like(theta), theta)
    m_series = -2.0 / 3 + t2 * (2.0 / 15 + t2 * (-4.0 / 315 + t2 * (2.0 / 2835 - t2 * 4.0 / 155925)))
    m_exact = (torch.sin(theta_big) * torch.cos(theta_big) - theta_big) / theta_big**3
    m = torch.where(small, m_series, m_exact)
    tiny = theta < 1e-3
    theta_ns = torch.where(tiny, torch.ones_like(theta), theta)
    t_over_sin = torch.where(tiny, 1 + t2 / 6, theta_ns / torch.sin(theta_ns))
    cos_t = z / rho
    s = P * t_over_sin / rho
    q = (P * m * t_over_sin**3 + 2 * dP * cos_t * t_over_sin**2) / (rho2 * rho)
    dtheta_d = P + 2 * t2 * dP
    dz = -dtheta_d / rho2
    dp = torch.stack([s + q * x * x, q * x * y, dz * x, q * x * y, s + q * y * y, dz * y], dim=-1)
    return left_multiply(Ks[:, :2, :2], dp.reshape(*z.shape, 2, 3))


def project_points(means_c: Tensor, Ks: Tensor, camera_model: str, coeffs: Tensor | None) -> Tensor:
    """Pixel positions [C, N, 2] of camera-frame points [C, N, 3] (egoavatar.cameras models, one camera at a time)."""
    out = []
    for c in range(means_c.shape[0]):
        if camera_model == "pinhole":
            out.append(project_pinhole(means_c[c], Ks[c]))
        else:
            out.append(project_fisheye(means_c[c], Ks[c], coeffs[c]))
    return torch.stack(out)


def _graph_free(*tensors: Tensor | None) -> bool:
    """Whether no autograd graph is wanted through these CPU tensors (then the numba kernels serve)."""
    ts = [t for t in tensors if t is not None]
    return all(t.device.type == "cpu" for t in ts) and not (
        torch.is_grad_enabled() and any(t.requires_grad for t in ts))


def project_gaussians(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] (w, x, y, z)
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    viewmats: Tensor,  # [C, 4, 4] world_to_camera
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    camera_model: str = "pinhole",  # "pinhole" | "fisheye"
    radial_coeffs: Tensor | None = None,  # [C, 4] OpenCV fisheye k1..k4; None: equidistant
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
) -> dict[str, Tensor]:
    """EWA-project Gaussians into C cameras: means2d [C,N,2], conics [C,N,3], depths [C,N], radii [C,N,2] (int32)."""
    if not _graph_free(means, quats, scales, opacities, viewmats, Ks, radial_coeffs):
        return project_gaussians_torch(means, quats, scales, opacities, viewmats, Ks, width, height, camera_model,
                                       radial_coeffs, near_plane, far_plane, eps2d)
    C, N = viewmats.shape[0], means.shape[0]
    coeffs = np.zeros((C, 4)) if radial_coeffs is None else _f64(radial_coeffs)
    out = {"means2d": np.empty((C, N, 2)), "conics": np.empty((C, N, 3)), "depths": np.empty((C, N)),
           "radii": np.empty((C, N, 2), np.int32)}
    with _kernel_threads(GAUSSIAN_WORK * C * N, chunk=0):
        _cpu_project.project_fwd(_f64(means), _f64(quats), _f64(scales), _f64(opacities), _f64(viewmats), _f64(Ks),
                                 coeffs, camera_model == "fisheye", width, height, near_plane, far_plane, eps2d,
                                 out["means2d"], out["conics"], out["depths"], out["radii"])
    return {k: torch.from_numpy(v) if k == "radii" else _as(v, means.dtype) for k, v in out.items()}


def project_gaussians_torch(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, viewmats: Tensor,
                            Ks: Tensor, width: int, height: int, camera_model: str = "pinhole",
                            radial_coeffs: Tensor | None = None, near_plane: float = 0.01, far_plane: float = 1e10,
                            eps2d: float = 0.3) -> dict[str, Tensor]:
    """``project_gaussians`` in differentiable torch (the definition the numba kernel follows)."""
    R, t = viewmats[:, :3, :3], viewmats[:, :3, 3]
    means_c = means[None] @ R.transpose(1, 2) + t[:, None]  # [C, N, 3]
    depths = means_c[..., 2]
    in_range = (depths >= near_plane) & (depths <= far_plane)
    # culled Gaussians are projected from a harmless point, so that no inf/NaN reaches autograd
    safe = torch.where(in_range[..., None], means_c, means_c.new_tensor([0.0, 0.0, 1.0]))
    if camera_model == "pinhole":
        J = _pinhole_jacobian(safe, Ks, width, height)
    else:
        if radial_coeffs is None:
            radial_coeffs = torch.zeros(Ks.shape[0], 4, dtype=means.dtype, device=means.device)
        J = _fisheye_jacobian(safe, Ks, radial_coeffs)
    means2d = project_points(safe, Ks, camera_model, radial_coeffs)
    A = right_multiply(J, R) @ covariance_factor(quats, scales)[None]  # [C, N, 2, 3]; Σ2d = A Aᵀ
    a = (A[..., 0, :] * A[..., 0, :]).sum(-1) + eps2d
    b = (A[..., 0, :] * A[..., 1, :]).sum(-1)
    c = (A[..., 1, :] * A[..., 1, :]).sum(-1) + eps2d
    det = a * c - b * b
    det_safe = torch.where(det > 0, det, torch.ones_like(det))
    conics = torch.stack([c / det_safe, -b / det_safe, a / det_safe], dim=-1)
    with torch.no_grad():
        o = opacities.detach()[None].expand_as(depths)
        extend = torch.sqrt(2 * torch.log(torch.clamp_min(o / ALPHA_THRESHOLD, 1.0))).clamp_max(MAX_EXTEND)
        radii = torch.stack([torch.ceil(extend * torch.sqrt(a.clamp_min(0))),
                             torch.ceil(extend * torch.sqrt(c.clamp_min(0)))], dim=-1)
        u, v = means2d[..., 0], means2d[..., 1]
        valid = ((det > 0) & in_range & (o >= ALPHA_THRESHOLD)
                 & (radii[..., 0] > 0) & (radii[..., 1] > 0)
                 & (u + radii[..., 0] > 0) & (u - radii[..., 0] < width)
                 & (v + radii[..., 1] > 0) & (v - radii[..., 1] < height)
                 & torch.isfinite(u) & torch.isfinite(v))
        radii = torch.where(valid[..., None], radii, torch.zeros_like(radii)).to(torch.int32)
    return {"means2d": means2d, "conics": conics, "depths": depths, "radii": radii}


def camera_centres(viewmats: Tensor) -> Tensor:  # [C, 4, 4] world_to_camera -> [C, 3]
    """Camera centres in the world, -Rᵀ t."""
    R, t = viewmats[:, :3, :3], viewmats[:, :3, 3]
    return -(R.transpose(1, 2) @ t[..., None])[..., 0]


def view_dependent_colors(means: Tensor, coeffs: Tensor, viewmats: Tensor, degree: int) -> Tensor:
    """Colours [C, N, 3] from SH coefficients [N, K, 3] seen from each camera: clamp_min(SH(dir) + 0.5, 0) as 3DGS."""
    if not _graph_free(means, coeffs, viewmats):
        return view_dependent_colors_torch(means, coeffs, viewmats, degree)
    out = np.empty((viewmats.shape[0], means.shape[0], 3))
    with _kernel_threads(GAUSSIAN_WORK * out.shape[0] * out.shape[1], chunk=0):
        _cpu_project.sh_colors(_f64(means), _f64(coeffs), _f64(camera_centres(viewmats)), degree, out)
    return _as(out, means.dtype)


def view_dependent_colors_torch(means: Tensor, coeffs: Tensor, viewmats: Tensor, degree: int) -> Tensor:
    """``view_dependent_colors`` in differentiable torch."""
    dirs = means[None] - camera_centres(viewmats)[:, None]  # camera centre -> Gaussian
    return torch.clamp_min(spherical_harmonics(degree, dirs, coeffs[None].expand(dirs.shape[0], -1, -1, -1)) + 0.5,
                           0.0)


def num_sh_coeffs(degree: int) -> int:
    """(degree + 1)², the number of SH coefficients per channel."""
    return (degree + 1) ** 2
