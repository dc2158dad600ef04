"""Derived job outputs: the motion as BVH, per-frame GLB meshes and per-frame 3DGS PLY files.

The pipeline's results carry θ [54], the deformed template vertices and (when the job asked for
``gaussians``) the frame's Gaussians as PLY. What a stage did not return is made from what it did:
the GLB from the template posed by θ when no vertices came back, and the PLY from the frame's mesh
(one small grey Gaussian per vertex) when no Gaussians came back. Responses say which in the
``X-Egoavatar-Source`` header. Stages in pass-through mode return θ = 0 and nothing else.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import torch
import trimesh
from trimesh.visual import TextureVisuals

from egoavatar.bundle import AvatarBundle
from egoavatar.bvh import write_bvh
from egoavatar.character.export import uv_split
from egoavatar.errors import NotFoundError
from egoavatar.headset import ego_mount
from egoavatar.lru import LRU
from egoavatar.splatting import save_ply
from egoavatar.splatting._constants import SH_C0

GREY = 0.62


class Characters:
    """A small LRU of loaded avatar characters (loading one takes ~0.2 s and ~20 MB)."""

    def __init__(self, size: int = 3):
        self._cache = LRU(size)

    def get(self, avatar: str):
        return self._cache.get_or_load(avatar, lambda name: AvatarBundle.open(name).character())

    def static_head_pose(self, avatar: str) -> np.ndarray:
        """Without a head-pose track: the headset where it sits on the standing avatar (camera_to_world [4, 4])."""
        return ego_mount(self.get(avatar))


def _theta(job_dir: Path, seq: int | None = None) -> np.ndarray:
    theta = np.load(job_dir / "theta.npy")
    if seq is None:
        return theta
    if not 0 <= seq < len(theta):
        raise NotFoundError(f"frame {seq} does not exist (the job has frames 0..{len(theta) - 1})")
    return theta[seq]


def _cached(path: Path, make) -> Path:
    if not path.is_file():
        tmp = path.with_name(path.name + f".{threading.get_ident()}.part")
        make(tmp)
        tmp.replace(path)
    return path


def _vertices(job_dir: Path, char, seq: int) -> tuple[np.ndarray, str]:
    """Frame ``seq``'s template vertices [V, 3]: the pipeline's deformed ones, else the template posed by θ."""
    import torch

    theta = torch.from_numpy(_theta(job_dir, seq))
    stored = job_dir / "vertices" / f"{seq:06d}.npy"
    if stored.is_file():
        v = np.load(stored)
        if v.shape == tuple(char.template.vertices.shape):
            return v.astype(np.float64), "pipeline"
    with torch.no_grad():
        return char.pose(theta[None].float())[0].numpy().astype(np.float64), "posed-template"


def motion_bvh(job_dir: Path, char, fps: float) -> Path:
    return _cached(job_dir / "motion.bvh", lambda p: write_bvh(p, char, torch.from_numpy(_theta(job_dir)), fps))


def mesh_glb(job_dir: Path, char, seq: int) -> tuple[Path, str]:
    v, source = _vertices(job_dir, char, seq)
    m = char.template

    def make(p: Path) -> None:
        sv, sf, suv, _ = uv_split(v, m.faces.numpy(), m.uv.numpy())
        p.write_bytes(trimesh.Trimesh(sv, sf, visual=TextureVisuals(uv=suv), process=False).export(file_type="glb"))

    return _cached(job_dir / f"mesh_{seq:06d}.glb", make), source


def gaussians_ply(job_dir: Path, char, seq: int) -> tuple[Path, str]:
    predicted = job_dir / "gaussians" / f"{seq:06d}.ply"
    if predicted.is_file():
        _theta(job_dir, seq)  # range check
        return predicted, "pipeline"
    v, source = _vertices(job_dir, char, seq)

    def make(p: Path) -> None:
        faces = char.template.faces.numpy()
        edges = np.linalg.norm(v[faces[:, [1, 2, 0]]] - v[faces], axis=-1)
        n = len(v)
        save_ply(p, v, np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), np.full((n, 3), 0.5 * float(edges.mean())),
                 np.full(n, 0.9), np.full((n, 1, 3), (GREY - 0.5) / SH_C0))

    return _cached(job_dir / f"gaussians_{seq:06d}.ply", make), f"from-mesh ({source})"
