"""The differentiable rasterisation stage: projected Gaussians -> composited images, CPU (numba) or gsplat (CUDA)."""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from typing import Any

import numba
import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from egoavatar.splatting import _cpu_kernels as K

TILE_SIZE = 16
_CHUNK = 4  # tiles per scheduling chunk of numba's dynamic scheduler
# Below this much work (pixels + 16 per visible Gaussian) the kernels run on one thread: waking numba's pool
# costs more than it saves, and far more when other processes hold the cores.
PARALLEL_MIN_WORK = 1 << 15
_parallel = [True]  # this process's choice (set_kernel_parallelism); numba's own thread count is thread-local


def set_kernel_parallelism(parallel: bool) -> None:
    """Let the splatting kernels use numba's thread pool for large jobs (the default), or keep every kernel on the
    thread that calls it, in every thread of this process. A process that serves pipeline stages does the latter
    (``pipeline.stages.make_stage``): its other stages already fill the cores, and the pool's second thread, waiting
    for a core and then spinning after each kernel, costs more CPU than it saves (docs/BENCHMARKS.md, issue #25)."""
    _parallel[0] = bool(parallel)


def kernel_parallelism() -> bool:
    """Whether the splatting kernels may use numba's thread pool in this process (``set_kernel_parallelism``)."""
    return _parallel[0]


@contextmanager
def _kernel_threads(work: int, chunk: int = _CHUNK) -> Iterator[None]:
    """The kernels' scheduling (``chunk``: numba's chunk size, 0 = static), on one thread for small jobs and in a
    process that keeps them serial (``set_kernel_parallelism``)."""
    old = numba.get_num_threads()
    if work < PARALLEL_MIN_WORK or not _parallel[0]:
        numba.set_num_threads(1)
    try:
        with numba.parallel_chunksize(chunk):
            yield
    finally:
        numba.set_num_threads(old)


@cache
def gsplat_module() -> Any | None:
    """gsplat (>= 1.5) if it is installed, else None."""
    if importlib.util.find_spec("gsplat") is None:
        return None
    try:
        gs = importlib.import_module("gsplat")
        major, minor = (int(v) for v in gs.__version__.split(".")[:2])
    except (ImportError, ValueError, AttributeError, OSError):
        return None
    return gs if (major, minor) >= (1, 5) else None


def tile_grid(width: int, height: int) -> tuple[int, int]:
    """(tiles_x, tiles_y) of an image."""
    return (width + TILE_SIZE - 1) // TILE_SIZE, (height + TILE_SIZE - 1) // TILE_SIZE


def bin_tiles(
    means2d: np.ndarray,  # [C, N, 2] float64
    radii: np.ndarray,  # [C, N, 2] int32, 0 = culled
    depths: np.ndarray,  # [C, N] float64
    width: int,
    height: int,
) -> tuple[np.ndarray, np.ndarray]:
    """-> (offsets [C·tiles + 1], ids [M] = c·N + g): every tile's Gaussians, sorted by depth (ties by index)."""
    tiles_x, tiles_y = tile_grid(width, height)
    rect = K.tile_rects(means2d, radii, TILE_SIZE, tiles_x, tiles_y)
    return K.bin_gaussians(rect, depths, tiles_x, tiles_y)


def _f64(t: Tensor) -> np.ndarray:
    """A contiguous float64 numpy copy (the kernels are compiled for float64 only: one compilation). In numpy:
    torch's conversion wakes its thread pool (~0.1 ms a call on a shared machine against ~20 µs)."""
    return np.array(t.detach().cpu().numpy(), dtype=np.float64, order="C")  # always a copy


def _as(a: np.ndarray, dtype: torch.dtype) -> Tensor:
    """A float64 kernel output as a tensor of ``dtype`` (converted in numpy, see ``_f64``)."""
    return torch.from_numpy(a if dtype == torch.float64 else a.astype(torch.empty(0, dtype=dtype).numpy().dtype))


class _RasterizeCPU(torch.autograd.Function):
    """Forward and backward of the compositing on the CPU; gradients to means2d, conics, colors, opacities, bg."""

    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, backgrounds, radii, depths, width, height):
        C, _, D = colors.shape
        dtype = colors.dtype
        arrays = tuple(_f64(t) for t in (means2d, conics, colors, opacities, backgrounds))
        work = C * height * width + 16 * int((radii[..., 0] > 0).sum())
        tiles_x, _ = tile_grid(width, height)
        out_color = np.empty((C, height, width, D))
        out_alpha = np.empty((C, height, width, 1))
        final_T = np.empty((C, height, width))
        last = np.empty((C, height, width), np.int64)
        with _kernel_threads(work):
            offsets, ids = bin_tiles(arrays[0], radii.contiguous().numpy(), _f64(depths), width, height)
            sup = K.supports(arrays[1], arrays[3])
            K.rasterize_fwd(*arrays, sup, offsets, ids, TILE_SIZE, tiles_x, out_color, out_alpha[..., 0], final_T,
                            last)
        ctx.arrays = (*arrays, sup, offsets, ids, tiles_x, final_T, last)
        ctx.work = work
        ctx.dtype = dtype
        return _as(out_color, dtype), _as(out_alpha, dtype)

    @staticmethod
    @once_differentiable
    def backward(ctx, v_color, v_alpha):
        means2d, conics, colors, opacities, backgrounds, sup, offsets, ids, tiles_x, final_T, last = ctx.arrays
        C, N, D = colors.shape
        v_color, v_alpha = _f64(v_color), _f64(v_alpha[..., 0])  # unused outputs' grads arrive as zeros
        grads = np.zeros((ids.shape[0], 6 + D))
        with _kernel_threads(ctx.work):
            K.rasterize_bwd(means2d, conics, colors, opacities, backgrounds, sup, offsets, ids, TILE_SIZE, tiles_x,
                            final_T, last, v_color, v_alpha, grads)
        total = np.zeros((C * N, 6 + D))
        K.scatter_grads(ids, grads, total)
        g = torch.from_numpy(total).to(ctx.dtype).reshape(C, N, 6 + D)
        v_bg = None
        if ctx.needs_input_grad[4]:
            v_bg = torch.from_numpy((v_color * final_T[..., None]).sum(axis=(1, 2))).to(ctx.dtype)
        return g[..., 0:2], g[..., 2:5], g[..., 6:], g[..., 5], v_bg, None, None, None, None


def _rasterize_gsplat(means2d, conics, colors, opacities, backgrounds, radii, depths, width, height):
    """gsplat's CUDA tile intersection and rasterize_to_pixels on our projected Gaussians."""
    gs = gsplat_module()
    C = means2d.shape[0]
    tiles_x, tiles_y = tile_grid(width, height)
    _, isect_ids, flatten_ids = gs.isect_tiles(means2d.contiguous(), radii.contiguous(), depths.contiguous(),
                                               TILE_SIZE, tiles_x, tiles_y, packed=False)
    isect_offsets = gs.isect_offset_encode(isect_ids, C, tiles_x, tiles_y).reshape(C, tiles_y, tiles_x)
    return gs.rasterize_to_pixels(means2d.contiguous(), conics.contiguous(), colors.contiguous(),
                                  opacities.contiguous(), width, height, TILE_SIZE, isect_offsets, flatten_ids,
                                  backgrounds=backgrounds)


def use_gsplat(t: Tensor) -> bool:
    """Whether the gsplat backend serves tensors like ``t`` (CUDA float32 with gsplat >= 1.5 installed)."""
    return t.is_cuda and t.dtype == torch.float32 and gsplat_module() is not None


def rasterize_to_pixels(
    means2d: Tensor,  # [C, N, 2]
    conics: Tensor,  # [C, N, 3] upper triangle (a, b, c) of Σ2d⁻¹
    colors: Tensor,  # [C, N, D]
    opacities: Tensor,  # [C, N]
    radii: Tensor,  # [C, N, 2] int32, 0 = culled
    depths: Tensor,  # [C, N]
    width: int,
    height: int,
    backgrounds: Tensor | None = None,  # [C, D]
) -> tuple[Tensor, Tensor, str]:
    """Composite projected Gaussians front to back -> (colors [C, H, W, D], alphas [C, H, W, 1], backend name)."""
    if use_gsplat(means2d):
        out_color, out_alpha = _rasterize_gsplat(means2d, conics, colors, opacities, backgrounds, radii, depths,
                                                 width, height)
        return out_color, out_alpha, "gsplat"
    device = means2d.device
    if backgrounds is None:
        backgrounds = torch.zeros(colors.shape[0], colors.shape[2], dtype=colors.dtype, device=device)
    cpu = [t.cpu() for t in (means2d, conics, colors, opacities, backgrounds, radii, depths)]
    out_color, out_alpha = _RasterizeCPU.apply(*cpu, width, height)
    return out_color.to(device), out_alpha.to(device), "cpu"
