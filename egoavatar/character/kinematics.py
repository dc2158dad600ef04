"""Forward kinematics J(θ), embedded deformation T(·) and linear blend skinning W(·): pure functions.

Conventions: metres and radians; 4×4 rigid transforms act on column vectors; a joint's *skinning
transform* maps rest-pose world points to posed world points (G_posed · G_rest⁻¹). Every function
is batched over a leading B, differentiable, and device/dtype agnostic.
"""

from __future__ import annotations

import roma
import torch
from torch import Tensor


def rigid(R: Tensor, t: Tensor) -> Tensor:
    """[..., 3, 3], [..., 3] -> [..., 4, 4]"""
    top = torch.cat([R, t.unsqueeze(-1)], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def transform_points(T: Tensor, p: Tensor) -> Tensor:
    """T [..., 4, 4], p [..., 3] -> [..., 3]"""
    return (T[..., :3, :3] @ p.unsqueeze(-1)).squeeze(-1) + T[..., :3, 3]


def local_joint_rotations(
    theta: Tensor,  # [B, 54]
    joint_frames: Tensor,  # [J, 3, 3] rest bone frames (columns: bone x, y, z in world)
    dof_slots: Tensor,  # [J, 3] long, index into θ or -1
    dof_axes: Tensor,  # [J, 3] long, 0..2 bone-frame axis of each slot
) -> Tensor:  # [B, J, 3, 3] rotation of each joint about its head, in world axes at rest
    """Each joint's rotation: the product of its DoF rotations about its rest bone-frame axes."""
    B, J = theta.shape[0], joint_frames.shape[0]
    valid = dof_slots >= 0
    angles = torch.where(valid, theta[:, dof_slots.clamp(min=0)], torch.zeros((), dtype=theta.dtype))
    axes = joint_frames.transpose(-1, -2)[torch.arange(J)[:, None], dof_axes]  # [J, 3, 3] world axis per slot
    rotvecs = axes.unsqueeze(0) * angles.unsqueeze(-1)  # [B, J, 3, 3]
    mats = roma.rotvec_to_rotmat(rotvecs.reshape(-1, 3)).reshape(B, J, 3, 3, 3)
    return mats[:, :, 0] @ mats[:, :, 1] @ mats[:, :, 2]


def forward_kinematics(
    theta: Tensor,  # [B, 54]
    joint_parents: list[int],  # [J], parent index < own index, -1 for the root
    joint_centers: Tensor,  # [J, 3] rest-pose joint positions
    joint_frames: Tensor,  # [J, 3, 3]
    dof_slots: Tensor,  # [J, 3]
    dof_axes: Tensor,  # [J, 3]
) -> Tensor:  # [B, J, 4, 4] skinning transforms
    """J(θ): per-joint skinning transforms; the root rotates about its rest centre, then translates."""
    R = local_joint_rotations(theta, joint_frames, dof_slots, dof_axes)
    R_root = roma.rotvec_to_rotmat(theta[:, 3:6])
    c = joint_centers.to(theta.dtype)
    out: list[Tensor] = []
    for j, parent in enumerate(joint_parents):
        if parent < 0:
            local = rigid(R_root, c[j] + theta[:, 0:3] - (R_root @ c[j]))
            out.append(local)
        else:
            Rj = R[:, j]
            local = rigid(Rj, c[j] - (Rj @ c[j]))
            out.append(out[parent] @ local)
    return torch.stack(out, dim=1)


def posed_points(
    transforms: Tensor,  # [B, J, 4, 4]
    rest_points: Tensor,  # [K, 3]
    point_joint: Tensor,  # [K] long, the joint each point is rigidly attached to
) -> Tensor:  # [B, K, 3]
    """Points rigidly attached to joints (keypoints, bone heads) in the posed skeleton."""
    return transform_points(transforms[:, point_joint], rest_points.to(transforms.dtype))


def embedded_deformation(
    template: Tensor,  # [V, 3] T0 vertices p_i
    nodes: Tensor,  # [N, 3] graph node positions g_k
    vertex_nodes: Tensor,  # [V, K] long, the nodes N(i) of each vertex
    vertex_node_weights: Tensor,  # [V, K] w_ik, rows sum to 1
    rotations: Tensor,  # [B, N, 3, 3] α, R(a_k)
    translations: Tensor,  # [B, N, 3] t_k
    offsets: Tensor | None = None,  # [B, V, 3] d_i
) -> Tensor:  # [B, V, 3] q_i
    """T(T0, α, t, d): q_i = d_i + Σ_k w_ik (R(a_k)(p_i − g_k) + g_k + t_k)   (supp. eq. for q_i)."""
    p = template.to(rotations.dtype)
    g = nodes.to(rotations.dtype)[vertex_nodes]  # [V, K, 3]
    Rk = rotations[:, vertex_nodes]  # [B, V, K, 3, 3]
    local = (Rk @ (p[:, None, :] - g).unsqueeze(-1)).squeeze(-1) + g + translations[:, vertex_nodes]
    q = (vertex_node_weights.to(rotations.dtype).unsqueeze(-1) * local).sum(dim=2)
    return q if offsets is None else q + offsets


def linear_blend_skinning(
    points: Tensor,  # [B, V, 3] canonical (deformed) vertices q_i
    skin_weights: Tensor,  # [V, J] dense 𝒲, rows sum to 1
    transforms: Tensor,  # [B, J, 4, 4] skinning transforms J(θ)
) -> Tensor:  # [B, V, 3] posed vertices v_i
    """W(q, J(θ), 𝒲): v_i = Σ_k w_ik (R_k q_i + t_k); the global z sits inside the root transform."""
    blended = torch.einsum("vj,bjrc->bvrc", skin_weights.to(transforms.dtype), transforms[:, :, :3, :])
    return (blended[..., :3] @ points.unsqueeze(-1)).squeeze(-1) + blended[..., 3]


def identity_deformation(batch: int, num_nodes: int, dtype: torch.dtype, device: torch.device | str):
    """-> (rotations [B, N, 3, 3], translations [B, N, 3]) leaving the template unchanged."""
    R = torch.eye(3, dtype=dtype, device=device).expand(batch, num_nodes, 3, 3).clone()
    return R, torch.zeros(batch, num_nodes, 3, dtype=dtype, device=device)


def clamp_to_limits(theta: Tensor, theta_min: Tensor, theta_max: Tensor) -> Tensor:
    """θ [..., 54] clamped into [θmin, θmax] (the hard counterpart of E_DoFLimit)."""
    return torch.maximum(torch.minimum(theta, theta_max.to(theta)), theta_min.to(theta))
