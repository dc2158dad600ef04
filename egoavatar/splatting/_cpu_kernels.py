"""numba CPU kernels of the rasterisation stage: tile binning, forward compositing and its backward pass.

Work is split into 16×16 tiles (``prange`` over all tiles of all cameras). Inside a tile the depth-sorted
Gaussians are visited front to back; each one touches only the pixels of its own ellipse
{σ ≤ ln(255·o)} (the only pixels where its alpha can reach 1/255), scan line by scan line. Arithmetic is
float64 whatever the input dtype; the per-pixel test and the alpha are computed by one shared function,
so forward and backward make identical decisions.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

ALPHA_MIN = 1.0 / 255.0  # contributions with a smaller alpha are skipped (gsplat, 3DGS)
ALPHA_MAX = 0.999
T_MIN = 1e-4  # a pixel is done once its transmittance would fall to this (gsplat: next_T <= 1e-4)


@njit(cache=True, inline="always")
def _exp_neg(s):
    """exp(-s), s clamped to [0, 6]: beyond 6 the value times any opacity <= 1 is below 1/255 and unused."""
    return math.exp(-min(max(s, 0.0), 6.0))


@njit(cache=True, inline="always")
def _gauss_eval(mx, my, ca, cb, cc, o, px, py):
    """-> (alpha, G = exp(-σ), dx, dy, passes) of one Gaussian at pixel centre (px, py); d = mean - pixel."""
    dx = mx - px
    dy = my - py
    sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
    G = _exp_neg(sigma)
    alpha = min(ALPHA_MAX, o * G)
    return alpha, G, dx, dy, sigma >= 0.0 and alpha >= ALPHA_MIN


@njit(cache=True, inline="always")
def _support(ca, cb, cc, o):
    """-> (τ, y half-extent, det) of the ellipse σ ≤ τ = ln(255·o), slightly inflated; τ < 0 means no support."""
    det = ca * cc - cb * cb
    if det <= 0.0 or o * 255.0 < 1.0:
        return -1.0, 0.0, det
    tau = math.log(o * 255.0) * (1.0 + 1e-6) + 1e-6
    return tau, math.sqrt(2.0 * tau * ca / det), det


@njit(cache=True, inline="always")
def _row_span(mx, my, inv_ca, cb, det, two_a_tau, i, x0, x1):
    """Columns [j0, j1) of row i whose pixel centres lie inside the (inflated) ellipse, clipped to [x0, x1)."""
    dyp = i + 0.5 - my
    disc = two_a_tau - det * dyp * dyp
    if disc < 0.0:
        return 0, 0
    half = math.sqrt(disc) * inv_ca
    cen = mx - cb * dyp * inv_ca - 0.5
    j0 = max(x0, math.ceil(cen - half))
    j1 = min(x1, math.floor(cen + half) + 1)
    return j0, j1


@njit(cache=True, inline="always")
def _tile_box(tile, per_cam, tiles_x, tile_size, W, H):
    """-> (camera, x0, y0, x1, y1) of a flat tile index: columns [x0, x1), rows [y0, y1)."""
    c = tile // per_cam
    ty = (tile - c * per_cam) // tiles_x
    tx = tile - c * per_cam - ty * tiles_x
    x0, y0 = tx * tile_size, ty * tile_size
    return c, x0, y0, min(x0 + tile_size, W), min(y0 + tile_size, H)


@njit(cache=True, nogil=True)
def supports(conics, opacities):  # [C, N, 3], [C, N] -> [C, N, 3]
    """(τ, y half-extent, det) of every Gaussian's ellipse (``_support``), once per render instead of once per
    tile it touches; forward and backward read the same values. Serial: a few operations per Gaussian, far less
    than entering numba's thread pool costs."""
    C, N = opacities.shape
    out = np.empty((C, N, 3))
    for g in range(N):
        for c in range(C):
            out[c, g, 0], out[c, g, 1], out[c, g, 2] = _support(conics[c, g, 0], conics[c, g, 1], conics[c, g, 2],
                                                                opacities[c, g])
    return out


@njit(cache=True, inline="always")
def _load(means2d, conics, opacities, sup, c, g, y0, y1):
    """-> (mx, my, a, b, c, o, τ, det, rows [i0, i1)) of Gaussian g in camera c, rows clipped to [y0, y1)."""
    mx, my = means2d[c, g, 0], means2d[c, g, 1]
    ca, cb, cc = conics[c, g, 0], conics[c, g, 1], conics[c, g, 2]
    o = opacities[c, g]
    tau, ext_y, det = sup[c, g, 0], sup[c, g, 1], sup[c, g, 2]
    i0 = max(y0, math.ceil(my - ext_y - 0.5))
    i1 = min(y1, math.floor(my + ext_y - 0.5) + 1)
    return mx, my, ca, cb, cc, o, tau, det, i0, i1


@njit(cache=True, nogil=True)
def tile_rects(means2d, radii, tile_size, tiles_x, tiles_y):  # [C, N, 2], [C, N, 2] int32 -> [C, N, 4] int64
    """Tile rectangle [tx0, tx1) × [ty0, ty1) touched by each Gaussian (gsplat's isect_tiles bounds); serial, as
    ``supports``."""
    C, N = radii.shape[0], radii.shape[1]
    rect = np.zeros((C, N, 4), np.int64)
    for g in range(N):
        for c in range(C):
            rx, ry = radii[c, g, 0], radii[c, g, 1]
            if rx <= 0 or ry <= 0:
                continue
            mx, my = means2d[c, g, 0], means2d[c, g, 1]
            rect[c, g, 0] = min(max(math.floor((mx - rx) / tile_size), 0), tiles_x)
            rect[c, g, 1] = min(max(math.ceil((mx + rx) / tile_size), 0), tiles_x)
            rect[c, g, 2] = min(max(math.floor((my - ry) / tile_size), 0), tiles_y)
            rect[c, g, 3] = min(max(math.ceil((my + ry) / tile_size), 0), tiles_y)
    return rect


@njit(cache=True)
def stable_argsort(x):  # [n] float64 -> [n] int64
    """np.argsort(x, kind="stable") for finite floats, as an LSD radix sort on the 64-bit keys (8 bits a pass;
    passes where every key has the same byte are skipped): ~10× numba's mergesort at 20k keys."""
    n = x.shape[0]
    bits = x.view(np.uint64)
    keys = np.empty(n, np.uint64)
    for i in range(n):  # order-preserving map of IEEE doubles to unsigned integers
        b = bits[i]
        keys[i] = ~b if b >> np.uint64(63) else b | (np.uint64(1) << np.uint64(63))
    order = np.arange(n)
    tmp = np.empty(n, np.int64)
    count = np.empty(257, np.int64)
    for shift in range(0, 64, 8):
        sh = np.uint64(shift)
        count[:] = 0
        for i in range(n):
            count[((keys[order[i]] >> sh) & np.uint64(255)) + 1] += 1
        if count.max() == n:
            continue
        for d in range(256):
            count[d + 1] += count[d]
        for i in range(n):
            d = (keys[order[i]] >> sh) & np.uint64(255)
            tmp[count[d]] = order[i]
            count[d] += 1
        order, tmp = tmp, order
    return order


@njit(cache=True)
def bin_gaussians(rect, depths, tiles_x, tiles_y):  # [C, N, 4], [C, N] -> offsets [C*T + 1], ids [M]
    """Per-tile lists of Gaussians (ids c·N + g), each sorted by depth, ties by index: one stable depth sort
    per camera, then every tile is filled in that order (no per-tile sorts)."""
    C, N = rect.shape[0], rect.shape[1]
    n_tiles = tiles_x * tiles_y
    offsets = np.zeros(C * n_tiles + 1, np.int64)
    for c in range(C):
        for g in range(N):
            for ty in range(rect[c, g, 2], rect[c, g, 3]):
                for tx in range(rect[c, g, 0], rect[c, g, 1]):
                    offsets[c * n_tiles + ty * tiles_x + tx + 1] += 1
    for t in range(C * n_tiles):
        offsets[t + 1] += offsets[t]
    fill = offsets[:-1].copy()
    ids = np.empty(offsets[-1], np.int64)
    for c in range(C):
        visible = np.nonzero((rect[c, :, 1] > rect[c, :, 0]) & (rect[c, :, 3] > rect[c, :, 2]))[0]
        order = visible[stable_argsort(depths[c][visible])]
        for k in range(order.shape[0]):
            g = order[k]
            for ty in range(rect[c, g, 2], rect[c, g, 3]):
                for tx in range(rect[c, g, 0], rect[c, g, 1]):
                    t = c * n_tiles + ty * tiles_x + tx
                    ids[fill[t]] = c * N + g
                    fill[t] += 1
    return offsets, ids


@njit(cache=True, parallel=True)
def rasterize_fwd(means2d, conics, colors, opacities, backgrounds, sup, offsets, ids, tile_size, tiles_x,
                  out_color, out_alpha, out_T, out_last):
    """Front-to-back alpha compositing per pixel; writes colour, alpha, final transmittance and last contributor."""
    C, H, W, D = out_color.shape
    N = means2d.shape[1]
    n_tiles = offsets.shape[0] - 1
    per_cam = n_tiles // C
    for tile in prange(n_tiles):
        c, x0, y0, x1, y1 = _tile_box(tile, per_cam, tiles_x, tile_size, W, H)
        tw = x1 - x0
        npix = tw * (y1 - y0)
        T = np.ones(npix)
        acc = np.zeros((npix, D))
        last = np.full(npix, -1, np.int64)
        done = np.zeros(npix, np.bool_)
        col = np.empty(D)  # this Gaussian's colour, loaded once (not per pixel)
        n_done = 0
        for k in range(offsets[tile], offsets[tile + 1]):
            if n_done == npix:
                break
            g = ids[k] - c * N
            mx, my, ca, cb, cc, o, tau, det, i0, i1 = _load(means2d, conics, opacities, sup, c, g, y0, y1)
            if tau < 0.0:
                continue
            for ch in range(D):
                col[ch] = colors[c, g, ch]
            inv_ca, two_a_tau = 1.0 / ca, 2.0 * ca * tau
            for i in range(i0, i1):
                j0, j1 = _row_span(mx, my, inv_ca, cb, det, two_a_tau, i, x0, x1)
                row = (i - y0) * tw - x0
                for j in range(j0, j1):
                    p = row + j
                    if done[p]:
                        continue
                    alpha, _, _, _, ok = _gauss_eval(mx, my, ca, cb, cc, o, j + 0.5, i + 0.5)
                    if not ok:
                        continue
                    Tp = T[p]
                    next_T = Tp * (1.0 - alpha)
                    if next_T <= T_MIN:
                        done[p] = True
                        n_done += 1
                        continue
                    w = alpha * Tp
                    if D == 3:  # the common case, unrolled
                        acc[p, 0] += w * col[0]
                        acc[p, 1] += w * col[1]
                        acc[p, 2] += w * col[2]
                    else:
                        for ch in range(D):
                            acc[p, ch] += w * col[ch]
                    T[p] = next_T
                    last[p] = k
        for i in range(y0, y1):
            for j in range(x0, x1):
                p = (i - y0) * tw + (j - x0)
                for ch in range(D):
                    out_color[c, i, j, ch] = acc[p, ch] + T[p] * backgrounds[c, ch]
                out_alpha[c, i, j] = 1.0 - T[p]
                out_T[c, i, j] = T[p]
                out_last[c, i, j] = last[p]


@njit(cache=True, parallel=True)
def rasterize_bwd(means2d, conics, colors, opacities, backgrounds, sup, offsets, ids, tile_size, tiles_x,
                  final_T, last_ids, v_color, v_alpha, grads):
    """Back-to-front pass: per (tile, Gaussian) gradients in ``grads`` [M, 6 + D] = (mean2d 2, conic 3, opacity, colour D)."""
    C, H, W, D = v_color.shape
    N = means2d.shape[1]
    n_tiles = offsets.shape[0] - 1
    per_cam = n_tiles // C
    for tile in prange(n_tiles):
        start, end = offsets[tile], offsets[tile + 1]
        if start == end:
            continue
        c, x0, y0, x1, y1 = _tile_box(tile, per_cam, tiles_x, tile_size, W, H)
        tw = x1 - x0
        npix = tw * (y1 - y0)
        T = np.empty(npix)
        S = np.zeros((npix, D))  # colour composited behind the current Gaussian
        vC = np.empty((npix, D))
        bg_term = np.empty(npix)  # T_final (∂L/∂alpha - ∂L/∂C · background)
        last = np.empty(npix, np.int64)
        k_max = start - 1
        for i in range(y0, y1):
            for j in range(x0, x1):
                p = (i - y0) * tw + (j - x0)
                T[p] = final_T[c, i, j]
                last[p] = last_ids[c, i, j]
                k_max = max(k_max, last[p])
                vb = 0.0
                for ch in range(D):
                    vC[p, ch] = v_color[c, i, j, ch]
                    vb += vC[p, ch] * backgrounds[c, ch]
                bg_term[p] = T[p] * (v_alpha[c, i, j] - vb)
        gcol = np.zeros(D)
        for k in range(k_max, start - 1, -1):
            g = ids[k] - c * N
            mx, my, ca, cb, cc, o, tau, det, i0, i1 = _load(means2d, conics, opacities, sup, c, g, y0, y1)
            if tau < 0.0:
                continue
            gmx = gmy = ga = gb = gc = go = 0.0
            gcol[:] = 0.0
            inv_ca, two_a_tau = 1.0 / ca, 2.0 * ca * tau
            for i in range(i0, i1):
                j0, j1 = _row_span(mx, my, inv_ca, cb, det, two_a_tau, i, x0, x1)
                for j in range(j0, j1):
                    p = (i - y0) * tw + (j - x0)
                    if k > last[p]:
                        continue
                    alpha, G, dx, dy, ok = _gauss_eval(mx, my, ca, cb, cc, o, j + 0.5, i + 0.5)
                    if not ok:
                        continue
                    ra = 1.0 / (1.0 - alpha)
                    Tb = T[p] * ra  # transmittance in front of this Gaussian
                    w = alpha * Tb
                    va = bg_term[p] * ra
                    for ch in range(D):
                        col = colors[c, g, ch]
                        gcol[ch] += w * vC[p, ch]
                        va += vC[p, ch] * (col * Tb - S[p, ch] * ra)
                        S[p, ch] += col * w
                    T[p] = Tb
                    if o * G <= ALPHA_MAX:
                        go += G * va
                        vs = -o * G * va
                        ga += 0.5 * dx * dx * vs
                        gb += dx * dy * vs
                        gc += 0.5 * dy * dy * vs
                        gmx += (ca * dx + cb * dy) * vs
                        gmy += (cb * dx + cc * dy) * vs
            grads[k, 0] = gmx
            grads[k, 1] = gmy
            grads[k, 2] = ga
            grads[k, 3] = gb
            grads[k, 4] = gc
            grads[k, 5] = go
            for ch in range(D):
                grads[k, 6 + ch] = gcol[ch]


@njit(cache=True)
def scatter_grads(ids, grads, out):  # [M], [M, F], [C*N, F]
    """Sum the per-(tile, Gaussian) gradients into per-Gaussian ones."""
    for k in range(ids.shape[0]):
        for f in range(grads.shape[1]):
            out[ids[k], f] += grads[k, f]
