"""What the studio's rays hit: the clothed body, the headset and (for the ego view) a room.

A ``Scene`` is one triangle soup with per-face material ids and per-vertex attributes the
shader needs (rest-pose positions for solid textures, UVs, part labels); built once per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from egoavatar.character import skeleton as S
from egoavatar.character.model import Character
from egoavatar.headset import LABEL_HEADSET, ego_mount
from egoavatar.studio.clothing import vertex_normals

# material ids of faces that are not body
MAT_HEADSET, MAT_ROOM_FLOOR, MAT_ROOM_WALL = 100, 101, 102


@dataclass
class Scene:
    vertices: np.ndarray  # [V, 3] world
    faces: np.ndarray  # [F, 3]
    normals: np.ndarray  # [V, 3]
    face_material: np.ndarray  # [F] garment id (0..4) for body faces, MAT_* otherwise
    face_label: np.ndarray  # [F] part-label value (1 + part index, LABEL_HEADSET, or 0 for the room)
    rest: np.ndarray  # [V, 3] rest-pose positions (body) or world positions (room), for solid textures
    uv: np.ndarray  # [F, 3, 2] per-corner UVs (zeros off the body)
    num_body_faces: int

    def mesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)


def headset_parts(char: Character) -> trimesh.Trimesh:
    """A head-mounted display in the rest pose: visor, strap and the stick holding the ego camera."""
    v = char.template.vertices.numpy()
    head = char.template.parts.numpy() == S.PARTS.index("head")
    hv = v[head]
    _top, front = hv[:, 1].max(), hv[:, 2].max()
    eye_y = float(char.bone_rest_heads[char.meta["bones"].index("eye.L"), 1])
    cx = float(char.joint_centers[S.JOINT_NAMES.index("head"), 0])
    cz = float(np.median(hv[:, 2]))
    visor = trimesh.creation.box(extents=[0.19, 0.10, 0.09])
    visor.apply_translation([cx, eye_y + 0.005, front - 0.01])
    strap = trimesh.creation.annulus(r_min=0.095, r_max=0.105, height=0.035, sections=24)
    strap.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    strap.apply_scale([1.0, 1.0, 1.15])
    strap.apply_translation([cx, eye_y + 0.02, cz])
    cam = ego_mount(char)[:3, 3]
    base = np.array([cx, eye_y + 0.05, front - 0.02])  # from the visor's top edge
    # the lens looks down from just under its housing; the stick joins the housing from above
    housing_centre = cam + np.array([0.0, 0.026, 0.0])
    stick = trimesh.creation.cylinder(radius=0.008, segment=[base, housing_centre + np.array([0.0, 0.02, 0.0])])
    housing = trimesh.creation.box(extents=[0.04, 0.04, 0.04])
    housing.apply_translation(housing_centre)
    return trimesh.util.concatenate([visor, strap, stick, housing])


def room_mesh(outdoor: bool = False) -> trimesh.Trimesh:
    """An 8 × 3 × 8 m room (floor and four walls), or for ``outdoor`` a large ground plane."""
    if outdoor:
        g = trimesh.creation.box(extents=[60.0, 0.02, 60.0])
        g.apply_translation([0.0, -0.011, 0.0])
        return g
    parts = []
    floor = trimesh.creation.box(extents=[8.0, 0.02, 8.0])
    floor.apply_translation([0.0, -0.011, 0.0])
    parts.append(floor)
    for x, z, ex, ez in ((4.0, 0.0, 0.02, 8.0), (-4.0, 0.0, 0.02, 8.0), (0.0, 4.0, 8.0, 0.02), (0.0, -4.0, 8.0, 0.02)):
        w = trimesh.creation.box(extents=[ex, 3.0, ez])
        w.apply_translation([x, 1.5, z])
        parts.append(w)
    return trimesh.util.concatenate(parts)


def build_scene(
    char: Character,
    body_vertices: np.ndarray,  # [Vb, 3] posed, clothed
    head_transform: np.ndarray | None,  # [4, 4] head joint skinning transform, None = no headset
    room: trimesh.Trimesh | None,
) -> Scene:
    bf = char.body.faces.numpy()
    garment = char.body.garment.numpy()
    parts = char.body.parts.numpy()
    verts = [body_vertices]
    faces = [bf]
    mats = [np.max(garment[bf], axis=1)]
    labels = [1 + parts[bf[:, 0]]]
    rest = [char.body.vertices.numpy()]
    uv = [char.body.uv.numpy()]
    offset = len(body_vertices)
    for mesh, mat, label, transform in (
        (headset_parts(char) if head_transform is not None else None, MAT_HEADSET, LABEL_HEADSET, head_transform),
        (room, MAT_ROOM_FLOOR, 0, None),
    ):
        if mesh is None:
            continue
        v = np.asarray(mesh.vertices, dtype=np.float64)
        rest.append(v.copy())
        if transform is not None:
            v = v @ transform[:3, :3].T + transform[:3, 3]
        f = np.asarray(mesh.faces) + offset
        verts.append(v)
        faces.append(f)
        m = np.full(len(f), mat)
        if mat == MAT_ROOM_FLOOR:
            fn = np.asarray(mesh.face_normals)
            m = np.where(np.abs(fn[:, 1]) > 0.9, MAT_ROOM_FLOOR, MAT_ROOM_WALL)
        mats.append(m)
        labels.append(np.full(len(f), label))
        uv.append(np.zeros((len(f), 3, 2), dtype=np.float32))
        offset += len(v)
    V = np.concatenate(verts)
    F = np.concatenate(faces)
    normals = vertex_normals(V, F)
    # box meshes have shared corners: flat normals for non-body faces come from face normals in the shader
    return Scene(V, F, normals, np.concatenate(mats), np.concatenate(labels), np.concatenate(rest),
                 np.concatenate(uv), len(bf))
