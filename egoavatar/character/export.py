"""Export posed characters as GLB / PLY / OBJ (trimesh), with UVs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import trimesh

from egoavatar.character.model import Character, SkinnedMesh
from egoavatar.errors import InvalidInputError

FORMATS = (".glb", ".gltf", ".ply", ".obj")


def uv_split(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray):
    """Split vertices at UV seams: -> (vertices [V', 3], faces [F, 3], uv [V', 2], source index [V'])."""
    keys = np.concatenate([faces.reshape(-1, 1), np.round(uv.reshape(-1, 2) * 1e6).astype(np.int64)], 1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    first = np.zeros(len(uniq), dtype=np.int64)
    first[inverse[::-1]] = np.arange(len(inverse))[::-1]
    src = uniq[:, 0]
    return vertices[src], inverse.reshape(faces.shape), uv.reshape(-1, 2)[first], src


def mesh_trimesh(vertices: np.ndarray, mesh: SkinnedMesh) -> trimesh.Trimesh:
    """Vertices [V, 3] of ``mesh`` (posed or deformed) -> a trimesh.Trimesh with its UV texture coordinates."""
    sv, sf, suv, _ = uv_split(vertices, mesh.faces.numpy(), mesh.uv.numpy())
    return trimesh.Trimesh(sv, sf, visual=trimesh.visual.TextureVisuals(uv=suv), process=False)


def posed_trimesh(char: Character, theta: torch.Tensor, mesh: str = "template"):
    """θ [54] -> a trimesh.Trimesh of the posed template (or full body) with UV texture coordinates."""
    with torch.no_grad():
        if mesh == "template":
            v = char.pose(theta[None].float())[0].numpy()
            m: SkinnedMesh = char.template
        elif mesh == "body":
            v = char.pose_body(theta[None].float())[0].numpy()
            m = char.body
        else:
            raise InvalidInputError(f"mesh must be 'template' or 'body', got {mesh!r}")
    return mesh_trimesh(v, m)


def export_posed(char: Character, theta: torch.Tensor, out: str | Path, mesh: str = "template") -> Path:
    out = Path(out)
    if out.suffix.lower() not in FORMATS:
        raise InvalidInputError(f"unsupported export format {out.suffix!r}; use one of {', '.join(FORMATS)}")
    if not torch.isfinite(theta).all():
        raise InvalidInputError("pose contains NaN or inf")
    out.parent.mkdir(parents=True, exist_ok=True)
    posed_trimesh(char, theta, mesh).export(out)
    return out
