"""Helpers to pose anny itself with a θ of ours (tests only)."""

from __future__ import annotations

import numpy as np
import torch

from egoavatar.character.build import ANNY_TO_WORLD, anny_rest
from egoavatar.character.kinematics import rigid


def anny_posed_bone_heads(model, char, theta: torch.Tensor) -> torch.Tensor:
    """θ [B, 54] -> anny's own posed bone heads [B, nbones, 3] in our world frame.

    Our per-joint skinning transforms are turned into anny 'local-bone' deltas, one per bone and
    independently (D_c = P_c⁻¹ T'_parent⁻¹ T'_c P_c); anny's kinematic chain then composes them."""
    rest = anny_rest(model, char.meta["phenotype"])
    P = torch.tensor(rest["bone_poses"])  # [nb, 4, 4] anny frame
    Phi = rigid(torch.tensor(ANNY_TO_WORLD), torch.tensor(char.meta["anny_to_world_shift"]))
    T = char.forward_kinematics(theta.double())  # [B, J, 4, 4] world
    Tp = torch.linalg.inv(Phi) @ T @ Phi  # anny-frame skinning transforms
    bj = char.bone_joint
    parents = torch.tensor([max(int(p), 0) for p in model.bone_parents])
    Tc = Tp[:, bj]
    Tpar = Tp[:, bj[parents]]
    D = torch.linalg.inv(P) @ torch.linalg.inv(Tpar) @ Tc @ P
    D[:, 0] = Tc[:, 0] @ P[0]  # the root's delta is its world pose
    with torch.no_grad():
        out = model(pose_parameters=D.to(model.dtype), phenotype_kwargs=char.meta["phenotype"],
                    return_bone_ends=True)
    heads = out["bone_heads"].double()
    return heads @ torch.tensor(ANNY_TO_WORLD).T + torch.tensor(char.meta["anny_to_world_shift"])


def random_theta(char, batch: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = char.theta_min.double(), char.theta_max.double()
    lo = torch.where(lo < -3.2, torch.full_like(lo, -1.0), lo)
    hi = torch.where(hi > 3.2, torch.full_like(hi, 1.0), hi)
    u = torch.rand(batch, lo.shape[0], generator=g, dtype=torch.float64)
    return lo + (hi - lo) * u


__all__ = ["anny_posed_bone_heads", "np", "random_theta"]
