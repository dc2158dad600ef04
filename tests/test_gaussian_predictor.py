"""GaussianPredictor: UV geometry of a sphere, the UNet's shape contract, training, export parity."""

from __future__ import annotations

import json

import numpy as np
import onnxruntime as ort
import pytest
import torch

from egoavatar.bundle import AvatarBundle
from egoavatar.errors import InvalidInputError
from egoavatar.gaussian_predictor import (
    FLOAT_NODES,
    INT8_COMPONENT,
    OUT_CHANNELS,
    PRESETS,
    GaussianConfig,
    GaussianPredictor,
    GaussianPredictorNet,
    TexelTable,
    assemble,
    export_onnx,
    int8_component,
    normal_map,
    quantize_onnx,
    root_position,
    texel_geometry,
)


def uv_sphere(n_lat: int = 24, n_lon: int = 48, radius: float = 0.3):
    """A latitude-longitude sphere with an equirectangular atlas (seam duplicated), per-corner UVs."""
    lat = np.linspace(0, np.pi, n_lat + 1)
    lon = np.linspace(0, 2 * np.pi, n_lon + 1)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    v = radius * np.stack([np.sin(la) * np.cos(lo), np.cos(la), np.sin(la) * np.sin(lo)], -1).reshape(-1, 3)
    uv = np.stack([lo / (2 * np.pi), 1 - la / np.pi], -1).reshape(-1, 2) * 0.98 + 0.01
    idx = np.arange(len(v)).reshape(n_lat + 1, n_lon + 1)
    faces = []
    for i in range(n_lat):
        for j in range(n_lon):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            faces += [[a, c, b], [a, d, c]]  # outward winding
    faces = np.array(faces)
    area = np.linalg.norm(np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]]), axis=1)
    faces = faces[area > 1e-12]  # the poles' degenerate triangles
    return v.astype(np.float32), faces, uv[faces].astype(np.float32)


def test_uv_normal_map_of_a_sphere_is_radial():
    v, faces, uv = uv_sphere()
    table = TexelTable.from_mesh(uv, faces, v, np.zeros(len(faces), bool), 64)
    assert len(table.face) > 0.8 * 64 * 64 * 0.96  # the atlas covers nearly the whole square
    pos, n, q = texel_geometry(torch.from_numpy(v)[None], torch.from_numpy(faces), table)
    radial = torch.nn.functional.normalize(pos[0], dim=-1)
    cos = (n[0] * radial).sum(-1)
    assert cos.min() > 0.97 and cos.mean() > 0.999  # outward, and radial up to the facets
    # the normal map puts each texel's normal at its (row, col); v = 1 - lat / pi, so the top rows are the north
    nm = normal_map(n, table)[0]
    assert nm.shape == (3, 64, 64)
    r, c = int(table.rows[0]), int(table.cols[0])
    np.testing.assert_allclose(nm[:, r, c], n[0, 0], atol=1e-7)
    top, bottom = nm[1, 2:6][nm[1, 2:6] != 0], nm[1, -6:-2][nm[1, -6:-2] != 0]
    assert top.mean() > 0.95 and bottom.mean() < -0.95
    # the rotation's third column is the normal
    import roma

    R = roma.unitquat_to_rotmat(torch.cat([q[0, :, 1:], q[0, :, :1]], -1))
    np.testing.assert_allclose(R[..., 2], n[0], atol=1e-5)


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize("width", [0.125, 0.25])
def test_unet_shape_contract_at_every_preset(preset, width):
    R = PRESETS[preset] if preset != "quality" else 64  # the 512 preset's contract, at a size a CPU test affords
    net = GaussianPredictorNet(GaussianConfig(uv_resolution=R, width=width)).eval()
    x = torch.randn(2, 3, R, R)
    with torch.no_grad():
        out = net(x, torch.randn(2, 3))
    assert net.unet.inc[0].in_channels == 3 + 3  # normal map + root position
    assert out.shape == (2, OUT_CHANNELS, R, R) and OUT_CHANNELS == 3 + 4 + 48 + 3 + 1


def test_assembled_gaussians_start_on_the_surface(s1):
    cfg = GaussianConfig(uv_resolution=64, width=0.125)
    table = TexelTable.build(s1, 64)
    v = s1.template.vertices[None]
    pos, n, q = texel_geometry(v, s1.template.faces, table)
    net = GaussianPredictorNet(cfg).eval()
    with torch.no_grad():
        g = assemble(net(normal_map(n, table), torch.zeros(1, 3)), table, pos, q, cfg)
    assert (g["means"] - pos).norm(dim=-1).max() < cfg.max_offset_m
    assert torch.allclose(g["quats"].norm(dim=-1), torch.ones(1, len(table.face)), atol=1e-5)
    assert (g["opacities"] > 0.9).all() and (g["scales"] > 0).all()
    assert g["sh"].shape == (1, len(table.face), 16, 3)
    assert int(table.is_head.sum()) > 0 and not bool(table.is_head.all())


def test_root_position_is_the_world_root(s1):
    theta = np.zeros(54, np.float32)
    theta[:3] = [0.5, 0.0, -0.2]
    np.testing.assert_allclose(root_position(theta, s1), s1.joint_centers[0].numpy() + theta[:3], atol=1e-6)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path_factory.mktemp("gp") / "ds"
    cmd = [sys.executable, "-m", "egoavatar.cli.main", "studio", "capture", "--subject", "s1", "--sequence",
           "train_nohmd", "--frames", "4", "--views", "2", "--size", "64", "--out", str(out)]
    subprocess.run(cmd, check=True, cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True)
    return out


def test_tiny_training_lowers_the_loss_and_resumes(tiny_dataset, tmp_path):
    from egoavatar.training.gaussian_predictor import TrainConfig, train

    gcfg = GaussianConfig(uv_resolution=64, width=0.125)
    meta = train("s1", tiny_dataset, tmp_path / "run", gcfg,
                 TrainConfig(minutes=5, max_steps=30, views_per_step=2, eval_every=10, checkpoint_every=10,
                             val_fraction=0.25, val_pairs=2))
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    losses = state["losses"]
    assert meta["steps"] == 30 and len(losses) == 30
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5]), (losses[:5], losses[-5:])
    assert (tmp_path / "run" / "loss.png").stat().st_size > 1000
    assert json.loads((tmp_path / "run" / "train.json").read_text())["steps"] == 30
    # resume continues from the checkpoint instead of starting over
    meta2 = train("s1", tiny_dataset, tmp_path / "run", gcfg,
                  TrainConfig(minutes=5, max_steps=35, views_per_step=2, eval_every=10, checkpoint_every=10,
                              val_fraction=0.25, val_pairs=2))
    assert meta2["steps"] == 35
    with pytest.raises(ValueError, match="trained with"):
        train("s1", tiny_dataset, tmp_path / "run", GaussianConfig(uv_resolution=32, width=0.125), TrainConfig())


def test_body_finetune_keeps_the_head_of_the_nohmd_model(s1, tiny_dataset, tmp_path):
    """The paper's training scheme: the body fine-tuned on train_hmd, the head held to the train_nohmd model."""
    import subprocess
    import sys
    from pathlib import Path

    from egoavatar.errors import InvalidInputError
    from egoavatar.training.gaussian_predictor import TrainConfig, load_net, train

    hmd = tmp_path / "hmd"
    subprocess.run([sys.executable, "-m", "egoavatar.cli.main", "studio", "capture", "--subject", "s1", "--sequence",
                    "train_hmd", "--frames", "4", "--views", "2", "--size", "64", "--out", str(hmd)],
                   check=True, cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True)
    gcfg = GaussianConfig(uv_resolution=64, width=0.125)
    small = dict(views_per_step=2, eval_every=10, checkpoint_every=10, val_fraction=0.25, val_pairs=2)
    train("s1", tiny_dataset, tmp_path / "nohmd", gcfg, TrainConfig(minutes=5, max_steps=10, **small))
    init = tmp_path / "nohmd" / "checkpoint.pt"
    with pytest.raises(InvalidInputError, match="needs init"):
        train("s1", hmd, tmp_path / "x", gcfg, TrainConfig(body_only=True))
    with pytest.raises(InvalidInputError, match="trained with"):
        train("s1", hmd, tmp_path / "x", GaussianConfig(uv_resolution=32, width=0.125), TrainConfig(init=str(init)))
    table = TexelTable.build(s1, 64)
    v = torch.from_numpy(np.load(hmd / "meshes.npz")["template_vertices"][:1])
    nmap = normal_map(texel_geometry(v, s1.template.faces, table)[1], table)
    idx = table.rows * 64 + table.cols

    def drift(w_anchor: float, name: str) -> tuple[float, float]:
        """Mean |raw change| on the head texels and on the body texels after a body fine-tune."""
        train("s1", hmd, tmp_path / name, gcfg, TrainConfig(minutes=5, max_steps=12, lr=3e-3, lr_base=3e-2,
                                                            init=str(init), body_only=True, w_head_anchor=w_anchor,
                                                            **small))
        a, b = load_net(init), load_net(tmp_path / name / "checkpoint.pt")
        with torch.no_grad():
            d = (b(nmap, torch.zeros(1, 3)) - a(nmap, torch.zeros(1, 3))).abs().flatten(2)[0][:, idx].mean(0)
        return float(d[table.is_head].mean()), float(d[~table.is_head].mean())

    head_free, body_free = drift(0.0, "free")
    head_anchored, body_anchored = drift(20.0, "anchored")
    assert body_anchored > 0.2 * body_free  # the body still learns
    assert head_anchored < 0.5 * head_free, (head_anchored, head_free)  # the head stays the nohmd model's


def test_onnx_export_parity(s1, tmp_path):
    cfg = GaussianConfig(uv_resolution=64, width=0.125)
    net = GaussianPredictorNet(cfg).eval()
    with torch.no_grad():
        net.base.normal_()  # a trained-looking base map must survive the export
    path = export_onnx(net, tmp_path / "gp.onnx")
    x, r = torch.randn(1, 3, 64, 64), torch.randn(1, 3)
    with torch.no_grad():
        ref = net(x, r).numpy()
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
        None, {"normals": x.numpy(), "root": r.numpy()})[0]
    np.testing.assert_allclose(got, ref, atol=1e-4)
    gp = GaussianPredictor(s1, path)
    assert gp.cfg == cfg
    g = gp.predict(s1.template.vertices.numpy(), np.zeros(3))
    assert g["means"].shape == (len(gp.table.face), 3)


def test_texture_only_baseline_is_a_view_independent_surface_texture(s1):
    cfg = GaussianConfig(uv_resolution=64, width=0.125, texture_only=True)
    table = TexelTable.build(s1, 64)
    pos, n, q = texel_geometry(s1.template.vertices[None], s1.template.faces, table)
    net = GaussianPredictorNet(cfg).eval()
    with torch.no_grad():
        net.base.normal_()
        g = assemble(net(normal_map(n, table), torch.zeros(1, 3)), table, pos, q, cfg)
    assert torch.equal(g["means"], pos) and torch.equal(g["quats"], q)
    assert (g["sh"][:, :, 1:] == 0).all() and (g["sh"][:, :, 0] != 0).any()  # colour only, no view dependence
    assert g["scales"].shape == pos.shape and (g["opacities"] == 0.99).all()


def test_without_head_drops_exactly_the_head_texels(s1):
    table = TexelTable.build(s1, 64)
    pos, n, q = texel_geometry(s1.template.vertices[None], s1.template.faces, table)
    cfg = GaussianConfig(uv_resolution=64, width=0.125)
    with torch.no_grad():
        g = {k: v[0] for k, v in assemble(GaussianPredictorNet(cfg)(normal_map(n, table), torch.zeros(1, 3)),
                                          table, pos, q, cfg).items()}
    from egoavatar.gaussian_predictor import without_head

    h = without_head(g, table)
    assert len(h["means"]) == int((~table.is_head).sum()) < len(g["means"])
    head_top = float(pos[0][table.is_head][:, 1].min())
    assert float(h["means"][:, 1].max()) < float(g["means"][:, 1].max())  # the crown is gone
    assert head_top > 1.3  # the head texels are the head's (template height ~1.7 m)


def test_media_command_writes_an_orbit_and_a_contact_sheet(tiny_dataset, tmp_path):
    import av
    import cv2
    from typer.testing import CliRunner

    from egoavatar.cli.main import app

    r = CliRunner().invoke(app, ["gaussians", "media", "--dataset", str(tiny_dataset), "--out", str(tmp_path),
                                 "--frames", "3", "--stride", "1", "--size", "64"])
    assert r.exit_code == 0, r.output
    with av.open(str(tmp_path / "gaussian_predictor_s1_orbit.mp4")) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 3 and frames[0].shape == (64, 64, 3) and frames[0].mean() > 1  # the avatar, not black
    sheet = cv2.imread(str(tmp_path / "gaussian_predictor_s1_holdout.png"))
    assert sheet.shape == (6 * 64, 2 * 64, 3)  # 3 frames × (ground truth, ours) rows, the dataset's 2 views


def test_the_body_stays_opaque_at_four_times_the_resolution(s1):
    """Splats tile the surface (opacity floor, texel-sized tangential scales): coverage does not rely on the
    screen-space low-pass, so a view 4× finer than training still sees an opaque body."""
    import cv2

    from egoavatar.gaussian_predictor import render_gaussians
    from egoavatar.views import named_view

    cfg = GaussianConfig(uv_resolution=128, width=0.125)
    table = TexelTable.build(s1, 128)
    pos, n, q = texel_geometry(s1.template.vertices[None], s1.template.faces, table)
    net = GaussianPredictorNet(cfg).eval()
    with torch.no_grad():
        net.base[:, 55:59] = -10.0  # what free training drifted to: tiny splats, low opacity
        g = {k: v[0] for k, v in assemble(net(normal_map(n, table), torch.zeros(1, 3)), table, pos, q, cfg).items()}
    root = s1.joint_centers[0].numpy()
    _, a_lo = render_gaussians(g, named_view("front", root, 0, size=96))
    _, a_hi = render_gaussians(g, named_view("front", root, 0, size=384))
    inside = cv2.resize((a_lo.numpy() > 0.5).astype(np.uint8), (384, 384), interpolation=cv2.INTER_NEAREST) > 0
    inside = cv2.erode(inside.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0  # away from the contour
    assert inside.sum() > 2000
    assert a_hi.numpy()[inside].mean() > 0.9, a_hi.numpy()[inside].mean()


def test_training_with_user_vgg19_weights_turns_id_mrf_on(tiny_dataset, tmp_path):
    from egoavatar.errors import NotFoundError
    from egoavatar.perceptual import VGG19Features
    from egoavatar.training.gaussian_predictor import TrainConfig, train

    vgg = tmp_path / "vgg19.pth"
    torch.save({f"features.{k}": v for k, v in VGG19Features().features.state_dict().items()}, vgg)
    gcfg = GaussianConfig(uv_resolution=32, width=0.125)
    small = dict(minutes=5, max_steps=2, views_per_step=1, eval_every=2, checkpoint_every=2, val_fraction=0.25,
                 val_pairs=1)
    plain = train("s1", tiny_dataset, tmp_path / "plain", gcfg, TrainConfig(**small))
    with_idmrf = train("s1", tiny_dataset, tmp_path / "idmrf", gcfg, TrainConfig(idmrf_weights=str(vgg), **small))
    assert plain["idmrf"].startswith("off") and with_idmrf["idmrf"].startswith("on")
    assert with_idmrf["final_loss"] > plain["final_loss"]  # same seed and steps: the extra term adds to the loss
    with pytest.raises(NotFoundError):
        train("s1", tiny_dataset, tmp_path / "x", gcfg, TrainConfig(idmrf_weights=str(tmp_path / "none.pth"), **small))


def test_the_inference_kernels_match_the_differentiable_definition(s1, tmp_path):
    """predict() runs the texel geometry and assembly as numba kernels; training's torch definition is the reference."""
    cfg = GaussianConfig(uv_resolution=64, width=0.125)
    net = GaussianPredictorNet(cfg).eval()
    with torch.no_grad():
        net.base.normal_(std=2.0)  # raw maps well inside every clamp, tanh and sigmoid range and past them
    gp = GaussianPredictor(s1, export_onnx(net, tmp_path / "gp.onnx"))
    theta = s1.named_pose("apose")[None].clone()
    theta[0, 7:] += torch.linspace(-0.3, 0.3, theta.shape[1] - 7)  # a posed, bent body
    with torch.no_grad():
        verts = s1.pose(theta)
    root = np.array([0.1, 0.9, -0.2], np.float32)
    got = gp.predict(verts[0].numpy(), root)
    pos, n, q = texel_geometry(verts, s1.template.faces, gp.table)
    raw = gp.session.run(None, {"normals": normal_map(n, gp.table).numpy(), "root": root[None]})[0]
    ref = assemble(torch.from_numpy(raw), gp.table, pos, q, cfg)
    for k in ("means", "scales", "opacities", "sh"):
        np.testing.assert_allclose(got[k].numpy(), ref[k][0].numpy(), atol=2e-6, rtol=1e-5, err_msg=k)
    dot = (got["quats"] * ref["quats"][0]).sum(-1).abs()  # q and -q are one rotation
    assert float((1 - dot).abs().max()) < 1e-5


def test_views_of_one_size_render_together_as_they_would_one_at_a_time(s1):
    from egoavatar.gaussian_predictor import render_gaussians, render_gaussians_views
    from egoavatar.headset import ego_camera
    from egoavatar.views import REST_ROOT, named_view

    table = TexelTable.build(s1, 64)
    pos, n, q = texel_geometry(s1.template.vertices[None], s1.template.faces, table)
    cfg = GaussianConfig(uv_resolution=64, width=0.125)
    net = GaussianPredictorNet(cfg).eval()
    with torch.no_grad():
        net.base.normal_(0.0, 0.5)
        g = {k: v[0] for k, v in assemble(net(normal_map(n, table), torch.zeros(1, 3)), table, pos, q, cfg).items()}
    ego = ego_camera(0.25)
    ego.world_to_camera = named_view("front", REST_ROOT, 0).world_to_camera
    cams = [named_view("front", REST_ROOT, 0), ego, named_view("orbit", REST_ROOT, 7), named_view("front", REST_ROOT, 0, size=64)]
    together = render_gaussians_views(g, cams)
    for cam, (rgb, alpha) in zip(cams, together, strict=True):
        one_rgb, one_alpha = render_gaussians(g, cam)
        assert rgb.shape == (cam.height, cam.width, 3) and rgb.max() > 0.05
        assert torch.equal(rgb, one_rgb) and torch.equal(alpha, one_alpha)
    assert not torch.equal(together[0][0], together[2][0])  # two cameras, two images


def _bent_poses(s1, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    theta = s1.named_pose("apose")[None].repeat(n, 1)
    theta[:, 7:] += 0.3 * (2 * torch.rand(n, theta.shape[1] - 7, generator=g) - 1)
    with torch.no_grad():
        return s1.pose(theta)


def test_int8_quantisation_keeps_the_output_layer_in_float_and_stays_close(s1, tmp_path):
    """Issue #25: the realtime preset's int8 GaussianPredictor (convolutions in int8 but the output layer)."""
    import onnx

    cfg = GaussianConfig(uv_resolution=64, width=0.125)
    torch.manual_seed(0)
    net = GaussianPredictorNet(cfg).eval()
    with torch.no_grad():
        net.unet.outc.weight.normal_(std=0.3)  # outputs that depend on the input (a fresh net's are ~0 + base)
    src = export_onnx(net, tmp_path / "gp.onnx")
    gp = GaussianPredictor(s1, src)
    root = np.array([0.0, 0.9, 0.0], np.float32)
    feeds = [gp.inputs(v.numpy(), root)[0] for v in _bent_poses(s1, 6, seed=1)]
    dst = quantize_onnx(src, tmp_path / "gp_int8.onnx", feeds)
    assert GaussianPredictor(s1, dst).cfg == cfg  # the config (metadata) travels along
    graph = onnx.load(str(dst)).graph
    convs = {n.name: n for n in graph.node if n.op_type == "Conv"}
    produced_by = {o: n for n in graph.node for o in n.output}
    quantized = {name for name, n in convs.items() if n.input[1] in produced_by
                 and produced_by[n.input[1]].op_type == "DequantizeLinear"}
    assert set(FLOAT_NODES) <= set(convs) and not quantized & set(FLOAT_NODES)
    assert quantized == set(convs) - set(FLOAT_NODES)  # every other convolution has int8 weights
    test = gp.inputs(_bent_poses(s1, 1, seed=2)[0].numpy(), root)[0]  # a pose outside the calibration
    ref = gp.session.run(None, test)[0]
    got = GaussianPredictor(s1, dst).session.run(None, test)[0]
    dyn = ref - net.base.detach().numpy()  # the UNet's part (the base map is a float constant in both)
    err = np.abs(got - ref)
    assert err.max() < 0.05 * np.abs(dyn).max() and err.mean() < 0.01 * np.abs(dyn).max(), (err.max(), np.abs(dyn).max())


def test_the_realtime_preset_runs_the_int8_model_only_while_it_matches_the_float_one():
    m = {"components": {"gaussian_predictor": {"sha256": "aa"}, INT8_COMPONENT: {"source_sha256": "aa"}}}
    assert int8_component(m) == INT8_COMPONENT
    m["components"]["gaussian_predictor"]["sha256"] = "bb"  # the float model re-exported since: stale
    assert int8_component(m) == "gaussian_predictor"
    assert int8_component({"components": {"gaussian_predictor": {"sha256": "aa"}}}) == "gaussian_predictor"
    bundle = AvatarBundle.open("s1")  # the committed bundle: its int8 model is the current float model's
    assert int8_component(bundle.manifest) == INT8_COMPONENT
    assert GaussianPredictor.from_bundle(bundle, preset="realtime").session.get_modelmeta().custom_metadata_map["config"] \
        == GaussianPredictor.from_bundle(bundle).session.get_modelmeta().custom_metadata_map["config"]  # its config kept
    with pytest.raises(InvalidInputError, match="preset"):
        GaussianPredictor.from_bundle(bundle, preset="fast")
