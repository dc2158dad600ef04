"""The IKSolver's kinematics: the 25 keypoints of θ and their analytic Jacobian (revolute DoFs: ω × (p − c); the
root's rotation vector through the SO(3) left Jacobian), float64, batched, in numba."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from egoavatar.character import skeleton as S
from egoavatar.character.model import Character


@dataclass
class Rig:
    """The skeleton as the IK's kernels read it (float64 / int64 arrays of the character)."""

    parents: np.ndarray  # [J]
    centers: np.ndarray  # [J, 3]
    axes: np.ndarray  # [J, 3, 3] world axis (rest) of each DoF slot
    slots: np.ndarray  # [J, 3] θ index or -1
    kp_rest: np.ndarray  # [K, 3]
    kp_joint: np.ndarray  # [K]
    dof_affects: np.ndarray  # [54, K] bool: DoF d moves keypoint k
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def from_character(cls, char: Character) -> Rig:
        frames = char.joint_frames.double().numpy()
        slots = S.joint_dof_slots()
        ax = S.joint_dof_axes()
        J = S.NUM_JOINTS
        axes = np.stack([frames[j][:, ax[j]].T for j in range(J)])  # [J, 3 slots, 3]
        parents = char.joint_parents.numpy()
        anc = np.zeros((J, J), dtype=bool)
        for j in range(J):
            a = j
            while a >= 0:
                anc[a, j] = True
                a = parents[a]
        dof_joint = np.zeros(S.NUM_DOF, dtype=np.int64)
        for j in range(J):
            for s in range(3):
                if slots[j, s] >= 0:
                    dof_joint[slots[j, s]] = j
        kp_joint = char.keypoint_joint.numpy().astype(np.int64)
        affects = anc[dof_joint][:, kp_joint]
        affects[:6] = True
        return cls(parents.astype(np.int64), char.joint_centers.double().numpy().copy(), np.ascontiguousarray(axes),
                   slots.astype(np.int64), char.keypoint_rest.double().numpy().copy(), kp_joint,
                   np.ascontiguousarray(affects), char.theta_min.double().numpy(), char.theta_max.double().numpy())


def _skew(v: np.ndarray) -> np.ndarray:
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1), np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


@numba.njit(cache=True, fastmath=False, nogil=True)
def _rot(a0, a1, a2, angle, out):
    """Rodrigues: unit axis (a0, a1, a2), angle -> out [3, 3]."""
    s, c = math.sin(angle), math.cos(angle)
    t = 1.0 - c
    out[0, 0] = c + t * a0 * a0
    out[0, 1] = t * a0 * a1 - s * a2
    out[0, 2] = t * a0 * a2 + s * a1
    out[1, 0] = t * a0 * a1 + s * a2
    out[1, 1] = c + t * a1 * a1
    out[1, 2] = t * a1 * a2 - s * a0
    out[2, 0] = t * a0 * a2 - s * a1
    out[2, 1] = t * a1 * a2 + s * a0
    out[2, 2] = c + t * a2 * a2


@numba.njit(cache=True, nogil=True)
def _chain(theta, b, parents, centers, axes, slots, Rw, tw, dax, dcen, Rs, Rl, tmp):
    """Frame b's forward kinematics: each joint's world rotation Rw [J, 3, 3] and translation tw [J, 3] (the skinning
    transform: posed = Rw · rest + tw), and each DoF's world axis dax and centre dcen [54, 3] (for the Jacobian)."""
    J = parents.shape[0]
    # root: rotation vector about the root centre, then translation
    r0, r1, r2 = theta[b, 3], theta[b, 4], theta[b, 5]
    th = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    if th < 1e-12:
        _rot(1.0, 0.0, 0.0, 0.0, Rs)
    else:
        _rot(r0 / th, r1 / th, r2 / th, th, Rs)
    Rw[0] = Rs
    for i in range(3):
        tw[0, i] = centers[0, i] + theta[b, i]
        for k in range(3):
            tw[0, i] -= Rs[i, k] * centers[0, k]
    for j in range(1, J):
        p = parents[j]
        # posed centre of joint j and the chain of its slot rotations
        pc = np.zeros(3)
        for i in range(3):
            pc[i] = tw[p, i]
            for k in range(3):
                pc[i] += Rw[p, i, k] * centers[j, k]
        for i in range(3):
            for k in range(3):
                Rl[i, k] = Rw[p, i, k]
        for s in range(3):
            d = slots[j, s]
            if d < 0:
                continue
            a0, a1, a2 = axes[j, s, 0], axes[j, s, 1], axes[j, s, 2]
            for i in range(3):
                dax[d, i] = Rl[i, 0] * a0 + Rl[i, 1] * a1 + Rl[i, 2] * a2
                dcen[d, i] = pc[i]
            _rot(a0, a1, a2, theta[b, d], Rs)
            for i in range(3):
                for k in range(3):
                    acc = 0.0
                    for m in range(3):
                        acc += Rl[i, m] * Rs[m, k]
                    tmp[i, k] = acc
            for i in range(3):
                for k in range(3):
                    Rl[i, k] = tmp[i, k]
        Rw[j] = Rl
        for i in range(3):
            tw[j, i] = pc[i]
            for k in range(3):
                tw[j, i] -= Rl[i, k] * centers[j, k]


@numba.njit(cache=True, nogil=True)
def _fk_jac(theta, parents, centers, axes, slots, kp_rest, kp_joint, dof_affects, need_jac):
    B = theta.shape[0]
    J = parents.shape[0]
    K = kp_rest.shape[0]
    D = theta.shape[1]
    kp = np.zeros((B, K, 3))
    jac = np.zeros((B, K, 3, D))
    Rw = np.zeros((J, 3, 3))
    tw = np.zeros((J, 3))
    dax = np.zeros((D, 3))
    dcen = np.zeros((D, 3))
    Rs = np.zeros((3, 3))
    Rl = np.zeros((3, 3))
    tmp = np.zeros((3, 3))
    for b in range(B):
        _chain(theta, b, parents, centers, axes, slots, Rw, tw, dax, dcen, Rs, Rl, tmp)
        r0, r1, r2 = theta[b, 3], theta[b, 4], theta[b, 5]
        th = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        croot = np.zeros(3)
        for i in range(3):
            croot[i] = centers[0, i] + theta[b, i]
        # left Jacobian of SO(3) at the root rotation vector
        Jl = np.eye(3)
        if th > 1e-8:
            a = (1.0 - math.cos(th)) / (th * th)
            c = (th - math.sin(th)) / (th * th * th)
        else:
            a, c = 0.5, 1.0 / 6.0
        Kx = np.array([[0.0, -r2, r1], [r2, 0.0, -r0], [-r1, r0, 0.0]])
        Jl = Jl + a * Kx + c * (Kx @ Kx)
        for q in range(K):
            j = kp_joint[q]
            for i in range(3):
                v = tw[j, i]
                for k in range(3):
                    v += Rw[j, i, k] * kp_rest[q, k]
                kp[b, q, i] = v
            if not need_jac:
                continue
            for i in range(3):
                jac[b, q, i, i] = 1.0
            ax_, ay_, az_ = kp[b, q, 0] - croot[0], kp[b, q, 1] - croot[1], kp[b, q, 2] - croot[2]
            for col in range(3):
                w0, w1, w2 = Jl[0, col], Jl[1, col], Jl[2, col]
                jac[b, q, 0, 3 + col] = w1 * az_ - w2 * ay_
                jac[b, q, 1, 3 + col] = w2 * ax_ - w0 * az_
                jac[b, q, 2, 3 + col] = w0 * ay_ - w1 * ax_
            for d in range(6, D):
                if not dof_affects[d, q]:
                    continue
                rx = kp[b, q, 0] - dcen[d, 0]
                ry = kp[b, q, 1] - dcen[d, 1]
                rz = kp[b, q, 2] - dcen[d, 2]
                jac[b, q, 0, d] = dax[d, 1] * rz - dax[d, 2] * ry
                jac[b, q, 1, d] = dax[d, 2] * rx - dax[d, 0] * rz
                jac[b, q, 2, d] = dax[d, 0] * ry - dax[d, 1] * rx
    return kp, jac


def keypoints_and_jacobian(rig: Rig, theta: np.ndarray, need_jacobian: bool = True):
    """θ [B, 54] -> (keypoints [B, K, 3], ∂keypoints/∂θ [B, K, 3, 54] or None)."""
    kp, jac = _fk_jac(np.ascontiguousarray(theta, dtype=np.float64), rig.parents, rig.centers, rig.axes, rig.slots,
                      rig.kp_rest, rig.kp_joint, rig.dof_affects, need_jacobian)
    return kp, (jac if need_jacobian else None)


@numba.njit(cache=True, nogil=True)
def _fk_transforms(theta, parents, centers, axes, slots):
    B, J, D = theta.shape[0], parents.shape[0], theta.shape[1]
    R = np.zeros((B, J, 3, 3))
    t = np.zeros((B, J, 3))
    dax, dcen = np.zeros((D, 3)), np.zeros((D, 3))
    Rs, Rl, tmp = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3))
    for b in range(B):
        _chain(theta, b, parents, centers, axes, slots, R[b], t[b], dax, dcen, Rs, Rl, tmp)
    return R, t


def skinning_transforms(rig: Rig, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """θ [B, 54] -> the joints' skinning transforms as rotations [B, J, 3, 3] and translations [B, J, 3] (float64;
    ``Character.forward_kinematics`` in numba)."""
    return _fk_transforms(np.ascontiguousarray(theta, dtype=np.float64), rig.parents, rig.centers, rig.axes, rig.slots)
