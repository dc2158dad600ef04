"""3DGS PLY files in the INRIA layout, read and written with numpy (binary little endian, float32).

Vertex properties, in order: x y z, nx ny nz (zeros), f_dc_0..2, f_rest_0..3(K-1)-1, opacity, scale_0..2,
rot_0..3. Stored values are pre-activation as in 3DGS: opacity as a logit, scales as logs, rot as the
(w, x, y, z) quaternion; f_rest is channel-major (all R coefficients 1..K-1, then G, then B).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from egoavatar.errors import ArtifactError, InvalidInputError

_OPACITY_EPS = 1e-6  # opacities are clipped to [eps, 1 - eps] so that their logits stay finite
_SCALE_MIN = 1e-30
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


@dataclass(frozen=True)
class Gaussians:
    """Activated Gaussian parameters as ``rasterization`` takes them (float32, CPU)."""

    means: Tensor  # [N, 3]
    quats: Tensor  # [N, 4] (w, x, y, z)
    scales: Tensor  # [N, 3]
    opacities: Tensor  # [N]
    sh: Tensor  # [N, K, 3]

    @property
    def sh_degree(self) -> int:
        return math.isqrt(self.sh.shape[1]) - 1


def _array(name: str, v: Tensor | np.ndarray, shape: tuple[int | None, ...]) -> np.ndarray:
    a = v.detach().cpu().numpy() if isinstance(v, Tensor) else np.asarray(v)
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape, strict=True)):
        raise InvalidInputError(f"{name} must have shape {list(shape)}, got {list(a.shape)}")
    if not np.issubdtype(a.dtype, np.floating) or not np.isfinite(a).all():
        raise InvalidInputError(f"{name} must hold finite floats")
    return a.astype(np.float64)


def save_ply(
    path: str | Path,
    means: Tensor | np.ndarray,  # [N, 3]
    quats: Tensor | np.ndarray,  # [N, 4] (w, x, y, z)
    scales: Tensor | np.ndarray,  # [N, 3] (activated, > 0)
    opacities: Tensor | np.ndarray,  # [N] in [0, 1]
    sh: Tensor | np.ndarray,  # [N, K, 3], K = (degree + 1)²
) -> Path:
    """Write Gaussians as a standard 3DGS PLY file; returns the path."""
    m = _array("means", means, (None, 3))
    N = m.shape[0]
    q = _array("quats", quats, (N, 4))
    s = _array("scales", scales, (N, 3))
    o = _array("opacities", opacities, (N,))
    f = _array("sh", sh, (N, None, 3))
    K = f.shape[1]
    if K == 0 or math.isqrt(K) ** 2 != K:
        raise InvalidInputError(f"sh must hold (degree + 1)² coefficients, got {K}")
    if (s < 0).any() or ((o < 0) | (o > 1)).any():
        raise InvalidInputError("scales must be >= 0 and opacities in [0, 1]")
    o = np.clip(o, _OPACITY_EPS, 1 - _OPACITY_EPS)
    columns = [m, np.zeros((N, 3)), f[:, 0, :], f[:, 1:, :].transpose(0, 2, 1).reshape(N, 3 * (K - 1)),
               np.log(o / (1 - o))[:, None], np.log(np.maximum(s, _SCALE_MIN)), q]
    data = np.concatenate(columns, axis=1).astype("<f4")
    names = (["x", "y", "z", "nx", "ny", "nz"] + [f"f_dc_{i}" for i in range(3)]
             + [f"f_rest_{i}" for i in range(3 * (K - 1))] + ["opacity"] + [f"scale_{i}" for i in range(3)]
             + [f"rot_{i}" for i in range(4)])
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {N}"]
    header += [f"property float {n}" for n in names] + ["end_header"]
    path = Path(path)
    with path.open("wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(data.tobytes())
    return path


def _read_header(fh) -> tuple[int, list[tuple[str, str]]]:
    """-> (vertex count, [(name, numpy dtype)]) of a binary little-endian PLY whose first element is 'vertex'."""
    if fh.readline().strip() != b"ply":
        raise ArtifactError("not a PLY file")
    count, props, element = -1, [], None
    while True:
        line = fh.readline()
        if not line:
            raise ArtifactError("PLY header has no end_header")
        words = line.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format" and words[1:2] != ["binary_little_endian"]:
            raise ArtifactError(f"unsupported PLY format {' '.join(words[1:])!r} (binary_little_endian only)")
        if words[0] == "element":
            if element is None and words[1] != "vertex":
                raise ArtifactError("the first PLY element must be 'vertex'")
            element = words[1]
            if element == "vertex":
                count = int(words[2])
        elif words[0] == "property" and element == "vertex":
            if words[1] == "list" or words[1] not in _PLY_TYPES:
                raise ArtifactError(f"unsupported vertex property {' '.join(words[1:])!r}")
            props.append((words[2], "<" + _PLY_TYPES[words[1]]))
    if count < 0:
        raise ArtifactError("PLY file has no vertex element")
    return count, props


def load_ply(path: str | Path) -> Gaussians:
    """Read a 3DGS PLY file (any SH degree 0..3) into activated parameters."""
    try:
        with Path(path).open("rb") as fh:
            count, props = _read_header(fh)
            dtype = np.dtype(props)
            body = fh.read(count * dtype.itemsize)
    except (OSError, ValueError, IndexError, UnicodeError) as exc:
        raise ArtifactError(f"cannot read PLY file {path}: {exc}") from None
    if len(body) != count * dtype.itemsize:
        raise ArtifactError(f"PLY file {path} is truncated: {len(body)} of {count * dtype.itemsize} bytes")
    raw = np.frombuffer(body, dtype=dtype)
    names = set(dtype.names or ())
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"] + [f"scale_{i}" for i in range(3)] + [
        f"rot_{i}" for i in range(4)]
    missing = [n for n in required if n not in names]
    if missing:
        raise ArtifactError(f"PLY file {path} lacks 3DGS properties {missing}")
    n_rest = sum(1 for n in names if n.startswith("f_rest_"))
    K = n_rest // 3 + 1
    if n_rest % 3 or math.isqrt(K) ** 2 != K or any(f"f_rest_{i}" not in names for i in range(n_rest)):
        raise ArtifactError(f"PLY file {path} has {n_rest} f_rest properties, not 3((degree + 1)² - 1)")

    def cols(keys: list[str]) -> np.ndarray:
        return np.stack([raw[k].astype(np.float32) for k in keys], axis=1) if keys else np.zeros((count, 0), "f4")

    dc = cols(["f_dc_0", "f_dc_1", "f_dc_2"])
    rest = cols([f"f_rest_{i}" for i in range(n_rest)]).reshape(count, 3, K - 1).transpose(0, 2, 1)
    sh = np.concatenate([dc[:, None, :], rest], axis=1)
    opacity = 1.0 / (1.0 + np.exp(-raw["opacity"].astype(np.float64)))
    return Gaussians(
        means=torch.from_numpy(cols(["x", "y", "z"])),
        quats=torch.from_numpy(cols([f"rot_{i}" for i in range(4)])),
        scales=torch.from_numpy(np.exp(cols([f"scale_{i}" for i in range(3)]))),
        opacities=torch.from_numpy(opacity.astype(np.float32)),
        sh=torch.from_numpy(np.ascontiguousarray(sh)),
    )
