"""Public entry point: ``rasterization``, gsplat's calling convention for the subset egoavatar uses.

Pixel convention (gsplat's, not OpenCV's): pixel (i, j) — row i, column j — is evaluated at the continuous
position (j + 0.5, i + 0.5) in K's coordinates. ``egoavatar.cameras`` uses OpenCV's convention, where the
centre of pixel (0, 0) is (0, 0); to render an OpenCV-calibrated camera pixel-exactly, add 0.5 to cx and cy.
Everything else: quaternions (w, x, y, z); ``viewmats`` row-major world_to_camera 4×4 of OpenCV cameras
(x right, y down, z forward); opacities in [0, 1]; SH colours are clamp_min(SH(dir) + 0.5, 0) as in 3DGS.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from egoavatar.errors import InvalidInputError
from egoavatar.splatting.projection import num_sh_coeffs, project_gaussians, view_dependent_colors
from egoavatar.splatting.rasterize import TILE_SIZE, rasterize_to_pixels, tile_grid

CAMERA_MODELS = ("pinhole", "fisheye")
MAX_IMAGE_SIZE = 16384


def rasterization(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] (w, x, y, z), normalised inside
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N] in [0, 1]
    colors: Tensor,  # [N, D] colours, or [N, K, 3] SH coefficients when sh_degree is given
    viewmats: Tensor,  # [C, 4, 4] world_to_camera
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    *,
    sh_degree: int | None = None,
    camera_model: str = "pinhole",  # "pinhole" | "fisheye"
    radial_coeffs: Tensor | None = None,  # [C, 4] OpenCV fisheye k1..k4; None with "fisheye": equidistant
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    backgrounds: Tensor | None = None,  # [C, D]
) -> tuple[Tensor, Tensor, dict[str, Any]]:
    """Render 3D Gaussians into C cameras -> (colors [C, H, W, D], alphas [C, H, W, 1], meta)."""
    _validate(means, quats, scales, opacities, colors, viewmats, Ks, width, height, sh_degree, camera_model,
              radial_coeffs, near_plane, far_plane, eps2d, backgrounds)
    C, N = viewmats.shape[0], means.shape[0]
    proj = project_gaussians(means, quats, scales, opacities, viewmats, Ks, width, height, camera_model,
                             radial_coeffs, near_plane, far_plane, eps2d)
    if sh_degree is None:
        colors_c = colors[None].expand(C, -1, -1)
    else:
        colors_c = view_dependent_colors(means, colors, viewmats, sh_degree)
    opacities_c = opacities[None].expand(C, N)
    out_colors, out_alphas, backend = rasterize_to_pixels(proj["means2d"], proj["conics"], colors_c, opacities_c,
                                                          proj["radii"], proj["depths"], width, height, backgrounds)
    tiles_x, tiles_y = tile_grid(width, height)
    meta = {**proj, "opacities": opacities_c, "colors": colors_c, "width": width, "height": height,
            "tile_size": TILE_SIZE, "tile_width": tiles_x, "tile_height": tiles_y, "n_cameras": C,
            "backend": backend}
    return out_colors, out_alphas, meta


# ----------------------------------------------------------------------------- validation
def _values(t: Tensor) -> np.ndarray:
    """A numpy view (CPU) or copy (other devices) of a tensor's values, for the input checks."""
    return t.detach().cpu().numpy()


def _fail(message: str) -> None:
    raise InvalidInputError(message)


def _tensor(name: str, t: Any, shape: tuple[int | None, ...], like: Tensor | None = None) -> Tensor:
    """Check type, shape (None = any size), float dtype, finiteness and (with ``like``) dtype and device."""
    if not isinstance(t, Tensor):
        _fail(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(shape) or any(s is not None and s != n for s, n in zip(shape, t.shape, strict=True)):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        _fail(f"{name} must have shape {want}, got {list(t.shape)}")
    if t.dtype not in (torch.float32, torch.float64):
        _fail(f"{name} must be float32 or float64, got {t.dtype}")
    if like is not None and t.dtype != like.dtype:
        _fail(f"{name} has dtype {t.dtype} but means has {like.dtype}")
    if like is not None and t.device != like.device:
        _fail(f"{name} is on {t.device} but means is on {like.device}")
    if not _all_finite(t):
        _fail(f"{name} contains NaN or infinite values")
    return t


def _all_finite(t: Tensor) -> bool:
    """torch.isfinite(t).all() — in numpy for CPU tensors: torch wakes its thread pool for a 60k-element
    check, which costs ~0.5 ms a call on a shared 2-core machine against ~10 µs in numpy."""
    if t.device.type == "cpu":
        return bool(np.isfinite(t.detach().numpy()).all())
    return bool(torch.isfinite(t.detach()).all())


def _number(name: str, v: Any, low: float, *, strict: bool) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or v != v or abs(v) == float("inf"):
        _fail(f"{name} must be a finite number, got {v!r}")
    if v < low or (strict and v == low):
        _fail(f"{name} must be {'>' if strict else '>='} {low}, got {v!r}")
    return float(v)


def _validate(means, quats, scales, opacities, colors, viewmats, Ks, width, height, sh_degree, camera_model,
              radial_coeffs, near_plane, far_plane, eps2d, backgrounds) -> None:
    """Raise InvalidInputError for anything ``rasterization`` cannot render; runs before any kernel."""
    _tensor("means", means, (None, 3))
    N = means.shape[0]
    _tensor("quats", quats, (N, 4), means)
    _tensor("scales", scales, (N, 3), means)
    _tensor("opacities", opacities, (N,), means)
    _tensor("viewmats", viewmats, (None, 4, 4), means)
    C = viewmats.shape[0]
    if C == 0:
        _fail("viewmats must hold at least one camera")
    _tensor("Ks", Ks, (C, 3, 3), means)
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int) or not 0 < v <= MAX_IMAGE_SIZE:
            _fail(f"{name} must be an int in 1..{MAX_IMAGE_SIZE}, got {v!r}")
    if camera_model not in CAMERA_MODELS:
        _fail(f"camera_model must be one of {CAMERA_MODELS}, got {camera_model!r}")
    if radial_coeffs is not None:
        if camera_model != "fisheye":
            _fail("radial_coeffs are only used by camera_model='fisheye'")
        _tensor("radial_coeffs", radial_coeffs, (C, 4), means)
    near = _number("near_plane", near_plane, 0.0, strict=True)
    if _number("far_plane", far_plane, 0.0, strict=True) <= near:
        _fail(f"far_plane ({far_plane}) must be greater than near_plane ({near_plane})")
    _number("eps2d", eps2d, 0.0, strict=False)
    if sh_degree is None:
        _tensor("colors", colors, (N, None), means)
        if colors.shape[1] == 0:
            _fail("colors must have at least one channel")
    else:
        if isinstance(sh_degree, bool) or not isinstance(sh_degree, int) or not 0 <= sh_degree <= 3:
            _fail(f"sh_degree must be None or an int in 0..3, got {sh_degree!r}")
        _tensor("colors", colors, (N, None, 3), means)
        if colors.shape[1] < num_sh_coeffs(sh_degree):
            _fail(f"sh_degree {sh_degree} needs {num_sh_coeffs(sh_degree)} SH coefficients, got {colors.shape[1]}")
    if backgrounds is not None:
        _tensor("backgrounds", backgrounds, (C, colors.shape[-1]), means)
    with torch.no_grad():
        q, sc, op = (_values(t) for t in (quats, scales, opacities))
        if N and bool((np.abs(q).sum(-1) == 0).any()):
            _fail("quats contains a zero quaternion")
        if N and bool((sc < 0).any()):
            _fail("scales must be non-negative")
        if N and bool(((op < 0) | (op > 1)).any()):
            _fail("opacities must lie in [0, 1] (apply the sigmoid first)")
        bottom = viewmats.new_tensor([0.0, 0.0, 0.0, 1.0])
        R = viewmats[:, :3, :3]
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        if (viewmats[:, 3] - bottom).abs().max() > 1e-6 or (R @ R.transpose(1, 2) - eye).abs().max() > 1e-3:
            _fail("viewmats must be rigid world_to_camera transforms (orthonormal rotation, last row 0 0 0 1)")
        if bool((Ks[:, 0, 0] <= 0).any()) or bool((Ks[:, 1, 1] <= 0).any()):
            _fail("Ks must have positive focal lengths fx, fy")
        if (Ks[:, 2] - Ks.new_tensor([0.0, 0.0, 1.0])).abs().max() > 1e-6 or bool((Ks[:, 1, 0] != 0).any()):
            _fail("Ks must be upper-triangular intrinsics with last row 0 0 1")
