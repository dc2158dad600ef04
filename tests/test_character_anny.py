"""Our FK and skinning against anny's own, for random poses within the DoF limits."""

from __future__ import annotations

import pytest
import torch
from anny_reference import anny_posed_bone_heads, random_theta

pytestmark = pytest.mark.anny


def test_fk_matches_anny_bone_heads(s1, anny_model):
    theta = random_theta(s1, 6, seed=0)
    ours = s1.bone_heads(theta)
    theirs = anny_posed_bone_heads(anny_model, s1, theta)
    err = (ours - theirs).norm(dim=-1)
    assert float(err.max()) < 1e-4, float(err.max())
    # the poses are not trivial: bones really moved
    assert float((ours - s1.bone_rest_heads.double()).norm(dim=-1).max()) > 0.3


def test_body_skinning_matches_anny_vertices(s1, anny_model):
    from egoavatar.character.build import ANNY_TO_WORLD
    from egoavatar.character.kinematics import rigid

    theta = random_theta(s1, 2, seed=1)
    import anny_reference as ar

    rest = ar.anny_rest(anny_model, s1.meta["phenotype"])
    P = torch.tensor(rest["bone_poses"])
    Phi = rigid(torch.tensor(ANNY_TO_WORLD), torch.tensor(s1.meta["anny_to_world_shift"]))
    T = torch.linalg.inv(Phi) @ s1.forward_kinematics(theta) @ Phi
    bj = s1.bone_joint
    parents = torch.tensor([max(int(p), 0) for p in anny_model.bone_parents])
    D = torch.linalg.inv(P) @ torch.linalg.inv(T[:, bj[parents]]) @ T[:, bj] @ P
    D[:, 0] = T[:, bj[0]] @ P[0]
    with torch.no_grad():
        out = anny_model(pose_parameters=D, phenotype_kwargs=s1.meta["phenotype"])
    theirs = out["vertices"].double() @ torch.tensor(ANNY_TO_WORLD).T + torch.tensor(s1.meta["anny_to_world_shift"])
    # the committed body reorders faces but keeps anny's vertex order
    ours = s1.pose_body(theta.float()).double()
    err = (ours - theirs).norm(dim=-1)
    # float32 storage of the rest body and sparse top-8 weights bound the error
    assert float(err.max()) < 2e-3, float(err.max())
    assert float(err.mean()) < 2e-4, float(err.mean())
