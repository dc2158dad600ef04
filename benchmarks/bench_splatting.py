"""Speed of the splatting renderer on body-like scenes (CPU), fast path and dense reference; prints JSON.

Run: .venv/bin/python benchmarks/bench_splatting.py [--dense-pixels N] [--scenes a,b] [--repeat R]
Scenes: Gaussians on the surface of an ellipsoid with semi-axes 0.3 × 0.9 × 0.2 m (a 1.8 m tall body), flat
along the surface (tangent scales 5–10 mm, normal 1–2 mm), opacities 0.5–1, seen from 2.5 m by a pinhole or
an OpenCV-fisheye camera whose focal length frames the body (~90 % of the image height). numba compiles
during the warm-up, which is not timed. The dense reference is timed on bands of rows covering at most
``--dense-pixels`` pixels (spread over the image, the body included) and scaled to the full image: its cost
is the same at every pixel. ``*_cpu_ms`` is the CPU time of all threads, a figure that other load on the
machine inflates far less than wall time. Set OMP_WAIT_POLICY=PASSIVE when the machine is shared.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time

import numba
import numpy as np
import torch

from egoavatar.cameras import look_at
from egoavatar.splatting import rasterization
from egoavatar.splatting._reference import rasterization_reference

SEMI_AXES = (0.3, 0.9, 0.2)
SCENES = {  # name: (Gaussians, image side, camera model, SH degree)
    "pinhole_20k_256": (20_000, 256, "pinhole", None),
    "fisheye_20k_256": (20_000, 256, "fisheye", None),
    "pinhole_100k_512": (100_000, 512, "pinhole", None),
    "fisheye_100k_512": (100_000, 512, "fisheye", None),
    "pinhole_100k_512_sh3": (100_000, 512, "pinhole", 3),
}
FISHEYE_D = (-0.013, -0.004, 0.002, -0.0005)  # k1..k4 of a typical wide lens


def body_scene(n: int, seed: int = 0, sh_degree: int | None = None) -> dict[str, torch.Tensor]:
    """Gaussians spread uniformly (by area) over the ellipsoid, aligned with its surface."""
    rng = np.random.default_rng(seed)
    a = np.array(SEMI_AXES)
    pts = np.empty((0, 3))
    while len(pts) < n:  # rejection sampling of the area element of the sphere -> ellipsoid map
        u = rng.normal(size=(2 * n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        stretch = np.linalg.norm(u / a * a.prod(), axis=1)
        pts = np.concatenate([pts, u[rng.random(2 * n) < stretch / stretch.max()]])
    u = pts[:n]
    means = u * a
    normal = u / a
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    # rotation taking +z to the normal, random spin about it
    tangent = np.cross(normal, rng.normal(size=(n, 3)))
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    R = np.stack([tangent, np.cross(normal, tangent), normal], axis=2)  # columns: local axes in world
    quats = _rotmat_to_quat(R)
    scales = np.concatenate([rng.uniform(0.005, 0.010, (n, 2)), rng.uniform(0.001, 0.002, (n, 1))], axis=1)
    opacities = rng.uniform(0.5, 1.0, n)
    if sh_degree is None:
        colors = rng.uniform(0.0, 1.0, (n, 3))
    else:
        colors = rng.normal(0.0, 0.2, (n, (sh_degree + 1) ** 2, 3))
        colors[:, 0] = rng.uniform(-1.0, 1.0, (n, 3))
    out = {"means": means, "quats": quats, "scales": scales, "opacities": opacities, "colors": colors}
    return {k: torch.as_tensor(v, dtype=torch.float32) for k, v in out.items()}


def _rotmat_to_quat(R: np.ndarray) -> np.ndarray:  # [N, 3, 3] -> [N, 4] (w, x, y, z)
    w = np.sqrt(np.maximum(0.0, 1.0 + R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2])) / 2
    x = np.copysign(np.sqrt(np.maximum(0.0, 1.0 + R[:, 0, 0] - R[:, 1, 1] - R[:, 2, 2])) / 2, R[:, 2, 1] - R[:, 1, 2])
    y = np.copysign(np.sqrt(np.maximum(0.0, 1.0 - R[:, 0, 0] + R[:, 1, 1] - R[:, 2, 2])) / 2, R[:, 0, 2] - R[:, 2, 0])
    z = np.copysign(np.sqrt(np.maximum(0.0, 1.0 - R[:, 0, 0] - R[:, 1, 1] + R[:, 2, 2])) / 2, R[:, 1, 0] - R[:, 0, 1])
    return np.stack([w, x, y, z], axis=1)


def camera(side: int, model: str) -> dict:
    """A camera 2.5 m in front of the body, framing its 1.8 m height in ~90 % of the image."""
    half = math.atan(SEMI_AXES[1] / 2.5)
    f = 0.45 * side / (half if model == "fisheye" else math.tan(half))
    K = torch.tensor([[f, 0, side / 2], [0, f, side / 2], [0, 0, 1]], dtype=torch.float32)[None]
    viewmat = torch.as_tensor(look_at(np.array([0.0, 0.0, -2.5]), np.zeros(3)), dtype=torch.float32)[None]
    kw = {"camera_model": model}
    if model == "fisheye":
        kw["radial_coeffs"] = torch.tensor([FISHEYE_D], dtype=torch.float32)
    return {"viewmats": viewmat, "Ks": K, "width": side, "height": side, **kw}


def timed(fn, repeat: int, clock=time.perf_counter) -> float:
    """Median time of ``fn`` in ms: wall (perf_counter) or CPU of all threads (process_time)."""
    times = []
    for _ in range(repeat):
        t = clock()
        fn()
        times.append(clock() - t)
    return 1e3 * statistics.median(times)


def bench_fast(scene: dict, cam: dict, sh_degree: int | None, repeat: int) -> dict:
    args = dict(scene, **cam, sh_degree=sh_degree)
    params = {k: v.clone().requires_grad_(True) for k, v in scene.items()}

    def fwd_nograd():
        with torch.no_grad():
            return rasterization(**args)

    state = {}

    def fwd_grad():
        state["out"] = rasterization(**dict(args, **params))

    def bwd():
        colors, alphas, _ = state["out"]
        (colors.sum() + alphas.sum()).backward()

    for _ in range(3):  # warm-up: numba compilation and caches
        fwd_nograd()
        fwd_grad()
        bwd()
    t_fwd = timed(fwd_nograd, repeat)
    cpu_fwd = timed(fwd_nograd, repeat, time.process_time)
    t_fwd_grad, t_bwd, cpu_bwd = [], [], []
    for _ in range(repeat):
        t_fwd_grad.append(timed(fwd_grad, 1))
        t_bwd.append(timed(bwd, 1))
        fwd_grad()
        cpu_bwd.append(timed(bwd, 1, time.process_time))
    _, alphas, meta = fwd_nograd()
    return {"forward_ms": round(t_fwd, 2), "forward_with_graph_ms": round(statistics.median(t_fwd_grad), 2),
            "backward_ms": round(statistics.median(t_bwd), 2),
            "backward_over_forward": round(statistics.median(t_bwd) / statistics.median(t_fwd_grad), 2),
            "forward_cpu_ms": round(cpu_fwd, 2), "backward_cpu_ms": round(statistics.median(cpu_bwd), 2),
            "coverage": round(float((alphas > 0.5).float().mean()), 3),
            "visible_gaussians": int((meta["radii"][..., 0] > 0).sum())}


def bench_dense(scene: dict, cam: dict, sh_degree: int | None, max_pixels: int) -> dict:
    """Time the dense reference on bands of rows, scaled to the full image."""
    side, N = cam["height"], scene["means"].shape[0]
    band = max(1, int(1e7 // (N * side)))  # rows per call: ~1e7 Gaussian-pixel pairs
    n_bands = max(1, min(side // band, max_pixels // (band * side)))
    starts = np.linspace(0, side - band, n_bands).astype(int)
    args = dict(scene, **cam, sh_degree=sh_degree)
    params = {k: v.clone().requires_grad_(True) for k, v in scene.items()}
    t_fwd = t_bwd = 0.0
    for r0 in starts:
        rows = (int(r0), int(r0) + band)
        t = time.perf_counter()
        with torch.no_grad():
            rasterization_reference(**args, rows=rows)
        t_fwd += time.perf_counter() - t
        t = time.perf_counter()
        colors, alphas = rasterization_reference(**dict(args, **params), rows=rows)
        (colors.sum() + alphas.sum()).backward()
        t_bwd += time.perf_counter() - t
    scale = side / (band * len(starts))
    return {"dense_forward_ms": round(1e3 * t_fwd * scale, 1), "dense_forward_backward_ms": round(1e3 * t_bwd * scale, 1),
            "dense_rows_measured": int(band * len(starts)), "dense_extrapolated": bool(scale > 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", default=",".join(SCENES))
    p.add_argument("--repeat", type=int, default=15)
    p.add_argument("--dense-pixels", type=int, default=8192, help="0 skips the dense reference")
    ns = p.parse_args()
    torch.manual_seed(0)
    rows = {}
    for name in ns.scenes.split(","):
        n, side, model, sh = SCENES[name]
        scene, cam = body_scene(n, sh_degree=sh), camera(side, model)
        row = {"gaussians": n, "image": f"{side}x{side}", "camera_model": model, "sh_degree": sh}
        row.update(bench_fast(scene, cam, sh, ns.repeat))
        if ns.dense_pixels > 0:
            row.update(bench_dense(scene, cam, sh, ns.dense_pixels))
        rows[name] = row
        print(name, row, file=sys.stderr, flush=True)
    out = {"torch_threads": torch.get_num_threads(), "numba_threads": numba.get_num_threads(),
           "numba_threading_layer": numba.threading_layer(),
           "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "(unset)"), "scenes": rows}
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
