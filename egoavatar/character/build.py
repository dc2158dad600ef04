"""Build a Character from the anny body model (needs the ``.[studio]`` extra).

anny (MakeHuman CC0 assets, Apache-2.0 code) gives the full-resolution body, its rig and skinning
weights for a phenotype. From it we derive the 54-DoF skeleton, a decimated ~4,890-vertex
template with transferred weights, an xatlas UV atlas, a ~489-node embedded graph, part labels,
the 25 keypoints and the calibration poses.
"""

from __future__ import annotations

import importlib.metadata
import platform
from collections.abc import Callable

import numpy as np
import torch

from egoavatar.character import skeleton as S
from egoavatar.character.model import Character, SkinnedMesh, surface_error_cm
from egoavatar.errors import DependencyMissingError
from egoavatar.subjects import Subject

ANNY_RIG = "anny-blender"  # anny's pruned 104-bone rig, Blender bone frames, no reference orientations
ANNY_POSE_PARAMETERIZATION = "local-bone"
# anny: z up, facing -y, left = +x   ->   egoavatar: y up, facing +z, left = +x
ANNY_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
TEMPLATE_FACES = 9700
GRAPH_FACES = 974  # a closed mesh of ~489 vertices has ~2 × 489 faces
GRAPH_K = 4
DETAIL_JOINTS = ("neck", "head", "left_wrist", "right_wrist", "left_ankle", "left_toes", "right_ankle", "right_toes")
DENSITY_NOISE_M = 0.02
SKIN_K = 8

Progress = Callable[[str], None]


def load_anny():
    """-> an anny model in the configuration the character is built and tested against."""
    try:
        import anny
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise DependencyMissingError(
            "building a character needs the anny body model: pip install -e '.[studio]' (make setup does)"
        ) from exc
    return anny.Anny(rig=ANNY_RIG, pose_parameterization=ANNY_POSE_PARAMETERIZATION)


def anny_rest(model, phenotype: dict[str, float]) -> dict[str, np.ndarray]:
    """Rest-pose vertices, bone poses and heads of anny for a phenotype, in anny's frame (float64)."""
    eye = torch.eye(4, dtype=model.dtype)[None, None].repeat(1, model.bone_count, 1, 1)
    with torch.no_grad():
        out = model(pose_parameters=eye, phenotype_kwargs=phenotype)
    return {
        "vertices": out["rest_vertices"][0].double().numpy(),
        "bone_poses": out["rest_bone_poses"][0].double().numpy(),
    }


def world_shift(rest_vertices_anny: np.ndarray, root_head_anny: np.ndarray) -> np.ndarray:
    """Translation putting the feet on y = 0 and the root above the origin (after ANNY_TO_WORLD)."""
    v = rest_vertices_anny @ ANNY_TO_WORLD.T
    r = ANNY_TO_WORLD @ root_head_anny
    return np.array([-r[0], -v[:, 1].min(), -r[2]])


def bone_to_joint(labels: list[str], parents: list[int]) -> np.ndarray:
    """Each anny bone -> the skeleton joint whose rotation it follows (its nearest joint ancestor)."""
    start = {b: ji for ji, j in enumerate(S.JOINTS) for b in j.bones}
    out = np.zeros(len(labels), dtype=np.int64)
    for i in range(len(labels)):
        k = i
        while labels[k] not in start:
            k = parents[k]
        out[i] = start[labels[k]]
    return out


def _top_k_weights(dense: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    idx = np.argsort(-dense, axis=1)[:, :k]
    w = np.take_along_axis(dense, idx, axis=1)
    w = np.where(w > 1e-6, w, 0.0)
    w = w / w.sum(1, keepdims=True)
    return idx.astype(np.int64), w.astype(np.float32)


def _parts_and_garments(dense: np.ndarray, subject: Subject) -> tuple[np.ndarray, np.ndarray]:
    dom = dense.argmax(1)
    parts = np.array([S.PARTS.index(S.JOINT_PART[S.JOINT_NAMES[j]]) for j in dom], dtype=np.int64)
    garment = np.array([subject.clothing.get(S.JOINT_NAMES[j], 0) for j in dom], dtype=np.int64)
    return parts, garment


def _largest_component(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """-> indices of the faces in the largest connected component."""
    import trimesh

    labels = trimesh.graph.connected_component_labels(
        trimesh.graph.face_adjacency(faces), node_count=len(faces)
    )
    return np.flatnonzero(labels == np.bincount(labels).argmax())


def _decimate_uniform(v: np.ndarray, f: np.ndarray, dense: np.ndarray):
    """Quadric decimation to TEMPLATE_FACES with a roughly uniform density over the body.

    Quadric error keeps curved detail (face, fingers, toes) and drops flat skin first, which
    would leave the clothed torso with a few hundred vertices. So the collapse order is computed
    on a copy whose non-detail regions carry seeded normal noise (high curvature everywhere), and
    the collapses are replayed on the true positions: template vertices are a subset of the body
    vertices. -> (vertices [V, 3], faces [F, 3], body vertex index [V])."""
    import fast_simplification
    import trimesh

    detail = [S.JOINT_NAMES.index(n) for n in DETAIL_JOINTS]
    normals = trimesh.Trimesh(v, f, process=False).vertex_normals
    noise = np.random.default_rng(0).normal(size=len(v))
    probe = v + (DENSITY_NOISE_M * (1.0 - dense[:, detail].sum(1)) * noise)[:, None] * normals
    _, _, collapses = fast_simplification.simplify(
        probe.astype(np.float32), f.astype(np.int32), target_count=TEMPLATE_FACES, return_collapses=True
    )
    # replay: vertex i1 merges into i0, which keeps its original position
    parent = np.arange(len(v))
    for i0, i1 in collapses:
        parent[i1] = i0

    def root(i: np.ndarray) -> np.ndarray:
        while True:
            nxt = parent[i]
            if np.array_equal(nxt, i):
                return i
            i = nxt

    final = root(np.arange(len(v)))
    cf = final[f]
    cf = cf[(cf[:, 0] != cf[:, 1]) & (cf[:, 1] != cf[:, 2]) & (cf[:, 2] != cf[:, 0])]
    cf = cf[np.unique(np.sort(cf, axis=1), axis=0, return_index=True)[1]]
    cf = cf[_largest_component(v, cf)]
    body_index = np.unique(cf)
    rt = -np.ones(len(v), dtype=np.int64)
    rt[body_index] = np.arange(len(body_index))
    return v[body_index], rt[cf], body_index.astype(np.int64)


def _embedded_graph(v: np.ndarray, f: np.ndarray):
    """Nodes = vertices of a further decimation snapped to the template; K geodesic-nearest weights."""
    import fast_simplification
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra
    from scipy.spatial import cKDTree

    cv, cf = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32), target_count=GRAPH_FACES)
    _, snap = cKDTree(v).query(cv)
    node_vertex, inverse = np.unique(snap, return_inverse=True)
    edges = np.concatenate([inverse[cf[:, [0, 1]]], inverse[cf[:, [1, 2]]], inverse[cf[:, [2, 0]]]])
    edges = np.sort(edges, axis=1)
    edges = np.unique(edges[edges[:, 0] != edges[:, 1]], axis=0)
    # geodesic distances on the template's edge graph
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    lengths = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    graph = sp.coo_matrix((lengths, (e[:, 0], e[:, 1])), shape=(len(v), len(v))).tocsr()
    graph = graph.maximum(graph.T)
    dist = dijkstra(graph, directed=False, indices=node_vertex, limit=0.5)  # [N, V]
    dist = np.where(np.isfinite(dist), dist, 1e3)
    order = np.argsort(dist, axis=0)[: GRAPH_K + 1].T  # [V, K+1]
    d = np.take_along_axis(dist.T, order, axis=1)
    w = np.clip(1.0 - d[:, :GRAPH_K] / np.maximum(d[:, GRAPH_K:], 1e-9), 0.0, None) ** 2
    w = np.where(w.sum(1, keepdims=True) > 0, w, 1.0)
    w = w / w.sum(1, keepdims=True)
    return v[node_vertex], node_vertex, edges, order[:, :GRAPH_K], w


def _uv_atlas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(v.astype(np.float32), f.astype(np.uint32))
    chart = xatlas.ChartOptions()
    pack = xatlas.PackOptions()
    pack.resolution = 512
    pack.padding = 2
    pack.bilinear = True
    pack.bruteForce = False
    atlas.generate(chart, pack)
    vmapping, indices, uvs = atlas[0]
    if not np.array_equal(vmapping[indices], f):
        raise RuntimeError("xatlas reordered the faces")
    return uvs[indices].astype(np.float32)  # [F, 3, 2]


def _solve_tpose(char: Character) -> torch.Tensor:
    """Arms raised to the horizontal, straight and lateral: a small IK on the arm keypoints."""
    kp = {n: i for i, n in enumerate(S.KEYPOINT_NAMES)}
    rest = char.keypoints(torch.zeros(1, S.NUM_DOF, dtype=torch.float64))[0]
    targets, ids = [], []
    for side, sign in (("left", 1.0), ("right", -1.0)):
        sh = rest[kp[f"{side}_shoulder"]]
        reach = 0.0
        prev = sh
        for name in ("elbow", "wrist"):
            p = rest[kp[f"{side}_{name}"]]
            reach += float((p - prev).norm())
            prev = p
            targets.append(sh + torch.tensor([sign * reach, 0.0, 0.0], dtype=torch.float64))
            ids.append(kp[f"{side}_{name}"])
    targets_t = torch.stack(targets)
    free = [i for i, n in enumerate(S.DOF_NAMES) if any(k in n for k in ("shoulder", "elbow", "forearm"))]
    theta = torch.zeros(1, S.NUM_DOF, dtype=torch.float64)
    x = torch.zeros(len(free), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([x], max_iter=200, line_search_fn="strong_wolfe")
    lo, hi = char.theta_min.double()[free], char.theta_max.double()[free]

    def closure():
        opt.zero_grad()
        th = theta.clone()
        th[0, free] = x
        loss = (char.keypoints(th)[0, ids] - targets_t).pow(2).sum()
        loss = loss + 10.0 * (torch.relu(x - hi) + torch.relu(lo - x)).pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    theta[0, free] = x.detach()
    return char.clamp(theta[0]).float()


def build_character(subject: Subject, command: str, progress: Progress = lambda _m: None) -> Character:
    """The whole build; deterministic for a subject (no randomness besides seeded sampling)."""

    progress("anny: loading the body model (first use builds a ~1 GB cache, ~1 min)")
    model = load_anny()
    labels, parents = list(model.bone_labels), [int(p) for p in model.bone_parents]
    rest = anny_rest(model, subject.phenotype)
    A = ANNY_TO_WORLD
    root = labels.index("root")
    shift = world_shift(rest["vertices"], rest["bone_poses"][root, :3, 3])
    to_world = lambda p: p @ A.T + shift  # noqa: E731
    verts = to_world(rest["vertices"])
    heads = to_world(rest["bone_poses"][:, :3, 3])
    frames = np.einsum("ij,bjk->bik", A, rest["bone_poses"][:, :3, :3])
    faces_full = model.get_triangular_faces().cpu().numpy().astype(np.int64)
    uv_full = model.texture_coordinates.cpu().numpy()[model.face_texture_coordinate_indices.cpu().numpy()]
    uv_full = uv_full.reshape(-1, 3, 2) if uv_full.ndim == 3 else uv_full

    progress("skeleton: joints, frames and weights")
    bj = bone_to_joint(labels, parents)
    idx = {n: i for i, n in enumerate(labels)}
    centers = np.stack([heads[[idx[b] for b in j.bones]].mean(0) for j in S.JOINTS])
    joint_frames = np.stack([frames[idx[j.bones[len(j.bones) // 2]]] for j in S.JOINTS])
    joint_parents = np.array(
        [-1] + [int(bj[parents[idx[j.bones[0]]]]) for j in S.JOINTS[1:]], dtype=np.int64
    )
    assert all(p < i for i, p in enumerate(joint_parents)), joint_parents
    vbw = model.vertex_bone_weights.cpu().numpy()
    vbi = model.vertex_bone_indices.cpu().numpy()
    dense_full = np.zeros((len(verts), S.NUM_JOINTS))
    np.add.at(dense_full, (np.repeat(np.arange(len(verts)), vbi.shape[1]), bj[vbi].ravel()), vbw.ravel())
    dense_full /= dense_full.sum(1, keepdims=True)

    # Full-resolution body: main surface first (its face count is recorded), then eyes etc.
    main_faces = _largest_component(verts, faces_full)
    other = np.setdiff1d(np.arange(len(faces_full)), main_faces)
    order = np.concatenate([main_faces, other])
    faces_full, uv_full = faces_full[order], uv_full[order]
    bj_idx, bj_w = _top_k_weights(dense_full, SKIN_K)
    parts_b, garment_b = _parts_and_garments(dense_full, subject)
    body = SkinnedMesh(
        torch.tensor(verts, dtype=torch.float32), torch.tensor(faces_full), torch.tensor(uv_full, dtype=torch.float32),
        torch.tensor(bj_idx), torch.tensor(bj_w), torch.tensor(parts_b), torch.tensor(garment_b),
    )

    progress(f"template: decimating {len(main_faces)} faces to ~{TEMPLATE_FACES}")
    used = np.unique(faces_full[: len(main_faces)])
    remap = -np.ones(len(verts), dtype=np.int64)
    remap[used] = np.arange(len(used))
    mv, mf = verts[used], remap[faces_full[: len(main_faces)]]
    tv, tf, body_index = _decimate_uniform(mv, mf, dense_full[used])
    body_index = used[body_index]

    progress("template: skinning weights (template vertices are body vertices)")
    dense_t = dense_full[body_index]
    t_idx, t_w = _top_k_weights(dense_t, SKIN_K)
    parts_t, garment_t = _parts_and_garments(dense_t, subject)

    progress("template: UV atlas (xatlas)")
    uv_t = _uv_atlas(tv, tf)

    progress("embedded graph")
    nodes, node_vertex, edges, vnodes, vweights = _embedded_graph(tv, tf)

    lo, hi = S.dof_tables()[2:]
    kp_rest = np.stack([heads[idx[k.bone]] for k in S.KEYPOINTS])
    kp_joint = np.array([bj[idx[k.bone]] for k in S.KEYPOINTS], dtype=np.int64)
    template = SkinnedMesh(
        torch.tensor(tv, dtype=torch.float32), torch.tensor(tf), torch.tensor(uv_t),
        torch.tensor(t_idx), torch.tensor(t_w), torch.tensor(parts_t), torch.tensor(garment_t),
    )
    f32 = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    meta = {
        "subject": subject.name,
        "description": subject.description,
        "phenotype": subject.phenotype,
        "anny_version": importlib.metadata.version("anny"),
        "anny_rig": ANNY_RIG,
        "anny_pose_parameterization": ANNY_POSE_PARAMETERIZATION,
        "anny_to_world_rotation": A.tolist(),
        "anny_to_world_shift": shift.tolist(),
        "bones": labels,
        "dof_names": list(S.DOF_NAMES),
        "joint_names": list(S.JOINT_NAMES),
        "keypoint_names": list(S.KEYPOINT_NAMES),
        "parts": list(S.PARTS),
        "body_main_faces": len(main_faces),
        "frame": "metres, y up, faces +z at rest, left = +x; rest pose = anny A-pose",
        "created_by": command,
        "python": platform.python_version(),
    }
    char = Character(
        meta=meta, template=template, body=body,
        joint_parents=torch.tensor(joint_parents), joint_centers=f32(centers), joint_frames=f32(joint_frames),
        theta_min=f32(lo), theta_max=f32(hi), keypoint_rest=f32(kp_rest), keypoint_joint=torch.tensor(kp_joint),
        graph_nodes=f32(nodes), graph_node_vertex=torch.tensor(node_vertex), graph_edges=torch.tensor(edges),
        vertex_nodes=torch.tensor(vnodes), vertex_node_weights=f32(vweights),
        bone_rest_heads=f32(heads), bone_joint=torch.tensor(bj), template_body_vertex=torch.tensor(body_index),
    )
    progress("calibration poses")
    char.poses = {"apose": torch.zeros(S.NUM_DOF), "tpose": _solve_tpose(_as_double(char))}
    progress("surface error against the full-resolution body")
    err = surface_error_cm(char)
    char.meta["build_report"] = {"surface_error_mean_cm": err["mean_cm"], "hausdorff_cm": err["max_cm"], **err}
    char.validate("built character")
    return char


def _as_double(char: Character) -> Character:
    from dataclasses import replace

    return replace(char, joint_centers=char.joint_centers.double(), joint_frames=char.joint_frames.double(),
                   keypoint_rest=char.keypoint_rest.double(), theta_min=char.theta_min.double(),
                   theta_max=char.theta_max.double())
