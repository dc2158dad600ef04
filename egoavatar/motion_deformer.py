"""MotionDeformer (paper §4.3, after DDC): skeletal motion -> embedded-graph and per-vertex deformations.

Input: the motion of frames τ−2, τ−1, τ (θ [3, 54]), normalised (``motion_features``): the 48 joint
angles at τ and their two last per-frame changes, plus the root's motion expressed in its own
frame (gravity direction, linear and angular velocity) so the result is invariant to where the
subject stands and which way it faces, but still sees what drives cloth (gravity, swinging).

EGNet F_EG: a structure-aware graph network over the N embedded-graph nodes. Its first layer has
weights of its own per node and sees only the DoFs of joints within ``hops`` of the node's
dominant skinning joint (plus the root motion), as DDC localises motion to nodes; residual graph
convolutions (self + neighbour-mean, shared weights, per-node biases) follow; a zero-initialised
head gives per-node rotation vectors a_k (-> R(a_k) with roma) and translations t_k.
DeltaNet F_δ: a graph network over the template's own mesh (every vertex, 1-ring mean), input the
EGNet node features blended to the vertices with the embedded-graph weights, and the graph-deformed
canonical template T(T0, α, t, 0); a zero-initialised head gives offsets d. The posed surface is the
character function M = W(T(T0, α, t, d), J(θ_τ), 𝒲) (``Character.pose``), so zero heads are LBS.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numba
import numpy as np
import roma
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from egoavatar.character import skeleton as S
from egoavatar.character.model import Character
from egoavatar.errors import ArtifactError, InvalidInputError
from egoavatar.ik_kinematics import Rig, skinning_transforms

WINDOW = 3  # frames τ−2..τ
NUM_LOCAL_DOF = S.NUM_DOF - 6
NUM_GLOBAL_FEATURES = 15  # gravity (3), root linear velocity ×2 (6), root angular velocity ×2 (6)
NUM_FEATURES = 3 * NUM_LOCAL_DOF + NUM_GLOBAL_FEATURES
VELOCITY_GAIN = 10.0  # per-frame changes (rad, m) are ~0.01-0.1: scaled to ~0.1-1
OUTPUT_NAMES = ("vertices", "rotations", "translations", "offsets")
META_KEY = "egoavatar.motion_deformer"


@dataclass
class MotionDeformerConfig:
    hops: int = 2  # a node sees the DoFs of joints this many skeleton edges from its dominant joint
    node_in: int = 8  # width of the per-node (structure-aware) input layer
    node_hidden: int = 32  # EGNet width
    node_layers: int = 3  # EGNet residual graph convolutions
    vertex_hidden: int = 16  # DeltaNet width
    vertex_layers: int = 3  # DeltaNet residual mesh convolutions
    rotation_scale: float = 0.1  # rad per unit of the rotation head
    translation_scale: float = 0.01  # m per unit of the translation head
    offset_scale: float = 0.005  # m per unit of the offset head

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MotionDeformerConfig:
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


# ----------------------------------------------------------------------------- pure functions
def motion_windows(
    theta: Tensor,  # [T, 54] a clip
) -> Tensor:  # [T, 3, 54] frames (τ−2, τ−1, τ), the first frame repeated before the start
    """Causal three-frame windows of a clip."""
    if theta.ndim != 2 or theta.shape[1] != S.NUM_DOF:
        raise InvalidInputError(f"theta must be [T, 54], got {tuple(theta.shape)}")
    idx = torch.arange(theta.shape[0])[:, None] + torch.arange(-WINDOW + 1, 1)[None]
    return theta[idx.clamp(min=0)]


def _vee(M: Tensor) -> Tensor:
    """[..., 3, 3] -> the axial vector of its skew part [..., 3] (≈ the rotation vector of a small rotation)."""
    A = 0.5 * (M - M.transpose(-1, -2))
    return torch.stack([A[..., 2, 1], A[..., 0, 2], A[..., 1, 0]], dim=-1)


def motion_features(
    window: Tensor,  # [B, 3, 54] θ at τ−2, τ−1, τ
) -> Tensor:  # [B, NUM_FEATURES]
    """θ̂^τ: joint angles at τ, their per-frame changes, and the root's gravity and velocities in its own frame."""
    if window.ndim != 3 or window.shape[1:] != (WINDOW, S.NUM_DOF):
        raise InvalidInputError(f"motion window must be [B, 3, 54], got {tuple(window.shape)}")
    local = window[:, :, 6:]
    d1 = (local[:, 2] - local[:, 1]) * VELOCITY_GAIN
    d2 = (local[:, 1] - local[:, 0]) * VELOCITY_GAIN
    R = roma.rotvec_to_rotmat(window[:, :, 3:6])  # [B, 3, 3, 3]
    Rt = R.transpose(-1, -2)
    gravity = Rt[:, 2, :, 1] * -1.0  # R_τᵀ (0, −1, 0)
    z = window[:, :, 0:3]
    v1 = (Rt[:, 2] @ (z[:, 2] - z[:, 1]).unsqueeze(-1)).squeeze(-1) * VELOCITY_GAIN
    v2 = (Rt[:, 1] @ (z[:, 1] - z[:, 0]).unsqueeze(-1)).squeeze(-1) * VELOCITY_GAIN
    w1 = _vee(Rt[:, 1] @ R[:, 2]) * VELOCITY_GAIN
    w2 = _vee(Rt[:, 0] @ R[:, 1]) * VELOCITY_GAIN
    return torch.cat([local[:, 2], d1, d2, gravity, v1, v2, w1, w2], dim=-1)


def skeleton_hops(parents: list[int]) -> np.ndarray:
    """-> [J, J] number of skeleton edges between every pair of joints."""
    J = len(parents)
    adj = np.full((J, J), J + 1, dtype=np.int64)
    np.fill_diagonal(adj, 0)
    for j, p in enumerate(parents):
        if p >= 0:
            adj[j, p] = adj[p, j] = 1
    for k in range(J):  # Floyd–Warshall on 24 joints
        adj = np.minimum(adj, adj[:, k:k + 1] + adj[k:k + 1, :])
    return adj


def node_feature_index(char: Character, hops: int) -> np.ndarray:
    """-> [N, Kmax] feature indices each node sees (padded with NUM_FEATURES, a constant-zero slot)."""
    dof_joint = S.dof_tables()[0][6:]  # joint of each local DoF
    dist = skeleton_hops(char.joint_parents.tolist())
    W = char.skin_weights_dense()[char.graph_node_vertex]  # [N, J]
    dominant = W.argmax(dim=1).numpy()
    rows = []
    for j in dominant:
        dofs = np.flatnonzero(dist[j, dof_joint] <= hops)
        rows.append(np.concatenate([dofs, NUM_LOCAL_DOF + dofs, 2 * NUM_LOCAL_DOF + dofs,
                                    3 * NUM_LOCAL_DOF + np.arange(NUM_GLOBAL_FEATURES)]))
    kmax = max(len(r) for r in rows)
    out = np.full((len(rows), kmax), NUM_FEATURES, dtype=np.int64)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


def neighbour_table(
    edges: np.ndarray,  # [E, 2] undirected
    n: int,
) -> tuple[np.ndarray, np.ndarray]:  # index [n, Dmax] (padded with n, a zero row), 1/degree [n, 1]
    """Padded neighbour lists for a mean over neighbours (``neighbour_mean``)."""
    nb: list[list[int]] = [[] for _ in range(n)]
    for a, b in np.asarray(edges):
        nb[int(a)].append(int(b))
        nb[int(b)].append(int(a))
    dmax = max(1, max(len(x) for x in nb))
    idx = np.full((n, dmax), n, dtype=np.int64)
    inv = np.zeros((n, 1), dtype=np.float32)
    for i, x in enumerate(nb):
        idx[i, : len(x)] = x
        inv[i, 0] = 1.0 / len(x) if x else 0.0
    return idx, inv


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """[F, 3] -> unique undirected edges [E, 2]."""
    f = np.asarray(faces)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)


def neighbour_mean(
    h: Tensor,  # [B, n, C]
    index: Tensor,  # [n, D] padded with n
    inv_degree: Tensor,  # [n, 1]
) -> Tensor:  # [B, n, C]
    """Mean of each node's neighbours' features (gathers: the form ONNX exports)."""
    padded = torch.cat([h, torch.zeros_like(h[:, :1])], dim=1)
    return padded[:, index].sum(dim=2) * inv_degree


def gather_matrix(
    index: Tensor,  # [n, D] columns (entries equal to ``m`` are padding)
    weight: Tensor,  # [n, D] or [n, 1] (broadcast over D)
    m: int,
) -> Tensor:  # sparse COO [n, m]
    """The sparse matrix of Σ_d weight[i, d] · x[index[i, d]] (for fast training backward passes)."""
    n, D = index.shape
    w = weight.expand(n, D)
    rows = torch.arange(n)[:, None].expand(n, D)
    keep = index < m
    return torch.sparse_coo_tensor(torch.stack([rows[keep], index[keep]]), w[keep], (n, m), check_invariants=True).coalesce()


def sparse_apply(
    A: Tensor,  # sparse [n, m]
    h: Tensor,  # [B, m, C]
) -> Tensor:  # [B, n, C]
    """A @ h for every batch element."""
    B, m, C = h.shape
    out = torch.sparse.mm(A, h.permute(1, 0, 2).reshape(m, B * C))
    return out.reshape(-1, B, C).permute(1, 0, 2)


# ----------------------------------------------------------------------------- the networks
class _GraphBlock(nn.Module):
    """h + ELU(W_self h + W_nb mean_neighbours(h) + b), b per node (structure-aware) or shared."""

    def __init__(self, n: int, width: int, per_node_bias: bool):
        super().__init__()
        self.self_lin = nn.Linear(width, width)
        self.nb_lin = nn.Linear(width, width, bias=False)
        self.node_bias = nn.Parameter(torch.zeros(n, width)) if per_node_bias else None

    def forward(self, h: Tensor, mean_nb: Callable[[Tensor], Tensor]) -> Tensor:
        z = self.self_lin(h) + self.nb_lin(mean_nb(h))
        return h + F.elu(z if self.node_bias is None else z + self.node_bias)


class MotionDeformerNet(nn.Module):
    """EGNet + DeltaNet + the character function: θ windows [B, 3, 54] -> posed vertices and deformations."""

    def __init__(self, char: Character, cfg: MotionDeformerConfig | None = None,
                 feature_mean: Tensor | None = None, feature_std: Tensor | None = None):
        super().__init__()
        self.cfg = cfg = cfg or MotionDeformerConfig()
        self.char = char
        N, V = char.num_nodes, char.num_vertices
        self.register_buffer("feature_index", torch.as_tensor(node_feature_index(char, cfg.hops)))
        self.register_buffer("feature_mean", torch.zeros(NUM_FEATURES) if feature_mean is None else feature_mean.float())
        self.register_buffer("feature_std", torch.ones(NUM_FEATURES) if feature_std is None else feature_std.float())
        gi, gw = neighbour_table(char.graph_edges.numpy(), N)
        vi, vw = neighbour_table(mesh_edges(char.template.faces.numpy()), V)  # 1-ring of the template
        self.register_buffer("node_nb", torch.as_tensor(gi))
        self.register_buffer("node_inv_deg", torch.as_tensor(gw))
        self.register_buffer("vert_nb", torch.as_tensor(vi))
        self.register_buffer("vert_inv_deg", torch.as_tensor(vw))
        # training runs the same sums as sparse products (their backward is far cheaper than a gather's)
        self._sparse = {
            "node_nb": gather_matrix(self.node_nb, self.node_inv_deg, N),
            "vert_nb": gather_matrix(self.vert_nb, self.vert_inv_deg, V),
            "vert_nodes": gather_matrix(char.vertex_nodes, char.vertex_node_weights.float(), N),
        }
        rest = char.template.vertices.float()
        self.register_buffer("rest_centred", (rest - rest.mean(0)) / (rest - rest.mean(0)).abs().max())
        K = self.feature_index.shape[1]
        # EGNet
        self.node_w = nn.Parameter(torch.randn(N, K, cfg.node_in) * (1.0 / K) ** 0.5)
        self.node_b = nn.Parameter(torch.zeros(N, cfg.node_in))
        self.node_up = nn.Linear(cfg.node_in, cfg.node_hidden)
        self.node_blocks = nn.ModuleList(_GraphBlock(N, cfg.node_hidden, True) for _ in range(cfg.node_layers))
        self.node_head = nn.Linear(cfg.node_hidden, 6)
        # DeltaNet
        self.node_to_vert = nn.Linear(cfg.node_hidden, cfg.vertex_hidden)
        self.vert_in = nn.Linear(6, cfg.vertex_hidden, bias=False)
        self.vert_bias = nn.Parameter(torch.zeros(V, cfg.vertex_hidden))
        self.vert_blocks = nn.ModuleList(_GraphBlock(V, cfg.vertex_hidden, False) for _ in range(cfg.vertex_layers))
        self.vert_head = nn.Linear(cfg.vertex_hidden, 3)
        self.zero_heads()

    def zero_heads(self) -> None:
        """Zero the output heads: the deformation is the identity and M is plain LBS."""
        for head in (self.node_head, self.vert_head):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    def aggregate(self, name: str, h: Tensor) -> Tensor:
        """Neighbour mean (``node_nb``, ``vert_nb``) or node-to-vertex blend (``vert_nodes``) of h [B, m, C]."""
        if torch.onnx.is_in_onnx_export() or not torch.is_grad_enabled():
            if name == "vert_nodes":
                w = self.char.vertex_node_weights.to(h)
                return (h[:, self.char.vertex_nodes] * w[None, :, :, None]).sum(dim=2)
            return neighbour_mean(h, getattr(self, name), getattr(self, name.split("_")[0] + "_inv_deg"))
        return sparse_apply(self._sparse[name].to(h), h)

    def graph_deformation(
        self, window: Tensor,  # [B, 3, 54]
    ) -> tuple[Tensor, Tensor, Tensor]:  # rotations [B, N, 3, 3], translations [B, N, 3], node features [B, N, H]
        """F_EG: α^τ, t^τ from the normalised motion."""
        x = (motion_features(window) - self.feature_mean) / self.feature_std
        x = torch.cat([x, torch.zeros_like(x[:, :1])], dim=1)[:, self.feature_index]  # [B, N, K]
        h = F.elu(torch.einsum("bnk,nkc->bnc", x, self.node_w) + self.node_b)
        h = self.node_up(h)
        for block in self.node_blocks:
            h = block(h, lambda x: self.aggregate("node_nb", x))
        out = self.node_head(h)
        R = roma.rotvec_to_rotmat(out[..., :3] * self.cfg.rotation_scale)
        return R, out[..., 3:] * self.cfg.translation_scale, h

    def vertex_offsets(
        self, node_features: Tensor,  # [B, N, H]
        canonical: Tensor,  # [B, V, 3] T(T0, α, t, 0)
    ) -> Tensor:  # [B, V, 3] d^τ
        """F_δ: offsets from the motion (node features blended to vertices) and the graph-deformed template."""
        char = self.char
        hv = self.aggregate("vert_nodes", self.node_to_vert(node_features))
        rest = char.template.vertices.to(canonical)
        disp = (canonical - rest) / self.cfg.translation_scale
        pos = self.rest_centred.expand(canonical.shape[0], -1, -1)
        x = hv + self.vert_in(torch.cat([disp, pos], dim=-1)) + self.vert_bias
        for block in self.vert_blocks:
            x = block(x, lambda y: self.aggregate("vert_nb", y))
        return self.vert_head(x) * self.cfg.offset_scale

    def forward(self, window: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """[B, 3, 54] -> posed vertices [B, V, 3], rotations [B, N, 3, 3], translations [B, N, 3], offsets [B, V, 3]."""
        R, t, h = self.graph_deformation(window)
        canonical = self.char.deform(R, t)
        d = self.vertex_offsets(h, canonical)
        # = char.pose(θ^τ, R, t, d) since T(T0, α, t, d) = T(T0, α, t, 0) + d (tested); T(·) evaluated once
        vertices = self.char.skin(canonical + d, self.char.forward_kinematics(window[:, -1]))
        return vertices, R, t, d

    def metadata(self) -> dict[str, Any]:
        return {"subject": self.char.subject, "config": asdict(self.cfg), "window": WINDOW,
                "num_vertices": self.char.num_vertices, "num_nodes": self.char.num_nodes,
                "inputs": {"theta_window": "[B, 3, 54] θ at τ−2, τ−1, τ"},
                "outputs": {"vertices": "[B, V, 3] posed, world, metres", "rotations": "[B, N, 3, 3]",
                            "translations": "[B, N, 3]", "offsets": "[B, V, 3]"}}


# ----------------------------------------------------------------------------- export and inference
def export_onnx(net: MotionDeformerNet, path: Path, opset: int = 17) -> Path:
    """The network with the character function baked in -> ONNX (dynamic batch), metadata attached."""
    import warnings

    import onnx

    net.eval()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    x = torch.zeros(2, WINDOW, S.NUM_DOF)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (x,), str(path), opset_version=opset, input_names=["theta_window"],
                          output_names=list(OUTPUT_NAMES), dynamo=False,
                          dynamic_axes={"theta_window": {0: "batch"}, **{k: {0: "batch"} for k in OUTPUT_NAMES}})
    model = _small_matmuls_as_reductions(onnx.load(str(path)))
    entry = model.metadata_props.add()
    entry.key, entry.value = META_KEY, json.dumps(net.metadata())
    model.doc_string = "egoavatar MotionDeformer: theta_window [B,3,54] -> " + ", ".join(OUTPUT_NAMES)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _small_matmuls_as_reductions(model):
    """Rewrite batched matrix-vector products [..., m, k] @ [..., k, 1] as Mul + ReduceSum (same values)."""
    # ONNX Runtime runs such MatMuls as one tiny GEMM per batch element (the 3×3 products of the
    # embedded deformation and of skinning: ~20k per frame), several times slower than a reduction
    import onnx
    from onnx import helper

    inferred = onnx.shape_inference.infer_shapes(model)
    shapes = {}
    for vi in [*inferred.graph.value_info, *inferred.graph.input, *inferred.graph.output]:
        dims = vi.type.tensor_type.shape.dim
        shapes[vi.name] = [d.dim_value if d.HasField("dim_value") else None for d in dims]
    for init in model.graph.initializer:
        shapes[init.name] = list(init.dims)
    nodes = []
    for node in model.graph.node:
        a, b = (shapes.get(x) for x in node.input) if node.op_type == "MatMul" else (None, None)
        if a is not None and b is not None and len(a) >= 2 and len(b) >= 3 and b[-1] == 1 and b[-2] is not None \
                and b[-2] <= 4:
            bt, prod = node.output[0] + "_bt", node.output[0] + "_prod"
            axes = node.output[0] + "_axes"
            nodes += [
                helper.make_node("Transpose", [node.input[1]], [bt], perm=[*range(len(b) - 2), len(b) - 1, len(b) - 2]),
                helper.make_node("Mul", [node.input[0], bt], [prod]),
                helper.make_node("Constant", [], [axes], value=helper.make_tensor(axes, onnx.TensorProto.INT64, [1], [-1])),
                helper.make_node("ReduceSum", [prod, axes], list(node.output), keepdims=1),
            ]
        else:
            nodes.append(node)
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    return model


def _reductions_as_matmuls(model):
    """Rewrite ReduceSum over one axis with static trailing dims as MatMul by a constant 0/1 matrix (same values)."""
    # ONNX Runtime's CPU ReduceSum has a fixed cost per call that dominates these small reductions
    # (docs/BENCHMARKS.md, "Figures from code comments"); a MatMul with a 2-D right operand is one GEMM over all rows
    import onnx
    from onnx import helper, numpy_helper

    inferred = onnx.shape_inference.infer_shapes(model)
    shapes = {}
    for vi in [*inferred.graph.value_info, *inferred.graph.input, *inferred.graph.output]:
        shapes[vi.name] = [d.dim_value if d.HasField("dim_value") else None for d in vi.type.tensor_type.shape.dim]
    consts = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    consts.update({n.output[0]: numpy_helper.to_array(n.attribute[0].t) for n in model.graph.node
                   if n.op_type == "Constant" and n.attribute and n.attribute[0].name == "value"})
    nodes, inits = [], []

    def const(name: str, value: np.ndarray) -> str:
        inits.append(numpy_helper.from_array(value, name))
        return name

    for node in model.graph.node:
        shape = shapes.get(node.input[0]) if node.op_type == "ReduceSum" else None
        axes = consts.get(node.input[1]) if shape is not None and len(node.input) > 1 else None
        keep = next((a.i for a in node.attribute if a.name == "keepdims"), 1)
        if not shape or axes is None or axes.size != 1 \
                or any(a.name == "noop_with_empty_axes" and a.i for a in node.attribute):
            nodes.append(node)
            continue
        a = int(axes.reshape(-1)[0]) % len(shape)
        trailing = shape[a + 1:]
        if shape[a] is None or None in trailing:
            nodes.append(node)
            continue
        K, C, out = shape[a], int(np.prod(trailing, dtype=np.int64)), node.output[0]
        x = node.input[0]
        if trailing:  # [..., K, *trailing] -> [..., K·C]
            flat = out + "_flat"
            nodes.append(helper.make_node("Reshape", [x, const(out + "_flat_shape", np.array([0] * a + [K * C]))], [flat]))
            x = flat
        summed = out + "_sum"
        ones = np.tile(np.eye(C, dtype=np.float32), (K, 1))  # [K·C, C]: Σ_k x[k·C + c]
        nodes.append(helper.make_node("MatMul", [x, const(out + "_ones", ones)], [summed]))  # [..., C]
        final = [0] * a + ([1] if keep else []) + list(trailing)
        nodes.append(helper.make_node("Reshape", [summed, const(out + "_shape", np.array(final))], [out]))
    used = {x for n in nodes for x in n.input} | {o.name for o in model.graph.output}  # old axes go
    kept = [i for i in [*model.graph.initializer, *inits] if i.name in used]
    del model.graph.node[:]
    model.graph.node.extend(n for n in nodes if n.op_type != "Constant" or n.output[0] in used)
    del model.graph.initializer[:]
    model.graph.initializer.extend(kept)
    return model


@numba.njit(cache=True, nogil=True)
def _deform_points(template, nodes, vertex_nodes, vertex_node_weights, R, t, out):
    """``embedded_deformation`` without offsets for one frame: q_i = Σ_k w_ik (R_k (p_i − g_k) + g_k + t_k) -> out [V, 3]."""
    V, K = vertex_nodes.shape
    for v in range(V):
        for i in range(3):
            acc = 0.0
            for k in range(K):
                n = vertex_nodes[v, k]
                loc = nodes[n, i] + t[n, i]
                for j in range(3):
                    loc += R[n, i, j] * (template[v, j] - nodes[n, j])
                acc += vertex_node_weights[v, k] * loc
            out[v, i] = acc


@numba.njit(cache=True, nogil=True)
def _skin_points(points, skin_joint, skin_weight, Rj, tj, out):
    """``linear_blend_skinning`` for one frame with each vertex's nonzero weights: v_i = Σ_k w_ik (R_k q_i + t_k)."""
    V, K = skin_joint.shape
    for v in range(V):
        for i in range(3):
            acc = 0.0
            for k in range(K):
                w = skin_weight[v, k]
                if w == 0.0:
                    continue
                j = skin_joint[v, k]
                acc += w * (Rj[j, i, 0] * points[v, 0] + Rj[j, i, 1] * points[v, 1] + Rj[j, i, 2] * points[v, 2]
                            + tj[j, i])
            out[v, i] = acc


@numba.njit(cache=True, nogil=True)
def _gather_sum(x, index, weight, out):
    """out[i] = Σ_d weight[i, d] · x[index[i, d]] over the rows of x [M, C]; index entries ≥ M are padding."""
    n, D = index.shape
    M, C = x.shape
    for i in range(n):
        for c in range(C):
            out[i, c] = 0.0
        for d in range(D):
            j = index[i, d]
            if j >= M:
                continue
            w = weight[i, d]
            for c in range(C):
                out[i, c] += w * x[j, c]


@numba.njit(cache=True, nogil=True)
def _add_elu(x, z):
    """x += ELU(z) in place, for [n, C] float32 arrays (one pass: numpy's where/expm1/minimum made three
    temporaries of DeltaNet's [V, 16] features per block)."""
    n, C = x.shape
    for i in range(n):
        for c in range(C):
            v = z[i, c]
            x[i, c] += v if v > 0.0 else math.expm1(v)


class _SplitGraph:
    """The exported graph as EGNet in ONNX Runtime and the rest (embedded deformation, DeltaNet, forward kinematics,
    skinning) in numpy and numba, with DeltaNet's parameters read from the same graph.

    ONNX Runtime runs DeltaNet's neighbour means (gathers of [V, 15, 16]) and the character function's thousands of
    small nodes several times slower than these loops over the vertices; the values are the same sums (parity with
    the whole graph checked on load)."""

    def __init__(self, model, char: Character, options):
        import onnx
        import onnxruntime as ort
        from onnx import numpy_helper

        graph = model.graph
        by_name = {n.name: n for n in graph.node}
        made = {o: n for n in graph.node for o in n.output}
        features = by_name["/node_to_vert/MatMul"].input[0]
        x = by_name["/vert_in/MatMul"].input[0]  # Concat(disp, pos) <- disp = (canonical − rest) / scale
        for op in ("Concat", "Div", "Sub"):
            node = made[x]
            if node.op_type != op:
                raise KeyError(f"expected {op} before DeltaNet's input, found {node.op_type}")
            x = node.input[0]
        extract = onnx.utils.Extractor(onnx.shape_inference.infer_shapes(model))
        egnet = extract.extract_model(["theta_window"], ["rotations", "translations", features])
        self.egnet = ort.InferenceSession(egnet.SerializeToString(), options, providers=["CPUExecutionProvider"])
        # DeltaNet's parameters by module name: a Linear exports as "/<module>/MatMul" (weight, transposed) and
        # the initialiser "<module>.bias"
        init = {i.name: numpy_helper.to_array(i) for i in graph.initializer}

        def linear(module: str) -> tuple[np.ndarray, np.ndarray | None]:
            W = init[by_name[f"/{module}/MatMul"].input[1]]
            return np.ascontiguousarray(W, np.float32), init.get(module.replace("/", ".") + ".bias")

        cfg = json.loads(next(e.value for e in model.metadata_props if e.key == META_KEY))["config"]
        self.translation_scale, self.offset_scale = float(cfg["translation_scale"]), float(cfg["offset_scale"])
        self.node_to_vert, self.vert_in, self.vert_head = linear("node_to_vert"), linear("vert_in"), linear("vert_head")
        self.vert_blocks = [(linear(f"vert_blocks.{i}/self_lin"), linear(f"vert_blocks.{i}/nb_lin"))
                            for i in range(int(cfg["vertex_layers"]))]
        self.vert_bias, self.rest_centred = init["vert_bias"], init["rest_centred"]
        self.vert_nb = init["vert_nb"].astype(np.int64)
        self.vert_nb_w = np.ascontiguousarray(np.broadcast_to(init["vert_inv_deg"], self.vert_nb.shape), np.float32)
        self.rig = Rig.from_character(char)
        self.template = char.template.vertices.double().numpy().copy()
        self.nodes = char.graph_nodes.double().numpy().copy()
        self.vertex_nodes = char.vertex_nodes.numpy().astype(np.int64).copy()
        self.vertex_node_weights = char.vertex_node_weights.double().numpy().copy()
        self.vertex_node_weights32 = self.vertex_node_weights.astype(np.float32)
        dense = char.skin_weights_dense().double().numpy()
        K = int((dense > 0).sum(1).max())
        self.skin_joint = np.ascontiguousarray(np.argsort(-dense, axis=1)[:, :K])
        self.skin_weight = np.ascontiguousarray(np.take_along_axis(dense, self.skin_joint, 1))

    def _offsets(self, h: np.ndarray, canonical: np.ndarray) -> np.ndarray:  # [N, H], [V, 3] -> d [V, 3]
        """DeltaNet (``MotionDeformerNet.vertex_offsets``): node features blended to the vertices, plus the
        graph-deformed template's displacement and rest position, through the vertex graph blocks."""
        W, b = self.node_to_vert
        hn = h @ W + b
        hv = np.empty((len(canonical), hn.shape[1]), np.float32)
        _gather_sum(hn, self.vertex_nodes, self.vertex_node_weights32, hv)
        disp = ((canonical - self.template) / self.translation_scale).astype(np.float32)
        x = hv + np.concatenate([disp, self.rest_centred], 1) @ self.vert_in[0] + self.vert_bias
        nb = np.empty_like(x)
        for (Ws, bs), (Wn, _) in self.vert_blocks:
            _gather_sum(x, self.vert_nb, self.vert_nb_w, nb)
            _add_elu(x, x @ Ws + bs + nb @ Wn)
        W, b = self.vert_head
        return (x @ W + b) * np.float32(self.offset_scale)

    def __call__(self, w: np.ndarray) -> list[np.ndarray]:  # [B, 3, 54] -> OUTPUT_NAMES' arrays
        R, t, h = self.egnet.run(None, {"theta_window": w})
        B, V = len(w), len(self.template)
        canonical = np.empty((B, V, 3))
        for b in range(B):
            _deform_points(self.template, self.nodes, self.vertex_nodes, self.vertex_node_weights,
                           R[b].astype(np.float64), t[b].astype(np.float64), canonical[b])
        d = np.stack([self._offsets(h[b], canonical[b]) for b in range(B)])
        Rj, tj = skinning_transforms(self.rig, w[:, -1])
        posed = np.empty((B, V, 3))
        q = canonical + d
        for b in range(B):
            _skin_points(q[b], self.skin_joint, self.skin_weight, Rj[b], tj[b], posed[b])
        return [posed.astype(np.float32), R, t, d]


class MotionDeformer:
    """ONNX Runtime inference of an exported MotionDeformer (stateless; see ``session`` for streaming).

    On load, the graph's ReduceSums become MatMuls (``_reductions_as_matmuls``, an ONNX Runtime CPU
    cost, so bundles exported earlier get it too), and a second session with the batch fixed at 1
    serves single windows (streaming): its shape computations fold into constants."""

    def __init__(self, path: str | Path, threads: int = 1, character: Character | None = None):
        import onnx
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise ArtifactError(f"MotionDeformer model {path} does not exist")
        try:
            model = _reductions_as_matmuls(onnx.load(str(path)))
            graph = model.SerializeToString()
            self._ort = ort.InferenceSession(graph, self._options(threads), providers=["CPUExecutionProvider"])
            self._ort1 = ort.InferenceSession(graph, self._options(threads, batch=1), providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnx and onnxruntime raise their own exception types
            raise ArtifactError(f"cannot load MotionDeformer model {path}: {exc}") from None
        meta = next((e.value for e in model.metadata_props if e.key == META_KEY), None)
        self.meta = json.loads(meta) if meta else {}
        # with the avatar's character: the networks in ONNX Runtime, the character function in numba (same values)
        self._split: _SplitGraph | None = None
        if character is not None:
            self._split = self._checked_split(model, character, threads)

    def _checked_split(self, model, character: Character, threads: int) -> _SplitGraph | None:
        """The split graph if this export has its cut points and it reproduces the whole graph, else None."""
        import logging

        try:
            split = _SplitGraph(model, character, self._options(threads))
        except Exception as exc:  # an export without the cut points (or another character): the whole graph
            logging.getLogger(__name__).warning("MotionDeformer: running the whole graph (%s)", exc)
            return None
        rng = np.random.default_rng(0)
        w = (rng.standard_normal((2, WINDOW, S.NUM_DOF)) * 0.3).astype(np.float32)
        whole = self._ort.run(list(OUTPUT_NAMES), {"theta_window": w})
        err = max(float(np.abs(a - b).max()) for a, b in zip(whole, split(w), strict=True))
        if not err < 1e-4:
            logging.getLogger(__name__).warning("MotionDeformer: split graph differs by %.2g; running the whole "
                                                "graph", err)
            return None
        return split

    @staticmethod
    def _options(threads: int, batch: int | None = None):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        if batch is not None:
            opts.add_free_dimension_override_by_name("batch", batch)
        return opts

    @classmethod
    def from_bundle(cls, bundle, threads: int = 1, character: Character | None = None) -> MotionDeformer:
        """The ``motion_deformer`` component of an AvatarBundle, run as the split graph with its character
        (``character``: the bundle's, when the caller has loaded it already)."""
        return cls(bundle.path("motion_deformer"), threads, character or bundle.character())

    def __call__(self, window: np.ndarray) -> dict[str, np.ndarray]:
        """[B, 3, 54] or [3, 54] -> {"vertices": [B, V, 3], "rotations", "translations", "offsets"}."""
        w = np.asarray(window, dtype=np.float32)
        if w.ndim == 2:
            w = w[None]
        if w.ndim != 3 or w.shape[1:] != (WINDOW, S.NUM_DOF) or not np.isfinite(w).all():
            raise InvalidInputError(f"theta window must be finite [B, 3, 54], got {w.shape}")
        if self._split is not None:
            out = self._split(w)
        else:
            out = (self._ort1 if len(w) == 1 else self._ort).run(list(OUTPUT_NAMES), {"theta_window": w})
        return dict(zip(OUTPUT_NAMES, out, strict=True))

    def clip(self, theta: np.ndarray, batch: int = 64) -> np.ndarray:
        """A whole clip θ [T, 54] -> posed vertices [T, V, 3] (causal windows)."""
        windows = motion_windows(torch.as_tensor(np.asarray(theta, dtype=np.float32))).numpy()
        return np.concatenate([self(windows[i:i + batch])["vertices"] for i in range(0, len(windows), batch)])

    def session(self) -> MotionDeformerSession:
        """A streaming session (θ history) for one user."""
        return MotionDeformerSession(self)


class MotionDeformerSession:
    """Streaming: keeps θ of the two previous frames of one user."""

    def __init__(self, model: MotionDeformer):
        self.model = model
        self.history: list[np.ndarray] = []

    def step(self, theta: np.ndarray) -> np.ndarray:
        """θ^τ [54] -> posed vertices [V, 3]."""
        th = np.asarray(theta, dtype=np.float32).reshape(-1)
        if th.shape != (S.NUM_DOF,):
            raise InvalidInputError(f"theta must be [54], got {th.shape}")
        self.history = ([*self.history, th] if self.history else [th] * WINDOW)[-WINDOW:]
        return self.model(np.stack(self.history))["vertices"][0]
