"""Dense, obviously-correct PyTorch oracle of egoavatar.splatting.rasterization (the tests' and benchmarks' reference).

Every Gaussian is evaluated at every pixel; no tiles, no bounding radii, no custom gradients. It shares
with the fast path only the camera models of egoavatar.cameras; everything else is written again on purpose:
rotations come from roma (x, y, z, w order), the EWA Jacobian is autograd's derivative of the camera
projection, the 2D inverse is torch.linalg.inv and the SH basis is a table of monomials.
"""

from __future__ import annotations

import roma
import torch
from torch import Tensor

from egoavatar.cameras import project_fisheye, project_pinhole

_SH_C1 = 0.4886025119029199
_SH_C2 = (1.0925484305920792, 0.31539156525252005, 0.5462742152960396)
_SH_C3 = (0.5900435899266435, 2.890611442640554, 0.4570457994644658, 0.3731763325901154, 1.445305721320277)
# real SH basis of 3DGS as sums of c · x^a y^b z^c, in coefficient order 0..15
SH_BASIS = [
    [(0.28209479177387814, (0, 0, 0))],
    [(-_SH_C1, (0, 1, 0))], [(_SH_C1, (0, 0, 1))], [(-_SH_C1, (1, 0, 0))],
    [(_SH_C2[0], (1, 1, 0))], [(-_SH_C2[0], (0, 1, 1))],
    [(2 * _SH_C2[1], (0, 0, 2)), (-_SH_C2[1], (2, 0, 0)), (-_SH_C2[1], (0, 2, 0))],
    [(-_SH_C2[0], (1, 0, 1))], [(_SH_C2[2], (2, 0, 0)), (-_SH_C2[2], (0, 2, 0))],
    [(-3 * _SH_C3[0], (2, 1, 0)), (_SH_C3[0], (0, 3, 0))],
    [(_SH_C3[1], (1, 1, 1))],
    [(-4 * _SH_C3[2], (0, 1, 2)), (_SH_C3[2], (2, 1, 0)), (_SH_C3[2], (0, 3, 0))],
    [(2 * _SH_C3[3], (0, 0, 3)), (-3 * _SH_C3[3], (2, 0, 1)), (-3 * _SH_C3[3], (0, 2, 1))],
    [(-4 * _SH_C3[2], (1, 0, 2)), (_SH_C3[2], (3, 0, 0)), (_SH_C3[2], (1, 2, 0))],
    [(_SH_C3[4], (2, 0, 1)), (-_SH_C3[4], (0, 2, 1))],
    [(-_SH_C3[0], (3, 0, 0)), (3 * _SH_C3[0], (1, 2, 0))],
]


def sh_reference(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:  # [..., 3], [..., K, D] -> [..., D]
    """Σ_k basis_k(dir/|dir|) · coeffs_k over the first (degree + 1)² coefficients."""
    d = dirs / dirs.norm(dim=-1, keepdim=True)
    out = torch.zeros_like(coeffs[..., 0, :])
    for k in range((degree + 1) ** 2):
        b = sum(c * d[..., 0] ** a * d[..., 1] ** e * d[..., 2] ** f for c, (a, e, f) in SH_BASIS[k])
        out = out + b[..., None] * coeffs[..., k, :]
    return out


def _projection_jacobian(fn, pts: Tensor) -> Tensor:  # [N, 3] -> [N, 2, 3], differentiable w.r.t. pts
    return torch.func.vmap(torch.func.jacrev(fn))(pts)


def _project(means_c, K, width, height, camera_model, coeffs):
    """Pixel means [N, 2] and EWA Jacobians [N, 2, 3] of camera-frame points [N, 3]."""
    if camera_model == "pinhole":
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        x, y, z = means_c.unbind(-1)
        # gsplat evaluates the Jacobian at x/z, y/z clamped to 1.3× the field of view
        ux = torch.clamp(x / z, -(cx / fx + 0.15 * width / fx), (width - cx) / fx + 0.15 * width / fx)
        uy = torch.clamp(y / z, -(cy / fy + 0.15 * height / fy), (height - cy) / fy + 0.15 * height / fy)
        J = _projection_jacobian(lambda p: project_pinhole(p, K), torch.stack([ux * z, uy * z, z], -1))
        return project_pinhole(means_c, K), J
    D = coeffs if coeffs is not None else torch.zeros(4, dtype=means_c.dtype)
    return project_fisheye(means_c, K, D), _projection_jacobian(lambda p: project_fisheye(p, K, D), means_c)


def rasterization_reference(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] (w, x, y, z)
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, D] or [N, K, 3]
    viewmats: Tensor,  # [C, 4, 4] world_to_camera
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    sh_degree: int | None = None,
    camera_model: str = "pinhole",
    radial_coeffs: Tensor | None = None,  # [C, 4]
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    backgrounds: Tensor | None = None,  # [C, D]
    rows: tuple[int, int] | None = None,  # render only image rows [r0, r1)
) -> tuple[Tensor, Tensor]:
    """-> colors [C, R, W, D], alphas [C, R, W, 1] (R = rows rendered)."""
    r0, r1 = rows if rows is not None else (0, height)
    q = quats / quats.norm(dim=-1, keepdim=True)
    R = roma.unitquat_to_rotmat(q[:, [1, 2, 3, 0]])
    cov = R @ torch.diag_embed(scales * scales) @ R.transpose(-1, -2)  # [N, 3, 3]
    jj, ii = torch.meshgrid(torch.arange(width, dtype=means.dtype), torch.arange(r0, r1, dtype=means.dtype),
                            indexing="xy")
    pix = torch.stack([jj + 0.5, ii + 0.5], -1).reshape(-1, 2)  # [P, 2] pixel centres (x, y)
    out_c, out_a = [], []
    for c in range(viewmats.shape[0]):
        W_, t = viewmats[c, :3, :3], viewmats[c, :3, 3]
        means_c = means @ W_.T + t
        z = means_c[:, 2]
        valid = (z >= near_plane) & (z <= far_plane)
        safe = torch.where(valid[:, None], means_c, means_c.new_tensor([0.0, 0.0, 1.0]))
        coeffs = radial_coeffs[c] if radial_coeffs is not None else None
        mean2d, J = _project(safe, Ks[c], width, height, camera_model, coeffs)
        cov2d = J @ (W_ @ cov @ W_.T) @ J.transpose(-1, -2) + eps2d * torch.eye(2, dtype=means.dtype)
        valid = valid & (torch.linalg.det(cov2d) > 0)
        conic = torch.linalg.inv(torch.where(valid[:, None, None], cov2d, torch.eye(2, dtype=means.dtype)))
        if sh_degree is None:
            col = colors
        else:
            centre = -W_.T @ t
            col = torch.clamp_min(sh_reference(sh_degree, means - centre, colors) + 0.5, 0.0)
        order = torch.sort(z, stable=True).indices
        d = mean2d[None, order] - pix[:, None]  # [P, N, 2]
        sigma = 0.5 * torch.einsum("pni,nij,pnj->pn", d, conic[order], d)
        alpha = torch.clamp(opacities[order][None] * torch.exp(-sigma), max=0.999)
        keep = (sigma >= 0) & (alpha >= 1.0 / 255.0) & valid[order][None]
        alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
        # a pixel stops before the Gaussian that would take its transmittance to 1e-4 or below
        stop = torch.cumprod(1 - alpha, dim=-1) <= 1e-4
        alpha = torch.where(torch.cumsum(stop.int(), dim=-1) == 0, alpha, torch.zeros_like(alpha))
        T = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha], dim=-1), dim=-1)
        rgb = (alpha * T[:, :-1]) @ col[order]
        if backgrounds is not None:
            rgb = rgb + T[:, -1:] * backgrounds[c]
        out_c.append(rgb.reshape(r1 - r0, width, -1))
        out_a.append((1 - T[:, -1]).reshape(r1 - r0, width, 1))
    return torch.stack(out_c), torch.stack(out_a)
