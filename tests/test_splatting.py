"""Splatting renderer: the numba path against the dense oracle, gradients, conventions, validation and PLY files."""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest
import torch

from egoavatar.cameras import project_fisheye, transform
from egoavatar.errors import ArtifactError, InvalidInputError
from egoavatar.splatting import load_ply, rasterization, save_ply
from egoavatar.splatting._reference import rasterization_reference, sh_reference
from egoavatar.splatting.projection import _fisheye_jacobian, spherical_harmonics
from egoavatar.splatting.rasterize import rasterize_to_pixels

KB_COEFFS = (-0.05, 0.01, -0.002, 0.0005)


def make_scene(seed: int, *, N: int = 60, C: int = 1, camera: str = "pinhole", sh_degree: int | None = None,
               background: bool = False, dtype: torch.dtype = torch.float64, width: int = 37, height: int = 29):
    """Random Gaussians 2–4 m in front of C cameras (37×29 px: partial 16-px tiles), some opaque, one on the axis."""
    g = torch.Generator().manual_seed(seed)

    def u(*shape):
        return torch.rand(*shape, generator=g, dtype=dtype)

    theta, phi, rho = 0.6 * u(N), 2 * math.pi * u(N), 2 + 2 * u(N)
    means = torch.stack([rho * theta.sin() * phi.cos(), rho * theta.sin() * phi.sin(), rho * theta.cos()], -1)
    means[0] = torch.tensor([0.0, 0.0, 3.0], dtype=dtype)  # exactly on the optical axis
    quats = torch.randn(N, 4, generator=g, dtype=dtype)
    scales = torch.exp(math.log(0.02) + math.log(10) * u(N, 3))
    opacities = 0.05 + 0.95 * u(N)
    opacities[:5] = 1.0  # exercises the 0.999 clamp
    colors = u(N, 3) if sh_degree is None else 0.3 * torch.randn(N, 16, 3, generator=g, dtype=dtype)
    viewmats = torch.eye(4, dtype=dtype).repeat(C, 1, 1)
    if C > 1:
        a = 0.2
        viewmats[1, :3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]],
                                           dtype=dtype)
        viewmats[1, :3, 3] = torch.tensor([0.3, -0.1, 0.2], dtype=dtype)
    f = 30.0 if camera == "pinhole" else 25.0
    Ks = torch.tensor([[f, 0, width / 2], [0, 1.1 * f, height / 2], [0, 0, 1]], dtype=dtype).repeat(C, 1, 1)
    kwargs = {"camera_model": "pinhole" if camera == "pinhole" else "fisheye", "sh_degree": sh_degree}
    if camera == "fisheye_kb":
        kwargs["radial_coeffs"] = torch.tensor([KB_COEFFS] * C, dtype=dtype)
    if background:
        kwargs["backgrounds"] = u(C, 3)
    return [means, quats, scales, opacities, colors, viewmats, Ks, width, height], kwargs


def render_and_grads(fn, args, kwargs, seed: int = 7):
    """-> (colors, alphas, grads of a random linear loss w.r.t. means, quats, scales, opacities, colors[, bg])."""
    leaves = [a.clone().requires_grad_(True) for a in args[:5]]
    kw = dict(kwargs)
    if kw.get("backgrounds") is not None:
        kw["backgrounds"] = kw["backgrounds"].clone().requires_grad_(True)
    out = fn(*leaves, *args[5:], **kw)
    colors, alphas = out[0], out[1]
    g = torch.Generator().manual_seed(seed)
    wc = torch.randn(colors.shape, generator=g, dtype=colors.dtype)
    wa = torch.randn(alphas.shape, generator=g, dtype=colors.dtype)
    ((colors * wc).sum() + (alphas * wa).sum()).backward()
    grads = [t.grad for t in leaves] + ([kw["backgrounds"].grad] if kw.get("backgrounds") is not None else [])
    return colors.detach(), alphas.detach(), grads


def assert_grads_close(fast, ref, rel: float):
    assert len(fast) == len(ref)
    for name, a, b in zip(("means", "quats", "scales", "opacities", "colors", "backgrounds"), fast, ref, strict=False):
        scale = b.abs().max().item()
        assert scale > 0, f"no gradient reached {name}"
        err = (a - b).abs().max().item()
        assert err <= rel * scale, f"{name}: max error {err:.3g} vs max |grad| {scale:.3g}"


# ----------------------------------------------------------------------------- fast path vs dense oracle
@pytest.mark.parametrize("background", [False, True])
@pytest.mark.parametrize("C", [1, 2])
@pytest.mark.parametrize("sh_degree", [None, 3])
@pytest.mark.parametrize("camera", ["pinhole", "fisheye", "fisheye_kb"])
def test_matches_dense_reference_float64(camera, sh_degree, C, background):
    args, kwargs = make_scene(zlib.crc32(repr((camera, sh_degree, C, background)).encode()) % 1000, C=C, camera=camera,
                              sh_degree=sh_degree, background=background)
    colors, alphas, grads = render_and_grads(lambda *a, **k: rasterization(*a, **k), args, kwargs)
    ref_colors, ref_alphas, ref_grads = render_and_grads(rasterization_reference, args, kwargs)
    assert ref_alphas.max() > 0.5 and ref_alphas.mean() > 0.05  # the scene is not empty
    torch.testing.assert_close(colors, ref_colors, atol=1e-5, rtol=0)
    torch.testing.assert_close(alphas, ref_alphas, atol=1e-5, rtol=0)
    assert_grads_close(grads, ref_grads, rel=1e-4)


@pytest.mark.parametrize("camera", ["pinhole", "fisheye_kb"])
def test_matches_dense_reference_float32(camera):
    args, kwargs = make_scene(3, C=2, camera=camera, sh_degree=3, background=True, dtype=torch.float32)
    colors, alphas, grads = render_and_grads(lambda *a, **k: rasterization(*a, **k), args, kwargs)
    ref_colors, ref_alphas, ref_grads = render_and_grads(rasterization_reference, args, kwargs)
    assert colors.dtype == torch.float32 and grads[0].dtype == torch.float32
    torch.testing.assert_close(colors, ref_colors, atol=1e-5, rtol=0)
    torch.testing.assert_close(alphas, ref_alphas, atol=1e-5, rtol=0)
    assert_grads_close(grads, ref_grads, rel=1e-4)


@pytest.mark.parametrize("sh_degree", [0, 1, 2])
def test_lower_sh_degrees_use_leading_coefficients(sh_degree):
    args, kwargs = make_scene(11, sh_degree=sh_degree, camera="fisheye")
    colors, _, _ = rasterization(*args, **kwargs)
    ref, _ = rasterization_reference(*args, **kwargs)
    torch.testing.assert_close(colors, ref, atol=1e-5, rtol=0)


def test_dense_scene_reaches_early_termination():
    """Many overlapping opaque Gaussians: pixels stop at T <= 1e-4 and still match the oracle."""
    args, kwargs = make_scene(5, N=150, background=True)
    args[2] = args[2] * 3  # larger Gaussians: deep overlap
    args[3] = 0.6 + 0.4 * args[3]
    colors, alphas, grads = render_and_grads(lambda *a, **k: rasterization(*a, **k), args, kwargs)
    ref_colors, ref_alphas, ref_grads = render_and_grads(rasterization_reference, args, kwargs)
    assert (ref_alphas > 0.999).float().mean() > 0.3  # many pixels saturate
    torch.testing.assert_close(colors, ref_colors, atol=1e-5, rtol=0)
    torch.testing.assert_close(alphas, ref_alphas, atol=1e-5, rtol=0)
    assert_grads_close(grads, ref_grads, rel=1e-4)


def test_parallel_and_serial_kernels_agree_bit_for_bit(monkeypatch):
    """Small jobs run on one thread, and every job in a process that keeps the kernels serial (a stage server,
    issue #25); forcing each thread count must give identical images and gradients."""
    from egoavatar.splatting import kernel_parallelism, set_kernel_parallelism
    from egoavatar.splatting import rasterize as R

    args, kwargs = make_scene(21, N=120, C=2, camera="fisheye_kb", sh_degree=3, background=True, width=70,
                              height=45)
    results = {}
    for name, threshold, parallel in (("small", 1 << 62, True), ("parallel", 0, True), ("serial", 0, False)):
        monkeypatch.setattr(R, "PARALLEL_MIN_WORK", threshold)
        set_kernel_parallelism(parallel)
        try:
            assert kernel_parallelism() is parallel
            results[name] = render_and_grads(lambda *a, **k: rasterization(*a, **k), args, kwargs)
        finally:
            set_kernel_parallelism(True)
    for name in ("small", "serial"):
        for a, b in zip(results[name][:2] + tuple(results[name][2]),
                        results["parallel"][:2] + tuple(results["parallel"][2]), strict=True):
            assert torch.equal(a, b)
    ref_colors, _, ref_grads = render_and_grads(rasterization_reference, args, kwargs)
    torch.testing.assert_close(results["parallel"][0], ref_colors, atol=1e-5, rtol=0)
    assert_grads_close(results["parallel"][2], ref_grads, rel=1e-4)


# ----------------------------------------------------------------------------- gradcheck (float64)
@pytest.mark.parametrize("camera", ["pinhole", "fisheye_kb"])
def test_gradcheck_full_pipeline(camera):
    args, kwargs = make_scene(2, N=4, camera=camera, sh_degree=1, background=True, width=12, height=10)
    args[0] = args[0] * torch.tensor([0.3, 0.3, 1.0], dtype=torch.float64)  # keep the 4 Gaussians in the frame
    args[2] = args[2] * 2
    args[3] = args[3].clamp(max=0.95)  # finite differences must stay inside [0, 1]
    bg = kwargs.pop("backgrounds")
    rest = args[5:]

    def fn(means, quats, scales, opacities, colors, backgrounds):
        out = rasterization(means, quats, scales, opacities, colors, *rest, backgrounds=backgrounds, **kwargs)
        return out[0], out[1]

    inputs = [a.clone().requires_grad_(True) for a in args[:5]] + [bg.clone().requires_grad_(True)]
    assert fn(*inputs)[1].max() > 0.3
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradcheck_rasterize_stage():
    """The numba backward against finite differences, on 2D inputs, 2 cameras, generous tile radii."""
    g = torch.Generator().manual_seed(4)
    C, N, W, H = 2, 6, 20, 18
    means2d = torch.rand(C, N, 2, generator=g, dtype=torch.float64) * torch.tensor([W, H], dtype=torch.float64)
    L = torch.rand(C, N, 2, 2, generator=g, dtype=torch.float64) * 2 + torch.eye(2, dtype=torch.float64) * 1.5
    cov = L @ L.transpose(-1, -2)
    inv = torch.linalg.inv(cov)
    conics = torch.stack([inv[..., 0, 0], inv[..., 0, 1], inv[..., 1, 1]], -1)
    colors = torch.rand(C, N, 4, generator=g, dtype=torch.float64)  # 4 channels: not only RGB
    opacities = 0.3 + 0.6 * torch.rand(C, N, generator=g, dtype=torch.float64)
    backgrounds = torch.rand(C, 4, generator=g, dtype=torch.float64)
    radii = torch.full((C, N, 2), 40, dtype=torch.int32)  # every Gaussian in every tile
    depths = torch.rand(C, N, generator=g, dtype=torch.float64)

    def fn(m, c, col, o, bg):
        out = rasterize_to_pixels(m, c, col, o, radii, depths, W, H, bg)
        return out[0], out[1]

    inputs = [t.clone().requires_grad_(True) for t in (means2d, conics, colors, opacities, backgrounds)]
    # fast mode compares random directional derivatives (the full Jacobian would take 3,600 backward passes)
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


# ----------------------------------------------------------------------------- conventions, hand-computed
def _pinhole(f: float, cx: float, cy: float, dtype=torch.float64):
    return torch.tensor([[[f, 0, cx], [0, f, cy], [0, 0, 1]]], dtype=dtype)


def test_single_gaussian_closed_form_and_pixel_centres():
    """An axis-aligned Gaussian on the optical axis: Σ2d = diag((f sx / z)², (f sy / z)²) + 0.3, sampled at +0.5."""
    f, z, sx, sy, o = 100.0, 2.0, 0.1, 0.05, 0.8
    cx, cy = 10.5, 7.5  # the mean lands on the centre of pixel (row 7, column 10)
    one = torch.ones(1, dtype=torch.float64)
    means = torch.tensor([[0.0, 0.0, z]], dtype=torch.float64)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    scales = torch.tensor([[sx, sy, 0.01]], dtype=torch.float64)
    colors, alphas, meta = rasterization(means, quats, scales, o * one, torch.ones(1, 3, dtype=torch.float64),
                                         torch.eye(4, dtype=torch.float64)[None], _pinhole(f, cx, cy), 24, 16)
    jj, ii = torch.meshgrid(torch.arange(24.0, dtype=torch.float64), torch.arange(16.0, dtype=torch.float64),
                            indexing="xy")
    vx, vy = (f * sx / z) ** 2 + 0.3, (f * sy / z) ** 2 + 0.3
    a = o * torch.exp(-0.5 * ((jj + 0.5 - cx) ** 2 / vx + (ii + 0.5 - cy) ** 2 / vy))
    a = torch.where(a >= 1 / 255, a, torch.zeros_like(a))
    torch.testing.assert_close(alphas[0, ..., 0], a, atol=1e-12, rtol=0)
    torch.testing.assert_close(colors[0, ..., 0], a, atol=1e-12, rtol=0)
    assert alphas[0, 7, 10, 0] == pytest.approx(o)
    assert meta["radii"][0, 0].tolist() == [math.ceil(math.sqrt(2 * math.log(255 * o) * v)) for v in (vx, vy)]


def test_clamp_and_early_stop_are_exclusive():
    """Opaque Gaussians stacked on one pixel: alpha is capped at 0.999, and the one taking T to <= 1e-4 is dropped."""
    means = torch.tensor([[0.0, 0.0, 3.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0]], dtype=torch.float64)
    quats = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).repeat(3, 1)
    scales = torch.full((3, 3), 0.05, dtype=torch.float64)
    colors = torch.eye(3, dtype=torch.float64).requires_grad_(True)  # red (z = 3), green (z = 1), blue (z = 2)
    bg = torch.tensor([[0.2, 0.4, 0.6]], dtype=torch.float64)
    out, alpha, _ = rasterization(means, quats, scales, torch.ones(3, dtype=torch.float64), colors,
                                  torch.eye(4, dtype=torch.float64)[None], _pinhole(50.0, 4.5, 3.5), 9, 7,
                                  backgrounds=bg)
    # nearest is green at alpha 0.999; blue would take T from 1e-3 to 1e-6 and is skipped, so is red
    torch.testing.assert_close(out[0, 3, 4], 0.999 * torch.tensor([0.0, 1, 0], dtype=torch.float64) + 0.001 * bg[0])
    assert alpha[0, 3, 4, 0].item() == pytest.approx(0.999)
    out[0, 3, 4].sum().backward()
    assert colors.grad[1].tolist() == pytest.approx([0.999] * 3)
    assert colors.grad[[0, 2]].abs().max() == 0


def test_near_and_far_planes_cull():
    quats = torch.tensor([[1.0, 0, 0, 0]])
    scales = torch.full((1, 3), 0.01)
    K = _pinhole(50.0, 8.0, 8.0, torch.float32)
    view = torch.eye(4)[None]

    def alpha_sum(z, **kw):
        return rasterization(torch.tensor([[0.0, 0.0, z]]), quats, scales * z, torch.ones(1), torch.ones(1, 3), view,
                             K, 16, 16, **kw)[1].sum().item()

    assert alpha_sum(0.5) > 1
    assert alpha_sum(0.005) == 0  # behind the default near plane 0.01
    assert alpha_sum(0.5, near_plane=0.6) == 0
    assert alpha_sum(50.0) > 1 and alpha_sum(50.0, far_plane=10.0) == 0


def test_fisheye_means_agree_with_camera_module():
    args, kwargs = make_scene(8, C=2, camera="fisheye_kb")
    _, _, meta = rasterization(*args, **kwargs)
    means, viewmats, Ks, D = args[0], args[5], args[6], kwargs["radial_coeffs"]
    for c in range(2):
        expected = project_fisheye(transform(viewmats[c], means), Ks[c], D[c])
        torch.testing.assert_close(meta["means2d"][c], expected, atol=1e-9, rtol=0)
    # without coefficients: equidistant, r = f θ
    kwargs.pop("radial_coeffs")
    _, _, meta = rasterization(*args, **kwargs)
    p = transform(viewmats[0], means)
    theta = torch.atan2(p[:, :2].norm(dim=-1), p[:, 2])
    r = ((meta["means2d"][0] - Ks[0, :2, 2]) / Ks[0].diagonal()[:2]).norm(dim=-1)
    torch.testing.assert_close(r, theta, atol=1e-9, rtol=0)


@pytest.mark.parametrize("coeffs", [(0.0, 0.0, 0.0, 0.0), KB_COEFFS])
def test_fisheye_jacobian_matches_autograd_also_on_the_axis(coeffs):
    pts = torch.tensor([[0.0, 0.0, 2.0], [1e-9, -2e-9, 1.0], [1e-5, 0.0, 1.0], [3e-3, 1e-3, 1.5],
                        [0.2, 0.3, 1.2], [0.31, 0.0, 1.0], [0.29, 0.05, 1.0], [1.5, -2.0, 0.6], [3.0, 1.0, 0.4]],
                       dtype=torch.float64)
    K = torch.tensor([[300.0, 0.5, 320.0], [0.0, 310.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    D = torch.tensor(coeffs, dtype=torch.float64)
    expected = torch.func.vmap(torch.func.jacrev(lambda p: project_fisheye(p, K, D)))(pts)
    J = _fisheye_jacobian(pts[None], K[None], D[None])[0]
    torch.testing.assert_close(J, expected, atol=1e-6, rtol=1e-8)
    J32 = _fisheye_jacobian(pts[None].float(), K[None].float(), D[None].float())[0]
    torch.testing.assert_close(J32.double(), expected, atol=1e-3, rtol=1e-5)  # no cancellation near the axis


def test_sh_degree_one_hand_computed():
    """SH(dir) for dir = (1, 2, 2)/3: C0 c0 - C1 y c1 + C1 z c2 - C1 x c3, then clamp_min(· + 0.5, 0)."""
    coeffs = torch.zeros(1, 4, 3, dtype=torch.float64)
    coeffs[0, :, 0] = torch.tensor([1.0, 0.5, -0.25, 2.0])  # -> 0.28209479 - 0.48860251 · 7/6 = -0.28794147
    coeffs[0, 0, 2] = -3.0  # -> -0.8463 + 0.5 < 0: clamped
    raw = spherical_harmonics(1, torch.tensor([[1.0, 2.0, 2.0]], dtype=torch.float64), coeffs)
    assert raw[0].tolist() == pytest.approx([-0.28794147211286176, 0.0, -0.8462843753216345], abs=1e-12)
    # the direction runs from the camera centre (1, 2, 2) to the mean (2, 4, 4)
    view = torch.eye(4, dtype=torch.float64)
    view[:3, 3] = -torch.tensor([1.0, 2.0, 2.0])
    _, _, meta = rasterization(torch.tensor([[2.0, 4.0, 4.0]], dtype=torch.float64),
                               torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64),
                               torch.full((1, 3), 0.1, dtype=torch.float64), torch.ones(1, dtype=torch.float64),
                               coeffs, view[None], _pinhole(10.0, 4.0, 4.0), 8, 8, sh_degree=1)
    assert meta["colors"][0, 0].tolist() == pytest.approx([0.21205852788713824, 0.5, 0.0], abs=1e-12)


def test_sh_basis_matches_monomial_table():
    g = torch.Generator().manual_seed(1)
    dirs = torch.randn(50, 3, generator=g, dtype=torch.float64)
    coeffs = torch.randn(50, 16, 3, generator=g, dtype=torch.float64)
    for degree in range(4):
        torch.testing.assert_close(spherical_harmonics(degree, dirs, coeffs), sh_reference(degree, dirs, coeffs))


def test_means2d_gradient_is_retained_and_backend_reported():
    args, kwargs = make_scene(9)
    means = args[0].clone().requires_grad_(True)
    colors, alphas, meta = rasterization(means, *args[1:], **kwargs)
    meta["means2d"].retain_grad()
    (colors.sum() + alphas.sum()).backward()
    assert meta["backend"] == "cpu"
    assert meta["means2d"].grad.abs().sum() > 0 and means.grad.abs().sum() > 0


def test_empty_scene_renders_background():
    bg = torch.tensor([[0.1, 0.2, 0.3]])
    colors, alphas, _ = rasterization(torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0),
                                      torch.zeros(0, 3), torch.eye(4)[None], _pinhole(10.0, 5, 5, torch.float32),
                                      10, 10, backgrounds=bg)
    assert (colors == bg[0]).all() and (alphas == 0).all()


# ----------------------------------------------------------------------------- validation
def _mutations():
    def set_(i, v):
        return lambda a, k: a.__setitem__(i, v(a))

    def kw(name, v):
        return lambda a, k: k.__setitem__(name, v)

    nan_means = set_(0, lambda a: a[0].clone().index_fill_(0, torch.tensor([3]), float("nan")))
    bad_view = set_(5, lambda a: a[5] * 2)
    bad_K = set_(6, lambda a: -a[6])
    return {
        "means shape": (set_(0, lambda a: a[0][:, :2]), "means must have shape"),
        "means not a tensor": (set_(0, lambda a: a[0].numpy()), "must be a torch.Tensor"),
        "int dtype": (set_(1, lambda a: a[1].long()), "float32 or float64"),
        "mixed dtype": (set_(2, lambda a: a[2].float()), "has dtype"),
        "other device": (set_(1, lambda a: a[1].to("meta")), "is on meta"),
        "nan": (nan_means, "NaN or infinite"),
        "opacity > 1": (set_(3, lambda a: a[3] + 1), "opacities must lie in [0, 1]"),
        "negative scale": (set_(2, lambda a: -a[2]), "non-negative"),
        "zero quaternion": (set_(1, lambda a: a[1] * 0), "zero quaternion"),
        "colors 3d without degree": (set_(4, lambda a: a[4][:, None]), "colors must have shape"),
        "too few SH": (kw("sh_degree", 2), "colors must have shape"),
        "sh degree 4": (lambda a, k: (a.__setitem__(4, torch.zeros(60, 25, 3, dtype=torch.float64)),
                                      k.__setitem__("sh_degree", 4)), "sh_degree must be"),
        "camera model": (kw("camera_model", "orthographic"), "camera_model must be one of"),
        "radial on pinhole": (kw("radial_coeffs", torch.zeros(1, 4, dtype=torch.float64)), "only used by"),
        "width zero": (set_(7, lambda a: 0), "width must be an int"),
        "height float": (set_(8, lambda a: 29.0), "height must be an int"),
        "near plane": (kw("near_plane", 0.0), "near_plane must be > 0"),
        "far before near": (kw("far_plane", 0.001), "must be greater than near_plane"),
        "eps2d": (kw("eps2d", -1.0), "eps2d must be >= 0"),
        "backgrounds": (kw("backgrounds", torch.zeros(2, 3, dtype=torch.float64)), "backgrounds must have shape"),
        "viewmats not rigid": (bad_view, "rigid"),
        "Ks focal": (bad_K, "positive focal"),
    }


@pytest.mark.parametrize("case", list(_mutations()))
def test_invalid_inputs_raise(case):
    mutate, message = _mutations()[case]
    args, kwargs = make_scene(0)
    mutate(args, kwargs)
    with pytest.raises(InvalidInputError, match=message.replace("[", r"\[").replace("]", r"\]")):
        rasterization(*args, **kwargs)


def test_invalid_input_error_is_a_value_error():
    assert issubclass(InvalidInputError, ValueError)


# ----------------------------------------------------------------------------- PLY
STANDARD_PROPERTIES = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
                       + [f"f_rest_{i}" for i in range(45)]
                       + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def test_ply_round_trip_and_layout(tmp_path):
    g = torch.Generator().manual_seed(0)
    N = 50
    means, quats = torch.randn(N, 3, generator=g), torch.randn(N, 4, generator=g)
    scales, opacities = torch.rand(N, 3, generator=g) * 0.05 + 1e-3, torch.rand(N, generator=g) * 0.98 + 0.01
    sh = (100 * torch.arange(3.0)[None, None] + torch.arange(16.0)[None, :, None]).repeat(N, 1, 1)  # 100 ch + k
    path = save_ply(tmp_path / "g.ply", means, quats, scales, opacities, sh)
    raw = path.read_bytes()
    header = raw[: raw.index(b"end_header\n")].decode().splitlines()
    assert header[:3] == ["ply", "format binary_little_endian 1.0", f"element vertex {N}"]
    assert [line.split()[2] for line in header[3:]] == STANDARD_PROPERTIES
    assert all(line.split()[1] == "float" for line in header[3:])
    data = np.frombuffer(raw[raw.index(b"end_header\n") + 11:], dtype="<f4").reshape(N, 62)
    # f_rest is channel-major: R coefficients 1..15, then G, then B; stored activations are logit and log
    assert data[0, 9:24].tolist() == list(range(1, 16)) and data[0, 24:39].tolist() == list(range(101, 116))
    assert data[0, 6:9].tolist() == [0, 100, 200]
    assert data[:, 54] == pytest.approx(torch.logit(opacities).numpy(), abs=1e-5)
    assert data[:, 55:58] == pytest.approx(torch.log(scales).numpy(), abs=1e-6)
    assert data[:, 58:62] == pytest.approx(quats.numpy())
    back = load_ply(path)
    torch.testing.assert_close(back.means, means)
    torch.testing.assert_close(back.quats, quats)
    torch.testing.assert_close(back.scales, scales, rtol=1e-6, atol=0)
    torch.testing.assert_close(back.opacities, opacities, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(back.sh, sh)
    assert back.sh_degree == 3


def test_ply_degree_zero_and_rendering_round_trip(tmp_path):
    args, _ = make_scene(1, dtype=torch.float32)
    sh = torch.rand(60, 1, 3)
    back = load_ply(save_ply(tmp_path / "d0.ply", args[0], args[1], args[2], args[3], sh))
    assert back.sh.shape == (60, 1, 3) and back.sh_degree == 0
    a = rasterization(*args[:4], sh, *args[5:], sh_degree=0)[0]
    b = rasterization(back.means, back.quats, back.scales, back.opacities, back.sh, *args[5:], sh_degree=0)[0]
    torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


def test_ply_rejects_corrupt_files(tmp_path):
    good = save_ply(tmp_path / "g.ply", torch.zeros(3, 3), torch.ones(3, 4), torch.ones(3, 3), torch.ones(3) * 0.5,
                    torch.zeros(3, 1, 3))
    (tmp_path / "trunc.ply").write_bytes(good.read_bytes()[:-10])
    (tmp_path / "ascii.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n")
    (tmp_path / "junk.ply").write_bytes(b"not a ply at all")
    (tmp_path / "nodc.ply").write_text("ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\n"
                                       "end_header\n")
    for name, message in (("trunc", "truncated"), ("ascii", "binary_little_endian only"), ("junk", "not a PLY"),
                          ("nodc", "lacks 3DGS properties")):
        with pytest.raises(ArtifactError, match=message):
            load_ply(tmp_path / f"{name}.ply")
    with pytest.raises(InvalidInputError):
        save_ply(tmp_path / "bad.ply", torch.zeros(3, 3), torch.ones(3, 4), torch.ones(3, 3), torch.ones(3) * 2,
                 torch.zeros(3, 1, 3))


def test_gsplat_backend_wiring(monkeypatch):
    """Without a GPU: the gsplat path gets our projected Gaussians in gsplat 1.5's shapes and dtypes."""
    from egoavatar.splatting import rasterize as R

    calls = {}

    class FakeGsplat:
        @staticmethod
        def isect_tiles(means2d, radii, depths, tile_size, tiles_x, tiles_y, packed=False):
            assert radii.dtype == torch.int32 and radii.shape == means2d.shape and depths.shape == means2d.shape[:2]
            calls["isect"] = (tile_size, tiles_x, tiles_y, packed)
            return None, torch.zeros(0, dtype=torch.int64), torch.zeros(0, dtype=torch.int32)

        @staticmethod
        def isect_offset_encode(isect_ids, n_images, tiles_x, tiles_y):
            return torch.zeros(n_images, tiles_y, tiles_x, dtype=torch.int32)

        @staticmethod
        def rasterize_to_pixels(means2d, conics, colors, opacities, width, height, tile_size, offsets, flatten_ids,
                                backgrounds=None):
            calls["raster"] = (tuple(conics.shape), tuple(colors.shape), tuple(opacities.shape), tuple(offsets.shape))
            C = means2d.shape[0]
            return torch.zeros(C, height, width, colors.shape[-1]), torch.zeros(C, height, width, 1)

    monkeypatch.setattr(R, "gsplat_module", lambda: FakeGsplat)
    monkeypatch.setattr(R, "use_gsplat", lambda t: True)
    args, kwargs = make_scene(0, C=2, sh_degree=3, dtype=torch.float32)
    colors, alphas, meta = rasterization(*args, **kwargs)
    assert meta["backend"] == "gsplat" and colors.shape == (2, 29, 37, 3) and alphas.shape == (2, 29, 37, 1)
    assert calls == {"isect": (16, 3, 2, False), "raster": ((2, 60, 3), (2, 60, 3), (2, 60), (2, 2, 3))}


def test_tile_binning_lists_every_overlap_depth_sorted_ties_by_index():
    from egoavatar.splatting.rasterize import TILE_SIZE, bin_tiles, tile_grid

    rng = np.random.default_rng(3)
    C, N, W, H = 2, 300, 70, 50
    means2d = rng.uniform(-10, 80, (C, N, 2))
    radii = rng.integers(0, 12, (C, N, 2)).astype(np.int32)
    depths = rng.choice([1.0, 2.0, 3.0], (C, N))  # many ties
    offsets, ids = bin_tiles(means2d, radii, depths, W, H)
    tx, ty = tile_grid(W, H)
    for c in range(C):
        for t in range(tx * ty):
            x, y = t % tx, t // tx
            got = ids[offsets[c * tx * ty + t]:offsets[c * tx * ty + t + 1]]
            assert ((got // N) == c).all()
            g = got % N
            want = [k for k in range(N) if radii[c, k].min() > 0
                    and np.floor((means2d[c, k, 0] - radii[c, k, 0]) / TILE_SIZE) <= x
                    < np.ceil((means2d[c, k, 0] + radii[c, k, 0]) / TILE_SIZE)
                    and np.floor((means2d[c, k, 1] - radii[c, k, 1]) / TILE_SIZE) <= y
                    < np.ceil((means2d[c, k, 1] + radii[c, k, 1]) / TILE_SIZE)]
            assert sorted(g.tolist()) == want
            key = [(depths[c, k], k) for k in g]
            assert key == sorted(key)


# ----------------------------------------------------------------------------- graph-free (numba) projection
@pytest.mark.parametrize("camera", ["pinhole", "fisheye", "fisheye_kb"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_graph_free_projection_equals_the_torch_definition(camera, dtype):
    """Renders without a graph take the fused numba projection; it must be the torch projection's function,
    culling included (points behind the camera, beyond the far plane, outside the image)."""
    from egoavatar.splatting.projection import project_gaussians, project_gaussians_torch

    args, kw = make_scene(31, N=300, C=2, camera=camera, dtype=dtype)
    means, quats, scales, opacities, _, viewmats, Ks, W, H = args
    means[:10, 2] = -1.0  # behind both cameras
    means[10:15] *= 40.0  # far outside the image
    means[15, 2] = 0.005  # nearer than the near plane
    call = (means, quats, scales, opacities, viewmats, Ks, W, H, kw["camera_model"], kw.get("radial_coeffs"),
            0.01, 50.0, 0.3)
    with torch.no_grad():
        fast, ref = project_gaussians(*call), project_gaussians_torch(*call)
    assert (ref["radii"][..., 0] == 0).sum() >= 15 and (ref["radii"][..., 0] > 0).sum() >= 100
    tol = 1e-12 if dtype == torch.float64 else 2e-6
    for k in ("means2d", "conics", "depths"):
        assert fast[k].dtype == dtype
        torch.testing.assert_close(fast[k], ref[k], atol=tol, rtol=tol)
    valid = ref["radii"] > 0
    if dtype == torch.float64:
        assert torch.equal(fast["radii"], ref["radii"])
    else:  # float32 rounding may move a ceil() by one pixel, never the culling decision
        assert torch.equal(fast["radii"] > 0, valid) and (fast["radii"] - ref["radii"]).abs().max() <= 1


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_graph_free_sh_colours_equal_the_torch_definition(degree):
    from egoavatar.splatting.projection import view_dependent_colors, view_dependent_colors_torch

    args, _ = make_scene(5, N=200, C=2, sh_degree=3)
    means, coeffs, viewmats = args[0], args[4], args[5]
    with torch.no_grad():
        fast = view_dependent_colors(means, coeffs, viewmats, degree)
    torch.testing.assert_close(fast, view_dependent_colors_torch(means, coeffs, viewmats, degree), atol=1e-13, rtol=0)
    assert fast.std() > 0.01  # view-dependent colours, not a constant


def test_graph_is_kept_when_an_input_requires_grad():
    args, kw = make_scene(2, N=40)
    means = args[0].clone().requires_grad_(True)
    colors, alphas, meta = rasterization(means, *args[1:], **kw)
    assert meta["means2d"].requires_grad and colors.requires_grad
    (colors.sum() + alphas.sum()).backward()
    assert means.grad is not None and means.grad.abs().sum() > 0


def test_radix_argsort_is_numpys_stable_argsort():
    from egoavatar.splatting._cpu_kernels import stable_argsort

    rng = np.random.default_rng(0)
    for x in (rng.normal(size=5000), np.repeat(rng.uniform(1, 3, 50), 40), np.array([2.0]), np.zeros(0),
              np.array([3.0, -1.0, 0.5, -1.0, 1e300, -1e-300, 7.0])):
        np.testing.assert_array_equal(stable_argsort(x), np.argsort(x, kind="stable"))
