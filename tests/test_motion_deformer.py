"""MotionDeformer: zero heads are LBS, the character function, ONNX parity, training and evaluation pieces."""

from __future__ import annotations

import numpy as np
import pytest
import roma
import torch
import trimesh

from egoavatar.character import skeleton as S
from egoavatar.errors import InvalidInputError
from egoavatar.evaluation.geometry import SurfaceDistance
from egoavatar.motion_deformer import (
    NUM_FEATURES,
    MotionDeformer,
    MotionDeformerConfig,
    MotionDeformerNet,
    MotionDeformerSession,
    _reductions_as_matmuls,
    export_onnx,
    motion_features,
    motion_windows,
    skeleton_hops,
)
from egoavatar.training.motion_deformer import (
    GeometryData,
    chamfer_cm,
    geometry_losses,
    graph_consistency_cm2,
    plot_losses,
    recipe,
    train,
)


def _theta(s1, T: int = 6, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    th = s1.named_pose("apose")[None].repeat(T, 1)
    th[:, 6:] += 0.15 * torch.randn(T, S.NUM_DOF - 6, generator=gen)
    th[:, 0:3] = torch.linspace(0, 0.2, T)[:, None] * torch.tensor([1.0, 0.0, 0.5])
    th[:, 3:6] = torch.tensor([0.0, 0.4, 0.0]) + 0.05 * torch.randn(T, 3, generator=gen)
    return s1.clamp(th)


def _randomise(net: MotionDeformerNet, std: float = 0.05, seed: int = 0) -> None:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, std, generator=gen)


@pytest.fixture(scope="module")
def net(s1):
    return MotionDeformerNet(s1, MotionDeformerConfig())


def test_zero_heads_reproduce_lbs(s1, net):
    w = motion_windows(_theta(s1))
    with torch.no_grad():
        v, R, t, d = net(w)
        ref = s1.pose(w[:, -1])
    torch.testing.assert_close(v, ref, atol=1e-5, rtol=0)
    assert torch.equal(R, torch.eye(3).expand_as(R)) and not t.any() and not d.any()


def test_forward_is_the_character_function(s1):
    m = MotionDeformerNet(s1)
    _randomise(m)
    w = motion_windows(_theta(s1))
    with torch.no_grad():
        v, R, t, d = m(w)
        ref = s1.pose(w[:, -1], R, t, d)
    assert d.abs().max() > 1e-4 and (v - s1.pose(w[:, -1])).abs().max() > 1e-3  # really deformed
    torch.testing.assert_close(v, ref, atol=1e-5, rtol=0)


def test_sparse_training_path_equals_exported_gather_path(s1):
    m = MotionDeformerNet(s1)
    _randomise(m)
    w = motion_windows(_theta(s1))
    with torch.no_grad():
        v_gather = m(w)[0]  # no grad: the gather form that ONNX exports
    with torch.enable_grad():
        v_sparse = m(w)[0]  # training: sparse products
    torch.testing.assert_close(v_sparse.detach(), v_gather, atol=1e-5, rtol=0)


def test_onnx_parity(s1, tmp_path):
    pytest.importorskip("onnxruntime")
    m = MotionDeformerNet(s1)
    _randomise(m, 0.05, seed=3)
    path = export_onnx(m, tmp_path / "md.onnx")
    assert path.stat().st_size < 8e6
    ort = MotionDeformer(path)
    assert ort.meta["subject"] == s1.subject
    w = motion_windows(_theta(s1, 5, seed=4))
    with torch.no_grad():
        ref = dict(zip(("vertices", "rotations", "translations", "offsets"), m(w), strict=True))
    out = ort(w.numpy())
    for k, v in ref.items():
        np.testing.assert_allclose(out[k], v.numpy(), atol=1e-4, rtol=0, err_msg=k)
    # streaming = batch over causal windows
    sess = ort.session()
    assert isinstance(sess, MotionDeformerSession)
    th = _theta(s1, 5, seed=4).numpy()
    streamed = np.stack([sess.step(x) for x in th])
    np.testing.assert_allclose(streamed, ort.clip(th), atol=1e-5)
    with pytest.raises(InvalidInputError):
        ort(np.zeros((1, 2, 54), np.float32))


def test_the_split_graph_computes_what_the_whole_graph_does(s1, tmp_path):
    """With the character, EGNet runs in ONNX Runtime and the rest in numba: the same outputs as the whole export
    (and as the torch network), for a batch and for the streaming session; a wrong character falls back."""
    pytest.importorskip("onnxruntime")
    m = MotionDeformerNet(s1)
    _randomise(m, 0.05, seed=5)
    path = export_onnx(m, tmp_path / "md.onnx")
    whole, split = MotionDeformer(path), MotionDeformer(path, character=s1)
    assert whole._split is None and split._split is not None
    w = motion_windows(_theta(s1, 6, seed=6))
    with torch.no_grad():
        ref = dict(zip(("vertices", "rotations", "translations", "offsets"), m(w), strict=True))
    a, b = whole(w.numpy()), split(w.numpy())
    for k, v in ref.items():
        np.testing.assert_allclose(b[k], a[k], atol=2e-6, rtol=0, err_msg=k)
        np.testing.assert_allclose(b[k], v.numpy(), atol=1e-4, rtol=0, err_msg=k)
    th = _theta(s1, 6, seed=6).numpy()
    np.testing.assert_allclose(np.stack([split.session().step(x) for x in th[:1]]), whole.clip(th[:1]), atol=2e-6)
    other = s1.__class__.__new__(s1.__class__)  # a character whose skinning disagrees with the export
    other.__dict__.update(s1.__dict__)
    other._dense = s1.skin_weights_dense().flip(1)
    assert MotionDeformer(path, character=other)._split is None


@pytest.mark.parametrize("axis, keepdims", [(1, 0), (1, 1), (2, 0), (2, 1), (-1, 0), (-1, 1), (-2, 1)])
def test_reductions_as_matmuls_keep_the_values(axis, keepdims):
    ort = pytest.importorskip("onnxruntime")
    import onnx
    from onnx import TensorProto, helper

    shape: list = ["batch", 5, 4, 3]
    out_shape = [*shape]
    out_shape[axis % 4: axis % 4 + 1] = [1] if keepdims else []
    axes = helper.make_tensor("axes", TensorProto.INT64, [1], [axis])
    node = helper.make_node("ReduceSum", ["x", "axes"], ["y"], keepdims=keepdims)
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, out_shape)], [axes])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    rewritten = _reductions_as_matmuls(model)
    onnx.checker.check_model(rewritten)
    assert "ReduceSum" not in {n.op_type for n in rewritten.graph.node}
    sess = ort.InferenceSession(rewritten.SerializeToString(), providers=["CPUExecutionProvider"])
    for batch in (1, 3):
        x = np.random.default_rng(batch).normal(size=(batch, 5, 4, 3)).astype(np.float32)
        np.testing.assert_allclose(sess.run(None, {"x": x})[0], x.sum(axis=axis, keepdims=bool(keepdims)),
                                   atol=1e-6, rtol=0)


def test_motion_features_ignore_where_and_which_way_the_subject_stands(s1):
    th = _theta(s1)
    f = motion_features(motion_windows(th))
    assert f.shape == (len(th), NUM_FEATURES)
    moved = th.clone()
    moved[:, 0:3] += torch.tensor([1.5, 0.0, -2.0])
    yaw = roma.rotvec_to_rotmat(torch.tensor([0.0, 1.1, 0.0]))
    R = roma.rotvec_to_rotmat(th[:, 3:6])
    moved[:, 3:6] = roma.rotmat_to_rotvec(yaw @ R)
    moved[:, 0:3] = moved[:, 0:3] @ yaw.T
    torch.testing.assert_close(motion_features(motion_windows(moved)), f, atol=1e-4, rtol=0)
    tilted = th.clone()
    tilted[:, 3:6] = roma.rotmat_to_rotvec(roma.rotvec_to_rotmat(torch.tensor([0.5, 0.0, 0.0])) @ R)
    assert (motion_features(motion_windows(tilted)) - f).abs().max() > 0.1  # gravity does matter


def test_motion_windows_are_causal():
    th = torch.arange(4, dtype=torch.float32)[:, None].repeat(1, 54)
    w = motion_windows(th)
    assert w[0, :, 0].tolist() == [0, 0, 0] and w[3, :, 0].tolist() == [1, 2, 3]


def test_nodes_see_only_nearby_joints(s1, net):
    hops = skeleton_hops(s1.joint_parents.tolist())
    assert hops[0, 0] == 0 and (hops == hops.T).all() and hops.max() < S.NUM_JOINTS
    seen = (net.feature_index < NUM_FEATURES).sum(1)
    assert int(seen.min()) >= 15 and int(seen.max()) < NUM_FEATURES  # global motion always, not every DoF


def test_graph_consistency_is_zero_for_rigid_and_positive_for_torn(s1):
    N = s1.num_nodes
    R = roma.rotvec_to_rotmat(torch.tensor([0.3, 0.2, -0.1])).expand(1, N, 3, 3)
    # a rigid motion of the whole graph: x -> R x + c, i.e. R(x − g_k) + g_k + t_k with t_k = R g_k − g_k + c
    g = s1.graph_nodes
    t = (g @ R[0, 0].T - g + torch.tensor([0.1, 0.0, 0.0]))[None]
    assert float(graph_consistency_cm2(s1, R, t)) < 1e-6
    torn = t.clone()
    torn[0, : N // 2] += 0.02
    assert float(graph_consistency_cm2(s1, R, torn)) > 0.01


def test_chamfer_matches_its_definition():
    gen = torch.Generator().manual_seed(0)
    a, b = torch.randn(2, 50, 3, generator=gen), torch.randn(2, 70, 3, generator=gen)
    d = torch.cdist(a, b)
    ref = 50.0 * (d.amin(2).mean() + d.amin(1).mean())
    torch.testing.assert_close(chamfer_cm(a, b), ref)


def test_point_to_surface_matches_trimesh():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(300, 3)) * 0.4
    ours = SurfaceDistance(mesh.faces, len(mesh.vertices))(pts, mesh.vertices)
    _, ref, _ = trimesh.proximity.closest_point(mesh, pts)
    np.testing.assert_allclose(ours, ref, atol=1e-6)


def _synthetic_data(s1, T: int = 12) -> GeometryData:
    th = _theta(s1, T, seed=7)
    with torch.no_grad():
        lbs = s1.pose(th)
    # "cloth": everything 1.5 cm lower and 1 cm forward than skinning puts it
    gt = lbs + torch.tensor([0.0, -0.015, 0.01])
    return GeometryData(motion_windows(th), gt, gt[:, s1.template.faces[:, 0]], torch.zeros(T, 0, 0, 0, dtype=torch.uint8),
                        None)  # type: ignore[arg-type]


def test_training_reduces_the_vertex_error_and_resumes(s1, tmp_path, monkeypatch):
    import egoavatar.training.motion_deformer as T

    data = _synthetic_data(s1)
    monkeypatch.setattr(T, "load_geometry_data", lambda *a, **k: data)
    cfg = recipe("tiny", steps=10, batch=2, eval_every=5, checkpoint_every=5, eg_only_fraction=0.0, lr=1e-2,
                 max_minutes=10.0, val_fraction=0.0, chamfer_points=64)
    cfg.weights.silhouette = 0.0
    ck = train(cfg, tmp_path / "ds", tmp_path / "run", s1, log=lambda m: None)
    hist = torch.load(ck, weights_only=False)["state"]["history"]
    assert hist[-1]["train"]["vertex"] < 0.8 * hist[0]["train"]["vertex"]
    assert (tmp_path / "run" / "loss.png").is_file()
    # resume: continue from step 10 to 12
    cfg2 = recipe("tiny", steps=12, batch=2, eval_every=2, checkpoint_every=2, eg_only_fraction=0.0, lr=1e-2,
                  max_minutes=10.0, val_fraction=0.0, chamfer_points=64)
    cfg2.weights.silhouette = 0.0
    lines: list[str] = []
    train(cfg2, tmp_path / "ds", tmp_path / "run", s1, log=lines.append)
    assert any("resumed" in m and "step 10" in m for m in lines)
    assert torch.load(ck, weights_only=False)["state"]["step"] == 12


def test_losses_include_every_term(s1):
    data = _synthetic_data(s1, 4)
    m = MotionDeformerNet(s1)
    _randomise(m, 0.01)
    loss, parts = geometry_losses(m, data, torch.arange(2), None, recipe("tiny").weights, torch.Generator(), 64)
    assert set(parts) == {"vertex", "chamfer", "graph", "laplacian", "offset", "loss"}
    loss.backward()
    assert m.node_w.grad is not None and m.vert_head.weight.grad is not None


def test_plot_losses_draws_a_png(tmp_path):
    hist = [{"step": s, "train": {"loss": 1.0 / s, "vertex": 2.0 / s}, "val": {"vertex_cm": 1.0, "lbs_vertex_cm": 1.2}}
            for s in (1, 2, 3)]
    plot_losses(hist, tmp_path / "l.png", "t")
    assert (tmp_path / "l.png").stat().st_size > 1000
