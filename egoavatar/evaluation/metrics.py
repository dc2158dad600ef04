"""Pose metrics (metres): MPJPE, Procrustes-aligned MPJPE, and the nearest-training-pose distance."""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import Tensor

from egoavatar.errors import InvalidInputError


def _as_points(x: Tensor | np.ndarray, name: str) -> Tensor:
    t = torch.as_tensor(x)
    if t.ndim < 2 or t.shape[-1] != 3:
        raise InvalidInputError(f"{name} must be [..., J, 3], got {tuple(t.shape)}")
    if not t.is_floating_point():
        t = t.double()
    return t


def _like(value: Tensor, ref: Tensor | np.ndarray) -> Tensor | np.ndarray:
    return value.numpy() if isinstance(ref, np.ndarray) else value


def mpjpe(
    pred: Tensor | np.ndarray, gt: Tensor | np.ndarray,  # [..., J, 3], [..., J, 3]
) -> Tensor | np.ndarray:  # [...]
    """Mean per-joint position error (no alignment)."""
    p, g = _as_points(pred, "pred"), _as_points(gt, "gt")
    if p.shape != g.shape:
        raise InvalidInputError(f"pred {tuple(p.shape)} and gt {tuple(g.shape)} differ in shape")
    return _like((p - g).norm(dim=-1).mean(dim=-1), pred)


def _rotation_scale(
    X: Tensor, Y: Tensor,  # [..., J, 3] centred pred, centred gt
) -> tuple[Tensor, Tensor]:  # R [..., 3, 3], s [...]: s·R·x best matches y (Umeyama, no reflections)
    """The rotation and uniform scale of the similarity aligning centred X onto centred Y."""
    H = X.transpose(-1, -2) @ Y  # [..., 3, 3]
    U, sv, Vh = torch.linalg.svd(H)
    V = Vh.transpose(-1, -2)
    d = torch.sign(torch.linalg.det(V @ U.transpose(-1, -2)))
    D = torch.ones_like(sv)
    D[..., 2] = torch.where(d == 0, torch.ones_like(d), d)
    R = (V * D[..., None, :]) @ U.transpose(-1, -2)
    s = (sv * D).sum(dim=-1) / (X * X).sum(dim=(-1, -2)).clamp_min(1e-12)
    return R, s


def procrustes_align(
    pred: Tensor, gt: Tensor,  # [..., J, 3], [..., J, 3]
) -> Tensor:  # [..., J, 3] pred after the best similarity transform (rotation, uniform scale, translation) onto gt
    """Similarity (Umeyama) alignment of pred onto gt, reflections excluded."""
    mu_p, mu_g = pred.mean(dim=-2, keepdim=True), gt.mean(dim=-2, keepdim=True)
    X = pred - mu_p
    R, s = _rotation_scale(X, gt - mu_g)
    return s[..., None, None] * (X @ R.transpose(-1, -2)) + mu_g


def pa_mpjpe(
    pred: Tensor | np.ndarray, gt: Tensor | np.ndarray,  # [..., J, 3], [..., J, 3]
) -> Tensor | np.ndarray:  # [...]
    """MPJPE after aligning pred to gt with rotation, uniform scale and translation (Procrustes)."""
    p, g = _as_points(pred, "pred"), _as_points(gt, "gt")
    if p.shape != g.shape:
        raise InvalidInputError(f"pred {tuple(p.shape)} and gt {tuple(g.shape)} differ in shape")
    err = (procrustes_align(p.double(), g.double()) - g.double()).norm(dim=-1).mean(dim=-1)
    return _like(err.to(p.dtype), pred)


def nearest_pa_mpjpe(
    test_kp: Tensor | np.ndarray, train_kp: Tensor | np.ndarray,  # [T, J, 3], [N, J, 3]
    chunk_pairs: int = 1 << 17,
) -> Tensor | np.ndarray:  # [T] PA-MPJPE of each test pose to its nearest training pose
    """For each test pose, the smallest PA-MPJPE of any training pose aligned onto it (chunked over pairs)."""
    test, train = _as_points(test_kp, "test_kp").double(), _as_points(train_kp, "train_kp").double()
    if test.ndim != 3 or train.ndim != 3 or test.shape[1:] != train.shape[1:]:
        raise InvalidInputError(f"test_kp [T, J, 3] and train_kp [N, J, 3] must agree, got "
                                f"{tuple(test.shape)} and {tuple(train.shape)}")
    if train.shape[0] == 0:
        raise InvalidInputError("train_kp holds no poses")
    Y = test - test.mean(dim=1, keepdim=True)  # [T, J, 3]
    X = train - train.mean(dim=1, keepdim=True)  # [N, J, 3]
    out = torch.empty(test.shape[0], dtype=torch.float64)
    train_chunk = max(1, min(train.shape[0], chunk_pairs))
    test_chunk = max(1, chunk_pairs // train_chunk)
    for t0 in range(0, test.shape[0], test_chunk):
        y = Y[t0:t0 + test_chunk, None]  # [t, 1, J, 3]
        best = torch.full((y.shape[0],), float("inf"), dtype=torch.float64)
        for n0 in range(0, X.shape[0], train_chunk):
            x = X[None, n0:n0 + train_chunk]  # [1, n, J, 3]
            R, s = _rotation_scale(x.expand(y.shape[0], -1, -1, -1), y.expand(-1, x.shape[1], -1, -1))
            err = (s[..., None, None] * (x @ R.transpose(-1, -2)) - y).norm(dim=-1).mean(dim=-1)  # [t, n]
            best = torch.minimum(best, err.min(dim=1).values)
        out[t0:t0 + y.shape[0]] = best
    return _like(out.to(_as_points(test_kp, "test_kp").dtype), test_kp)


def acceleration(kp: np.ndarray) -> np.ndarray:  # [T, J, 3] metres -> [T − 2, J] cm per frame²
    """Per-frame, per-joint acceleration norms (the jitter figure is their mean)."""
    return np.linalg.norm(kp[2:] - 2 * kp[1:-1] + kp[:-2], axis=-1) * 100


def masked_psnr_ssim(pred: np.ndarray, gt: np.ndarray, body: np.ndarray, head: np.ndarray) -> tuple[float, float]:
    """PSNR / SSIM on the body's bounding box (dilated 8 px), head region zeroed in both (paper protocol)."""
    from kornia.metrics import ssim

    ys, xs = np.nonzero(body)
    if len(ys) == 0:
        return float("nan"), float("nan")
    y0, y1 = max(ys.min() - 8, 0), min(ys.max() + 9, body.shape[0])
    x0, x1 = max(xs.min() - 8, 0), min(xs.max() + 9, body.shape[1])
    keep = (~head)[..., None]
    p, g = (pred * keep)[y0:y1, x0:x1], (gt * keep)[y0:y1, x0:x1]
    mse = float(((p - g) ** 2).mean())
    psnr = 10 * np.log10(1.0 / max(mse, 1e-10))
    if min(p.shape[:2]) < 11:
        return psnr, float("nan")
    s = ssim(torch.from_numpy(p).permute(2, 0, 1)[None].float(), torch.from_numpy(g).permute(2, 0, 1)[None].float(), 11)
    return psnr, float(s.mean())


def gradient_sums(
    pred: np.ndarray,  # [H, W, 3] float in [0, 1], the render
    gt: np.ndarray,  # [H, W, 3] float in [0, 1], the ground truth
    region: np.ndarray,  # [H, W] bool, where texture sharpness counts (e.g. the garment)
    erode_px: int = 2,
) -> tuple[float, float]:  # Σ|∇ pred|, Σ|∇ gt| over the eroded region
    """The image-gradient magnitude (Sobel, of the grey image) summed over ``region`` shrunk by ``erode_px``, so
    that the region's own outline (body against background) does not count: the sharpness figure of issue #24 is
    the ratio of the two sums over a set of views (1: as sharp as the ground truth, below 1: blurred)."""
    if pred.shape != gt.shape or pred.shape[:2] != region.shape:
        raise InvalidInputError(f"pred {pred.shape}, gt {gt.shape} and region {region.shape} must match")
    inner = cv2.erode(region.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=erode_px) > 0

    def grad(img: np.ndarray) -> float:
        grey = np.ascontiguousarray(img, dtype=np.float32).mean(-1)
        gx, gy = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
        return float(np.sqrt(gx * gx + gy * gy)[inner].sum())

    return grad(pred), grad(gt)
