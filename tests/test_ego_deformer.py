"""The soft silhouette rasteriser and the EgoDeformer (ARAP, low-pass filter, per-frame refinement)."""

from __future__ import annotations

import numpy as np
import pytest
import roma
import torch
import trimesh

from egoavatar.cameras import Camera, look_at
from egoavatar.character import skeleton as S
from egoavatar.ego_deformer import (
    DeformationMLP,
    EgoDeformerSession,
    LowPassFilter,
    arap_energy_cm,
    laplacian_energy_cm2,
    laplacian_operator,
    lowpass_alpha,
    part_table,
    preset,
    rigid_fit,
)
from egoavatar.errors import InvalidInputError
from egoavatar.headset import ego_camera, head_poses
from egoavatar.silhouette import (
    RenderCameras,
    SoftRasterSettings,
    iou,
    project_vertices,
    render_silhouettes,
    silhouette_loss,
    soft_silhouette,
    soft_silhouette_torch,
)
from egoavatar.studio.rig import dome_cameras


def _sphere(radius: float = 0.3, centre=(0.0, 1.0, 0.0)) -> tuple[torch.Tensor, torch.Tensor]:
    m = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    return torch.tensor(m.vertices + np.asarray(centre), dtype=torch.float32), torch.tensor(m.faces, dtype=torch.long)


def _pinhole(size: int = 64) -> RenderCameras:
    f = size * 1.2
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    cam = Camera("c", "pinhole", size, size, K, look_at(np.array([0.0, 1.0, 2.5]), np.array([0.0, 1.0, 0.0])))
    return RenderCameras.from_cameras([cam])


def _fisheye(size: int = 64) -> RenderCameras:
    K = np.array([[size / 3.2, 0, (size - 1) / 2], [0, size / 3.2, (size - 1) / 2], [0, 0, 1.0]])
    cam = Camera("f", "opencv_fisheye", size, size, K, look_at(np.array([0.0, 1.0, 0.9]), np.array([0.0, 1.0, 0.0])),
                 np.array([0.018, -0.0045, 0.0011, -0.00012]), 190.0)
    return RenderCameras.from_cameras([cam])


# ----------------------------------------------------------------------------- rasteriser
@pytest.mark.parametrize("make", [_pinhole, _fisheye])
def test_numba_rasteriser_matches_torch_oracle(make):
    v, f = _sphere()
    cams = make()
    gen = torch.Generator().manual_seed(0)
    verts = torch.stack([v, v + torch.tensor([0.05, -0.02, 0.0])])
    cams2 = cams.select([0, 0])
    pix, valid = project_vertices(verts, cams2)
    target = torch.rand(2, cams.height, cams.width, generator=gen)
    out = []
    for fn in (soft_silhouette_torch, soft_silhouette):
        p = pix.detach().clone().requires_grad_(True)
        s = fn(p, valid, f, cams.height, cams.width)
        ((s - target) ** 2).sum().backward()
        out.append((s.detach(), p.grad))
    torch.testing.assert_close(out[1][0], out[0][0], atol=1e-5, rtol=0)
    torch.testing.assert_close(out[1][1], out[0][1], atol=1e-4, rtol=1e-4)
    assert out[0][1].abs().sum() > 0  # the boundary has gradients at all


def test_silhouette_gradient_moves_mesh_towards_target():
    v, f = _sphere(0.25)
    cams = _pinhole(64)
    target = (render_silhouettes(v, f, cams) >= 0.5).float()  # the sphere where it should be
    shift = torch.tensor([0.12, 0.06], requires_grad=True)  # in the image plane (the camera looks along −z)
    opt = torch.optim.Adam([shift], lr=0.01)
    settings = SoftRasterSettings(sigma_px=1.0, reach_px=4.0)

    def moved(s: torch.Tensor) -> torch.Tensor:
        return v + torch.cat([s, torch.zeros(1)])

    iou0 = iou(render_silhouettes(moved(shift.detach()), f, cams).numpy() >= 0.5, target.numpy() >= 0.5)
    for _ in range(60):
        loss = silhouette_loss(render_silhouettes(moved(shift), f, cams, settings), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    iou1 = iou(render_silhouettes(moved(shift.detach()), f, cams).numpy() >= 0.5, target.numpy() >= 0.5)
    assert shift.detach().norm() < 0.01, shift
    assert iou1 > 0.95 > iou0


def test_soft_silhouette_is_one_inside_and_decays_outside():
    v, f = _sphere(0.25)
    cams = _pinhole(64)
    s = render_silhouettes(v, f, cams)[0]
    assert s[32, 32] == 1.0 and s[0, 0] == 0.0
    assert ((s > 0) & (s < 0.5)).sum() > 0  # a soft band outside the edge
    with pytest.raises(InvalidInputError):
        render_silhouettes(v[None].expand(3, -1, -1), f, cams)


def test_renderer_matches_ray_cast_masks(s1):
    """Our render of a posed template vs the studio's Embree ray casting of the same posed body."""
    pytest.importorskip("embreex", reason="ray casting needs the [studio] extra")
    from egoavatar.studio.appearance import STUDIO, Appearance
    from egoavatar.studio.render import Raycaster
    from egoavatar.studio.scene import build_scene

    theta = s1.named_pose("apose")[None].clone()
    theta[0, 0:3] = torch.tensor([0.0, 0.0, 0.0])
    theta[0, S.DOF_NAMES.index("left_elbow_x")] = 1.0
    with torch.no_grad():
        body = s1.pose_body(theta)[0].numpy()
    template = torch.from_numpy(body[s1.template_body_vertex.numpy()])  # the template on the same surface
    rc = Raycaster(build_scene(s1, body, None, None), Appearance.for_character(s1), STUDIO)
    ego = ego_camera(0.25)
    c2w = head_poses(s1, theta)[0]
    ego = Camera(ego.name, ego.model, ego.width, ego.height, ego.K, np.linalg.inv(c2w), ego.D, ego.fov_deg)
    for cam, min_iou in ((dome_cameras(128)[0], 0.95), (dome_cameras(128)[12], 0.95), (ego, 0.95)):
        mask = rc.render(cam).alpha > 127
        ours = render_silhouettes(template, s1.template.faces, RenderCameras.from_cameras([cam]))[0].numpy() >= 0.5
        assert mask.sum() > 100
        assert iou(ours, mask) > min_iou, (cam.name, iou(ours, mask))


# ----------------------------------------------------------------------------- EgoDeformer pieces
def test_rigid_fit_recovers_a_rigid_motion():
    gen = torch.Generator().manual_seed(1)
    src = torch.randn(50, 3, generator=gen, dtype=torch.float64)
    R = roma.rotvec_to_rotmat(torch.tensor([0.3, -0.5, 0.2], dtype=torch.float64))
    t = torch.tensor([0.1, 0.2, -0.3], dtype=torch.float64)
    R_fit, t_fit = rigid_fit(src, src @ R.T + t)
    torch.testing.assert_close(R_fit, R)
    torch.testing.assert_close(t_fit, t)


def test_arap_is_zero_for_rigid_part_motion_and_positive_otherwise(s1):
    v = s1.template.vertices.clone()
    parts = [torch.nonzero(s1.template.parts == S.PARTS.index(p)).squeeze(1) for p in S.ARAP_PARTS]
    moved = v.clone()
    for k, idx in enumerate(parts):  # every part its own rotation and translation
        R = roma.rotvec_to_rotmat(torch.tensor([0.2 * k, 0.1, -0.3]))
        moved[idx] = v[idx] @ R.T + torch.tensor([0.05 * k, -0.02, 0.1])
    table = part_table(parts)
    assert float(arap_energy_cm(v, moved, table)) < 1e-3
    bent = moved.clone()
    bent[parts[1]] += 0.01 * torch.randn(len(parts[1]), 3, generator=torch.Generator().manual_seed(0))
    assert float(arap_energy_cm(v, bent, table)) > 0.1


def test_batched_rigid_fit_and_arap_match_one_part_at_a_time(s1):
    """The padded, batched form equals fitting and summing each part on its own (the supp. equation)."""
    gen = torch.Generator().manual_seed(2)
    v = s1.template.vertices.clone()
    after = (v + 0.01 * torch.randn(v.shape, generator=gen)).requires_grad_(True)
    parts = [torch.nonzero(s1.template.parts == S.PARTS.index(p)).squeeze(1) for p in S.ARAP_PARTS]
    index, member = part_table(parts)
    R, t = rigid_fit(v[index].double(), after.detach()[index].double(), member)
    oracle = after.new_zeros(())
    for k, idx in enumerate(parts):
        Rk, tk = rigid_fit(v[idx].double(), after.detach()[idx].double())
        torch.testing.assert_close(R[k], Rk)
        torch.testing.assert_close(t[k], tk)
        oracle = oracle + (after[idx] - (v[idx] @ Rk.T.float() + tk.float())).abs().sum(-1).mean() * 100.0
    ours = arap_energy_cm(v, after, (index, member))
    torch.testing.assert_close(ours, oracle)
    torch.testing.assert_close(torch.autograd.grad(ours, after)[0], torch.autograd.grad(oracle, after)[0])


def test_laplacian_energy_matches_its_definition():
    m = trimesh.creation.icosphere(subdivisions=2)
    faces = torch.tensor(m.faces, dtype=torch.long)
    V = len(m.vertices)
    F = (0.01 * torch.randn(V, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)).requires_grad_(True)
    ring = [sorted(set(m.vertex_neighbors[i])) for i in range(V)]
    lap = torch.stack([F[i] - F[ring[i]].mean(0) for i in range(V)])
    oracle = lap.square().sum(-1).mean() * 1e4
    A, At = laplacian_operator(faces, V)
    ours = laplacian_energy_cm2((A.double(), At.double()), F)
    torch.testing.assert_close(ours, oracle)
    torch.testing.assert_close(torch.autograd.grad(ours, F)[0], torch.autograd.grad(oracle, F)[0])


def test_mlp_without_biases_before_batchnorm_is_the_same_function():
    """Training-mode BatchNorm removes a per-channel constant: the Linear biases it drops change nothing."""
    torch.manual_seed(0)
    mlp = DeformationMLP(init_std=0.1)
    torch.manual_seed(0)
    ref = DeformationMLP(init_std=0.1)
    for layer in ref.body:
        if isinstance(layer, torch.nn.Linear):  # the same draws, biases restored (and non-zero)
            layer.bias = torch.nn.Parameter(torch.randn(layer.out_features))
    x = torch.randn(500, 3, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(mlp(x), ref(x), atol=1e-6, rtol=1e-5)
    assert all(layer.bias is None for layer in mlp.body if isinstance(layer, torch.nn.Linear))


def test_lowpass_passes_constants_and_smooths_noise():
    lp = LowPassFilter(lowpass_alpha(4.0, 25.0))
    x = np.full((10, 3), 0.7)
    for _ in range(20):
        np.testing.assert_allclose(lp(x), x, atol=0)
    lp.reset()
    rng = np.random.default_rng(0)
    noisy = [rng.normal(size=(100, 3)) for _ in range(200)]
    out = np.stack([lp(n) for n in noisy])
    assert out[50:].std() < 0.8 * np.stack(noisy)[50:].std()
    assert lowpass_alpha(0.0, 25.0) == 1.0
    with pytest.raises(InvalidInputError):
        LowPassFilter(0.0)


def test_ego_deformer_session_improves_silhouette(s1):
    """A surface 1.5 cm off the silhouette moves towards it in a few realtime steps."""
    theta = s1.named_pose("apose")[None].clone()
    theta[0, S.DOF_NAMES.index("left_shoulder_x")] = 0.6
    theta[0, S.DOF_NAMES.index("right_elbow_x")] = 1.2
    with torch.no_grad():
        truth = s1.pose(theta)[0]
    ego = ego_camera(0.25)
    c2w = head_poses(s1, theta)[0]
    cam = Camera(ego.name, ego.model, ego.width, ego.height, ego.K, np.linalg.inv(c2w), ego.D, ego.fov_deg)
    rc = RenderCameras.from_cameras([cam])
    sess = EgoDeformerSession(s1, preset("quality", iterations=40, filter_cutoff_hz=0.0))
    body = sess.silhouette_faces  # what the headset camera can see of the body: not the head
    mask = render_silhouettes(truth, body, rc)[0].numpy() >= 0.5
    arms = torch.isin(s1.template.parts, torch.tensor([S.PARTS.index("left_arm"), S.PARTS.index("right_arm")]))
    start = truth.clone()
    start[arms] += torch.tensor([0.015, 0.0, 0.015])  # sleeves off by 2 cm

    def err(v):
        return float(np.linalg.norm(np.asarray(v) - truth.numpy(), axis=1)[arms.numpy()].mean())

    def score(v):
        return iou(render_silhouettes(torch.as_tensor(v), body, rc)[0].numpy() >= 0.5, mask)

    r = sess.step(start.numpy(), mask, cam)
    v = r.vertices
    assert score(v) > score(start) + 0.005
    assert err(v) < err(start) - 0.001
    assert r.iterations == 40 and set(r.energy) >= {"sil", "lap", "arap", "anchor"}
    with pytest.raises(InvalidInputError):
        sess.step(v[:10], mask, cam)
    with pytest.raises(InvalidInputError):
        sess.step(v, mask[:10], cam)


def _ego_case(s1, shift=(0.01, 0.0, 0.01)):
    """A-pose truth, its ego camera and body silhouette, and a start surface shifted off it."""
    theta = s1.named_pose("apose")[None].clone()
    with torch.no_grad():
        truth = s1.pose(theta)[0]
    ego = ego_camera(0.25)
    c2w = head_poses(s1, theta)[0]
    cam = Camera(ego.name, ego.model, ego.width, ego.height, ego.K, np.linalg.inv(c2w), ego.D, ego.fov_deg)
    head = s1.template.parts == S.PARTS.index("head")
    body_faces = s1.template.faces[~head[s1.template.faces].any(1)]
    mask = render_silhouettes(truth, body_faces, RenderCameras.from_cameras([cam]))[0].numpy() >= 0.5
    return (truth + torch.tensor(shift)).numpy(), mask, cam


def test_refining_every_other_frame_keeps_the_mlp_between_and_counts_through_restores(s1):
    start, mask, cam = _ego_case(s1)
    cfg = preset("realtime", refine_every=2, spread_iterations=False)
    sess = EgoDeformerSession(s1, cfg)
    r0 = sess.step(start, mask, cam)
    moved = EgoDeformerSession(s1, cfg).restore(sess.state())  # another replica continues the session
    r1 = moved.step(start, mask, cam)
    r2 = moved.step(start, mask, cam)
    assert (r0.iterations, r1.iterations, r2.iterations) == (3, 0, 3)
    np.testing.assert_array_equal(r1.raw, r0.raw)  # the kept MLP, unchanged
    assert np.abs(r2.raw - r1.raw).max() > 0  # optimised again
    with pytest.raises(InvalidInputError, match="refine_every"):
        EgoDeformerSession(s1, preset("quality", refine_every=2)).step(start, mask, cam)


def test_spread_iterations_run_one_a_frame_over_the_start_of_each_cycle_and_count_through_restores(s1):
    start, mask, cam = _ego_case(s1)
    cfg = preset("realtime")  # four frames a cycle, three iterations spread over them
    state, its, raws = None, [], []
    for _ in range(8):  # every frame on a fresh replica: the cycle's phase travels in the state
        sess = EgoDeformerSession(s1, cfg).restore(state)
        r = sess.step(start, mask, cam)
        state = sess.state()
        its.append(r.iterations)
        raws.append(r.raw)
    assert its == [1, 1, 1, 0, 1, 1, 1, 0]  # a cycle's three iterations, one a frame, then the kept MLP
    # a frame shows the surface before its own step: each step shows on the next frame, and the first frame of a
    # cycle shows what the last frame of the one before did
    np.testing.assert_array_equal(raws[4], raws[3])
    assert all(np.abs(raws[k + 1] - raws[k]).max() > 0 for k in (0, 1, 2, 4, 5, 6))
    with pytest.raises(InvalidInputError, match="spread_iterations"):
        EgoDeformerSession(s1, preset("realtime", refine_every=2, iterations=3, spread_iterations=True)).step(
            start, mask, cam)


def test_a_state_keeps_no_batchnorm_statistics_and_an_earlier_versions_state_still_restores(s1):
    start, mask, cam = _ego_case(s1)
    sess = EgoDeformerSession(s1, "realtime")
    for _ in range(3):  # the cycle's three optimised frames
        sess.step(start, mask, cam)
    state = sess.state()
    assert not any(k.endswith(("running_mean", "running_var", "num_batches_tracked")) for k in state["mlp"])
    moved = EgoDeformerSession(s1, "realtime").restore(state)
    assert moved.step(start, mask, cam).iterations == 0  # a frame between: the MLP runs forward only
    assert all(torch.equal(v, state["mlp"][k]) for k, v in moved.state()["mlp"].items())  # and changes nothing
    old = {**state, "mlp": {**state["mlp"], "body.1.running_mean": torch.zeros(64), "body.1.running_var": torch.ones(64),
                            "body.1.num_batches_tracked": torch.tensor(3)}}  # as earlier versions stored it
    np.testing.assert_array_equal(EgoDeformerSession(s1, "realtime").restore(old).step(start, mask, cam).vertices,
                                  EgoDeformerSession(s1, "realtime").restore(state).step(start, mask, cam).vertices)


def test_a_session_continued_in_place_matches_one_restored_elsewhere_every_frame(s1):
    start, mask, cam = _ego_case(s1)
    cfg = preset("realtime", refine_every=1, spread_iterations=False)
    here = EgoDeformerSession(s1, cfg)
    state, frames = None, []
    for k in range(4):  # the stage's loop: restore what it handed out, step, hand out the state
        frames.append(here.restore(state).step(start + 0.002 * k, mask, cam).vertices)
        state = here.state()
    state, moved = None, []
    for k in range(4):  # every frame on a fresh replica: the full restore
        sess = EgoDeformerSession(s1, cfg)
        moved.append(sess.restore(state).step(start + 0.002 * k, mask, cam).vertices)
        state = sess.state()
    np.testing.assert_array_equal(np.stack(frames), np.stack(moved))


def test_a_handed_out_state_is_a_snapshot_and_a_failed_frame_forces_a_full_restore(s1):
    start, mask, cam = _ego_case(s1)
    cfg = preset("realtime", refine_every=1, spread_iterations=False)
    sess = EgoDeformerSession(s1, cfg)
    sess.step(start, mask, cam)
    state = sess.state()
    kept = {k: v.clone() for k, v in state["mlp"].items()}
    adam = {k: v.clone() for k, v in state["opt"]["state"][0].items()}
    expected = EgoDeformerSession(s1, cfg).restore(state).step(start, mask, cam).vertices
    with pytest.raises(InvalidInputError):  # fails after the session has been told to move on
        sess.restore(state).step(start[:10], mask, cam)
    assert all(torch.equal(kept[k], v) for k, v in state["mlp"].items())  # nothing wrote into the snapshot
    sess.restore(state).step(start, mask, cam)  # one frame on, in place: the handed-out state still describes it
    assert all(torch.equal(kept[k], v) for k, v in state["mlp"].items())
    assert all(torch.equal(adam[k], v) for k, v in state["opt"]["state"][0].items())  # nor into its optimiser
    np.testing.assert_array_equal(EgoDeformerSession(s1, cfg).restore(state).step(start, mask, cam).vertices, expected)


def test_the_head_is_left_out_of_the_ego_silhouette(s1):
    sess = EgoDeformerSession(s1, preset("realtime"))
    head = torch.nonzero(s1.template.parts == S.PARTS.index("head")).squeeze(1)
    assert len(sess.silhouette_faces) < len(s1.template.faces)
    assert not torch.isin(sess.silhouette_faces, head).any()
    start, mask, cam = _ego_case(s1, shift=(0.0, 0.0, 0.0))
    rc = RenderCameras.from_cameras([cam])
    with_head = render_silhouettes(torch.from_numpy(start), s1.template.faces, rc)[0].numpy() >= 0.5
    without = render_silhouettes(torch.from_numpy(start), sess.silhouette_faces, rc)[0].numpy() >= 0.5
    assert iou(without, mask) > 0.99 > 0.8 > iou(with_head, mask)  # the head fills the top of the fisheye


def test_a_frame_whose_silhouette_already_agrees_is_not_optimised(s1):
    start, mask, cam = _ego_case(s1, shift=(0.0, 0.0, 0.0))
    runs = {}
    for gate in (1.0, 0.9, 0.0):
        sess = EgoDeformerSession(s1, preset("realtime", refine_every=1, refine_below_iou=gate, spread_iterations=False))
        runs[gate] = [sess.step(start, mask, cam).iterations for _ in range(3)]
        runs[gate].append(sess.step(start, np.zeros_like(mask), cam).iterations)  # nothing agrees with an empty target
    assert runs[1.0] == [3, 3, 3, 3]  # no gate
    assert runs[0.9] == [3, 0, 0, 3]  # the first frame always optimises; then only where the silhouette disagrees
    assert runs[0.0] == [3, 0, 0, 0]
