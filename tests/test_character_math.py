"""The character function's math: FK, ED, LBS and their gradients (float64, small cases)."""

from __future__ import annotations

import torch
from anny_reference import random_theta

from egoavatar.character import kinematics as K
from egoavatar.character import skeleton as S


def test_zero_pose_reproduces_rest_mesh(s1):
    v = s1.pose(torch.zeros(2, S.NUM_DOF))
    assert v.shape == (2, s1.num_vertices, 3)
    torch.testing.assert_close(v[1], s1.template.vertices, atol=1e-5, rtol=0)
    # and through the embedded-graph path with identity deformation
    R, t = K.identity_deformation(1, s1.num_nodes, torch.float32, "cpu")
    v2 = s1.pose(torch.zeros(1, S.NUM_DOF), R, t, torch.zeros(1, s1.num_vertices, 3))
    torch.testing.assert_close(v2[0], s1.template.vertices, atol=1e-5, rtol=0)


def test_identity_embedded_deformation_is_identity(s1):
    R, t = K.identity_deformation(3, s1.num_nodes, torch.float64, "cpu")
    q = s1.deform(R, t, torch.zeros(3, s1.num_vertices, 3, dtype=torch.float64))
    torch.testing.assert_close(q, s1.template.vertices.double().expand(3, -1, -1), atol=1e-6, rtol=0)


def test_rotating_one_node_moves_only_its_vertices(s1):
    k = 123
    R, t = K.identity_deformation(1, s1.num_nodes, torch.float64, "cpu")
    R[0, k] = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    q = s1.deform(R, t)
    rest = s1.deform(*K.identity_deformation(1, s1.num_nodes, torch.float64, "cpu"))
    moved = (q[0] - rest[0]).norm(dim=-1) > 1e-6
    weighted = ((s1.vertex_nodes == k) & (s1.vertex_node_weights > 0)).any(dim=1)
    at_node = (s1.template.vertices.double() - s1.graph_nodes[k].double()).norm(dim=-1) < 1e-6
    assert weighted.sum() > 5
    assert torch.equal(moved, weighted & ~at_node)


def test_translation_of_all_nodes_translates_the_template(s1):
    R, t = K.identity_deformation(1, s1.num_nodes, torch.float64, "cpu")
    t[:] = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    q = s1.deform(R, t)
    torch.testing.assert_close(q[0] - s1.template.vertices.double(),
                               t[0, :1].expand(s1.num_vertices, 3), atol=1e-6, rtol=0)


def test_global_translation_and_rotation_are_rigid(s1):
    theta = torch.zeros(1, S.NUM_DOF, dtype=torch.float64)
    theta[0, S.ROOT_TRANSLATION] = torch.tensor([1.0, 0.5, -2.0], dtype=torch.float64)
    theta[0, S.ROOT_ROTATION] = torch.tensor([0.0, 1.2, 0.0], dtype=torch.float64)
    v = s1.pose(theta)[0]
    rest = s1.template.vertices.double()
    # pairwise distances are preserved by a rigid motion
    i = torch.randint(0, s1.num_vertices, (200,), generator=torch.Generator().manual_seed(0))
    j = torch.randint(0, s1.num_vertices, (200,), generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close((v[i] - v[j]).norm(dim=-1), (rest[i] - rest[j]).norm(dim=-1), atol=1e-5, rtol=0)
    root = s1.joint_centers[0].double()
    kp = s1.keypoints(theta)[0]
    T_root = s1.forward_kinematics(theta)[0, 0]
    # the root centre only translates: T_root maps it to centre + z
    assert torch.allclose(T_root[:3, :3] @ root + T_root[:3, 3], root + theta[0, :3], atol=1e-6)
    assert kp.shape == (25, 3)


def test_knee_flexion_moves_only_the_lower_leg(s1):
    theta = torch.zeros(1, S.NUM_DOF)
    theta[0, S.DOF_NAMES.index("left_knee_x")] = 1.0
    kp = s1.keypoints(theta)[0] - s1.keypoints(torch.zeros(1, S.NUM_DOF))[0]
    moved = {S.KEYPOINT_NAMES[i] for i in range(25) if kp[i].norm() > 1e-6}
    assert moved == {"left_ankle", "left_toe"}
    assert kp[S.KEYPOINT_NAMES.index("left_ankle"), 2] < -0.1  # the foot swings backwards (-z)


def test_clamp_honours_limits(s1):
    theta = torch.linspace(-10, 10, S.NUM_DOF).repeat(3, 1) * torch.tensor([[1.0], [-1.0], [0.0]])
    c = s1.clamp(theta)
    assert (c >= s1.theta_min - 1e-7).all() and (c <= s1.theta_max + 1e-7).all()
    inside = random_theta(s1, 4, seed=3).float()
    torch.testing.assert_close(s1.clamp(inside), inside)
    elbow = S.DOF_NAMES.index("left_elbow_x")
    assert float(s1.clamp(torch.full((1, S.NUM_DOF), -3.0))[0, elbow]) == float(s1.theta_min[elbow])


def _small_case():
    g = torch.Generator().manual_seed(0)
    J = 4
    parents = [-1, 0, 1, 1]
    centers = torch.rand(J, 3, generator=g, dtype=torch.float64)
    frames = torch.linalg.qr(torch.randn(J, 3, 3, generator=g, dtype=torch.float64))[0]
    slots = torch.tensor([[-1, -1, -1], [6, 7, 8], [9, -1, -1], [10, 11, -1]])
    axes = torch.tensor([[0, 0, 0], [0, 2, 1], [0, 0, 0], [0, 2, 0]])
    return parents, centers, frames, slots, axes


def test_gradcheck_forward_kinematics():
    parents, centers, frames, slots, axes = _small_case()
    theta = (0.3 * torch.randn(1, 12, generator=torch.Generator().manual_seed(2), dtype=torch.float64)).requires_grad_()
    fn = lambda th: K.forward_kinematics(th, parents, centers, frames, slots, axes)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (theta,), eps=1e-6, atol=1e-5)


def test_gradcheck_embedded_deformation():
    g = torch.Generator().manual_seed(4)
    V, N, Kn = 6, 3, 2
    p = torch.randn(V, 3, generator=g, dtype=torch.float64)
    nodes = torch.randn(N, 3, generator=g, dtype=torch.float64)
    vn = torch.randint(0, N, (V, Kn), generator=g)
    w = torch.rand(V, Kn, generator=g, dtype=torch.float64)
    w = w / w.sum(1, keepdim=True)
    R = torch.linalg.qr(torch.randn(1, N, 3, 3, generator=g, dtype=torch.float64))[0].requires_grad_()
    t = torch.randn(1, N, 3, generator=g, dtype=torch.float64).requires_grad_()
    d = torch.randn(1, V, 3, generator=g, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda R, t, d: K.embedded_deformation(p, nodes, vn, w, R, t, d), (R, t, d))


def test_gradcheck_linear_blend_skinning():
    g = torch.Generator().manual_seed(5)
    V, J = 5, 3
    q = torch.randn(1, V, 3, generator=g, dtype=torch.float64).requires_grad_()
    W = torch.rand(V, J, generator=g, dtype=torch.float64)
    W = W / W.sum(1, keepdim=True)
    T = torch.randn(1, J, 4, 4, generator=g, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda q, T: K.linear_blend_skinning(q, W, T), (q, T))


def test_skinning_weights_are_normalised_and_sparse(s1):
    W = s1.template.skin_weights.double()
    assert float((W.sum(1) - 1).abs().max()) < 1e-5
    assert (W >= 0).all() and s1.template.skin_joints.shape[1] <= 8
    Wn = s1.vertex_node_weights.double()
    assert float((Wn.sum(1) - 1).abs().max()) < 1e-5


def test_cuda_path_matches_cpu(s1):
    import pytest

    if not torch.cuda.is_available():
        pytest.skip("no CUDA device on this machine")
    theta = random_theta(s1, 2, seed=9).float()
    torch.testing.assert_close(s1.pose(theta.cuda()).cpu(), s1.pose(theta), atol=1e-4, rtol=0)
