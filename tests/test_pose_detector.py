"""EgoPoseDetector: soft-argmax, crop/ray geometry, camera->world, ONNX parity, training, bad input."""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from egoavatar.cameras import Camera, project_fisheye_np
from egoavatar.character.skeleton import KEYPOINT_MIRROR, KEYPOINT_NAMES
from egoavatar.errors import ArtifactError, InvalidInputError
from egoavatar.evaluation.pose import eval_pose
from egoavatar.headset import ego_camera
from egoavatar.pose_detector import (
    HEATMAP_STRIDE,
    NUM_JOINTS,
    CropSpec,
    EgoPoseDetector,
    NetConfig,
    PoseNet,
    camera_to_world_points,
    model_metadata,
    peak_mass,
    ray_map,
    sample_rays,
    soft_argmax_2d,
)
from egoavatar.training import pose_detector as T

SMALL = NetConfig(size=64, widths=(8, 16, 32), blocks=(1, 1), transformer_layers=1, heads=2, decoder=16)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Small tensors: one intra-op thread (OpenMP spinning on a busy 2-core machine costs 30×)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _crop_camera(size: int) -> Camera:
    cam = ego_camera(0.25)
    return CropSpec.for_camera(cam, size).crop_camera(cam)


def _points_in_view(n: int, rng: np.random.Generator) -> np.ndarray:  # [n, 3] in front of the ego camera
    return np.stack([rng.uniform(-0.4, 0.4, n), rng.uniform(-0.4, 0.4, n), rng.uniform(0.3, 1.2, n)], -1)


# ----------------------------------------------------------------------------- differentiable pieces
@pytest.mark.parametrize("shape", [(1, 1, 16, 16), (2, 3, 24, 20)])
def test_soft_argmax_recovers_a_planted_peak(shape):
    B, J, H, W = shape
    rng = np.random.default_rng(0)
    centres = np.stack([rng.uniform(3, W - 4, (B, J)), rng.uniform(3, H - 4, (B, J))], -1)
    ys, xs = np.mgrid[0:H, 0:W]
    d2 = (xs - centres[..., 0, None, None]) ** 2 + (ys - centres[..., 1, None, None]) ** 2
    logits = torch.tensor(-d2 / (2 * 0.8**2))  # log of a Gaussian: its mean is the planted sub-pixel centre
    xy, prob = soft_argmax_2d(logits)
    torch.testing.assert_close(xy, torch.tensor(centres), atol=1e-3, rtol=0)
    torch.testing.assert_close(prob.sum((-1, -2)), torch.ones(B, J, dtype=prob.dtype))
    # an integer peak: exact, and its 3×3 window holds nearly all the mass
    one = torch.full((1, 1, H, W), -50.0, dtype=torch.float64)
    one[0, 0, 5, 7] = 50.0
    xy1, p1 = soft_argmax_2d(one)
    torch.testing.assert_close(xy1[0, 0], torch.tensor([7.0, 5.0], dtype=torch.float64))
    assert float(peak_mass(p1)) == pytest.approx(1.0)
    assert float(peak_mass(torch.full((1, 1, H, W), 1.0 / (H * W)))) == pytest.approx(9.0 / (H * W))


def test_soft_argmax_is_differentiable():
    logits = torch.randn(1, 2, 8, 8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: soft_argmax_2d(x)[0], (logits,))


# ----------------------------------------------------------------------------- crop and ray geometry
@pytest.mark.parametrize("scale,size", [(0.25, 256), (0.5, 256), (0.25, 128)])
def test_crop_keeps_the_fisheye_projection_consistent(scale, size):
    cam = ego_camera(scale)
    spec = CropSpec.for_camera(cam, size)
    crop_cam = spec.crop_camera(cam)
    X = _points_in_view(50, np.random.default_rng(1))
    uv = project_fisheye_np(X, cam.K, cam.D)
    np.testing.assert_allclose(spec.to_crop(uv), project_fisheye_np(X, crop_cam.K, crop_cam.D), atol=1e-9)
    np.testing.assert_allclose(spec.to_original(spec.to_crop(uv)), uv, atol=1e-9)
    np.testing.assert_allclose(crop_cam.K[:2, 2], [(size - 1) / 2] * 2)  # principal point in the crop's centre
    # a bright square in the image lands where to_crop says
    img = np.zeros((cam.height, cam.width, 3), np.uint8)
    u, v = round(cam.K[0, 2]) + 20, round(cam.K[1, 2]) - 12
    img[v - 4:v + 4, u - 4:u + 4] = 255
    crop = spec.crop(img).astype(np.float64).mean(-1)
    ys, xs = np.nonzero(crop > 0)
    w = crop[ys, xs]
    centre = np.array([(xs * w).sum(), (ys * w).sum()]) / w.sum()
    np.testing.assert_allclose(centre, spec.to_crop(np.array([u - 0.5, v - 0.5])), atol=0.05)
    # a map over the crop goes back onto the original image at the same place
    back = spec.uncrop(crop / 255.0, cam.width, cam.height)
    assert back.shape == (cam.height, cam.width)
    ys, xs = np.nonzero(back > 0.5)
    assert abs(xs.mean() - (u - 0.5)) < 1.0 and abs(ys.mean() - (v - 0.5)) < 1.0


def test_ray_map_lifts_pixels_back_to_3d():
    crop_cam = _crop_camera(256)
    rays = torch.from_numpy(ray_map(crop_cam))
    assert rays.shape == (3, 256 // HEATMAP_STRIDE, 256 // HEATMAP_STRIDE)
    X = _points_in_view(200, np.random.default_rng(2))
    uv = project_fisheye_np(X, crop_cam.K, crop_cam.D)
    xy = torch.tensor((uv + 0.5) / HEATMAP_STRIDE - 0.5, dtype=torch.float32)[None]
    lifted = sample_rays(rays, xy)[0].double().numpy() * np.linalg.norm(X, axis=-1, keepdims=True)
    err = np.linalg.norm(lifted - X, axis=-1)
    assert err.max() < 0.004  # bilinear interpolation of the 64² ray map: < 4 mm up to 1.3 m
    assert err.mean() < 0.001


def test_camera_to_world_points():
    a = np.deg2rad(90.0)
    c2w = np.eye(4)
    c2w[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    c2w[:3, 3] = [1.0, 2.0, 3.0]
    p = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(camera_to_world_points(p, c2w), [[2.0, 2.0, 3.0], [1.0, 2.0, 2.0]], atol=1e-12)
    batch = np.random.default_rng(3).normal(size=(4, NUM_JOINTS, 3))
    poses = np.stack([c2w] * 4)
    back = camera_to_world_points(camera_to_world_points(batch, poses), np.linalg.inv(c2w))
    np.testing.assert_allclose(back, batch, atol=1e-12)
    with pytest.raises(InvalidInputError):
        camera_to_world_points(p, np.eye(3))
    bad = c2w.copy()
    bad[0, 3] = np.nan
    with pytest.raises(InvalidInputError):
        camera_to_world_points(p, bad)


# ----------------------------------------------------------------------------- export and inference
def _save_checkpoint(path, net: PoseNet, crop_cam: Camera) -> None:
    torch.save({"model": net.state_dict(), "meta": model_metadata(crop_cam, net.cfg, 1.0)}, path)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A randomly initialised 128² detector, exported to ONNX."""
    d = tmp_path_factory.mktemp("pose")
    crop_cam = _crop_camera(128)
    torch.manual_seed(0)
    net = PoseNet(crop_cam, NetConfig(size=128)).eval()
    with torch.no_grad():  # non-trivial batch-norm statistics
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    _save_checkpoint(d / "net.pt", net, crop_cam)
    onnx_path = T.export_onnx(d / "net.pt", d / "net.onnx", d / "net.safetensors")
    return net, onnx_path, d


def test_torch_and_onnx_outputs_agree(exported):
    net, onnx_path, _ = exported
    x = torch.rand(2, 3, 128, 128, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        ref = [t.numpy() for t in net(x)]
    det = EgoPoseDetector(onnx_path, threads=1)
    got = det.run(x.numpy())
    for name, r in zip(("joints_cam", "confidence", "silhouette", "uv", "distance"), ref, strict=True):
        assert got[name].shape == r.shape, name
        scale = 256.0 if name == "uv" else 1.0  # pixels: float32 resolution at ~100 px
        np.testing.assert_allclose(got[name], r, atol=1e-4 * scale, rtol=0, err_msg=name)
    assert onnx_path.stat().st_size < 4e6
    state, cfg, _ = T.load_weights(onnx_path.with_suffix(".safetensors"))
    assert cfg == net.cfg and all(torch.equal(state[k], v) for k, v in net.state_dict().items())


def test_the_flip_test_makes_the_detector_exactly_mirror_equivariant(exported):
    """Detecting the mirrored crop gives the mirrored detections (x negated, left/right swapped, silhouette
    flipped); one network pass is not (random weights), so this fails if the merge is wrong or skipped."""
    _, onnx_path, _ = exported
    x = np.random.default_rng(6).random((2, 3, 128, 128), dtype=np.float32)
    perm = np.asarray(KEYPOINT_MIRROR)

    def mirrored(o):
        uv = o["uv"][:, perm].copy()
        uv[..., 0] = 127 - uv[..., 0]
        return {"joints_cam": o["joints_cam"][:, perm] * [-1, 1, 1], "confidence": o["confidence"][:, perm],
                "silhouette": o["silhouette"][..., ::-1], "uv": uv, "distance": o["distance"][:, perm]}

    flip = EgoPoseDetector(onnx_path, threads=1)
    assert flip.flip_test
    a, b = flip.infer(x), mirrored(flip.infer(np.ascontiguousarray(x[..., ::-1])))
    for name in ("joints_cam", "confidence", "silhouette", "uv", "distance"):
        assert a[name].shape == b[name].shape, name
        np.testing.assert_allclose(a[name], b[name], atol=2e-5 * (128 if name == "uv" else 1), err_msg=name)
    one = EgoPoseDetector(onnx_path, threads=1, flip_test=False)
    single = one.infer(x)
    for name in ("joints_cam", "silhouette"):
        np.testing.assert_array_equal(single[name], one.run(x)[name])
    assert np.abs(single["joints_cam"] - mirrored(one.infer(np.ascontiguousarray(x[..., ::-1])))["joints_cam"]).max() > 1e-3
    # the merge is the mean of the two halves
    np.testing.assert_allclose(a["joints_cam"], 0.5 * (single["joints_cam"] + mirrored(one.run(
        np.ascontiguousarray(x[..., ::-1])))["joints_cam"]), atol=1e-5)


def test_detect_on_an_ego_frame(exported):
    _, onnx_path, _ = exported
    det = EgoPoseDetector(onnx_path, threads=1)
    for scale in (0.25, 0.5):  # the same rig at two image sizes crops to the same camera
        cam = ego_camera(scale)
        img = np.random.default_rng(5).integers(0, 255, (cam.height, cam.width, 3), dtype=np.uint8)
        c2w = np.eye(4)
        c2w[:3, 3] = [0.1, 1.6, -0.2]
        d = det.detect(img, cam, c2w)
        assert d.joints_cam.shape == (NUM_JOINTS, 3) and d.confidence.shape == (NUM_JOINTS,)
        assert d.silhouette.shape == (cam.height, cam.width) and d.silhouette.dtype == np.float32
        assert d.silhouette.min() >= 0.0 and d.silhouette.max() <= 1.0
        assert ((d.confidence >= 0) & (d.confidence <= 1)).all()
        np.testing.assert_allclose(d.joints_world, d.joints_cam + c2w[:3, 3], atol=1e-9)
        assert d.uv.shape == (NUM_JOINTS, 2)


def test_detect_rejects_bad_input(exported, tmp_path):
    _, onnx_path, _ = exported
    det = EgoPoseDetector(onnx_path)
    cam = ego_camera(0.25)
    img = np.zeros((cam.height, cam.width, 3), np.uint8)
    with pytest.raises(InvalidInputError, match="uint8"):
        det.detect(img.astype(np.float32), cam)
    with pytest.raises(InvalidInputError, match="uint8"):
        det.detect(np.full(img.shape, np.nan, np.float64), cam)
    with pytest.raises(InvalidInputError, match="RGB"):
        det.detect(img[..., 0], cam)
    with pytest.raises(InvalidInputError, match="ego camera"):
        det.detect(img[:, :-2], cam)
    nan_pose = np.eye(4)
    nan_pose[1, 3] = np.nan
    with pytest.raises(InvalidInputError):
        det.detect(img, cam, nan_pose)
    other = Camera("ego", cam.model, cam.width, cam.height, cam.K * [[1.2], [1.2], [1]], np.eye(4), cam.D, cam.fov_deg)
    with pytest.raises(InvalidInputError, match="intrinsics"):
        det.detect(img, other)
    with pytest.raises(ArtifactError):
        EgoPoseDetector(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ArtifactError):
        EgoPoseDetector(tmp_path / "junk.onnx")


# ----------------------------------------------------------------------------- training
def _synthetic_batch(n: int, size: int, seed: int) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    crop_cam = _crop_camera(size)
    X = _points_in_view(n * NUM_JOINTS, rng).reshape(n, NUM_JOINTS, 3)
    uv = project_fisheye_np(X, crop_cam.K, crop_cam.D)
    img = np.zeros((n, size, size, 3), np.float32)
    sil = np.zeros((n, size // 2, size // 2), np.float32)
    for i in range(n):
        for j, (u, v) in enumerate(uv[i]):
            cv2.circle(img[i], (round(u), round(v)), 2, (j / NUM_JOINTS, 1 - j / NUM_JOINTS, X[i, j, 2]), -1)
        cv2.circle(sil[i], (size // 4, size // 4), size // 8 + 2 * i, 1.0, -1)
    return {"image": torch.from_numpy(img).permute(0, 3, 1, 2), "silhouette": torch.from_numpy(sil)[:, None],
            "joints": torch.tensor(X, dtype=torch.float32), "uv": torch.tensor(uv, dtype=torch.float32)}


def test_a_tiny_training_run_lowers_the_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    net = PoseNet(_crop_camera(64), SMALL)
    batch = _synthetic_batch(4, 64, seed=6)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    net.eval()
    with torch.no_grad():
        before, parts0 = T.pose_loss(net, batch)
    for _ in range(40):
        T.train_step(net, opt, batch)
    net.eval()
    with torch.no_grad():
        after, parts1 = T.pose_loss(net, batch)
    assert float(after) < 0.6 * float(before), (parts0, parts1)
    assert parts1["joints_m"] < parts0["joints_m"]


def test_augmentation_rotation_keeps_projection_consistent():
    size = 64
    batch = _synthetic_batch(3, size, seed=7)
    out = T.augment(batch, torch.Generator().manual_seed(0), 25.0, size)
    crop_cam = _crop_camera(size)
    uv = project_fisheye_np(out["joints"].double().numpy(), crop_cam.K, crop_cam.D)
    np.testing.assert_allclose(uv, out["uv"].numpy(), atol=1e-3)


def test_mirror_flips_image_joints_and_sides_consistently():
    size = 64
    batch = _synthetic_batch(8, size, seed=8)
    crop_cam = _crop_camera(size)
    assert T.mirror_is_exact(crop_cam)
    perm = T.mirror_permutation()
    names = list(KEYPOINT_NAMES)
    assert names[perm[names.index("left_wrist")]] == "right_wrist" and names[perm[names.index("neck")]] == "neck"
    assert sorted(perm.tolist()) == list(range(NUM_JOINTS)) and (perm[perm] == np.arange(NUM_JOINTS)).all()
    out = T.augment(batch, torch.Generator().manual_seed(1), 0.0, size, mirror=True)
    flipped = ~torch.isclose(out["joints"], batch["joints"]).all(-1).all(-1)
    assert 0 < int(flipped.sum()) < 8  # some frames flipped, some not
    uv = project_fisheye_np(out["joints"].double().numpy(), crop_cam.K, crop_cam.D)
    np.testing.assert_allclose(uv, out["uv"].numpy(), atol=1e-3)
    i = int(torch.nonzero(flipped)[0])
    # the silhouette and the image follow: the flipped image's joint j sits where the original's partner was drawn
    np.testing.assert_array_equal(out["silhouette"][i, 0].numpy(), batch["silhouette"][i, 0].flip(-1).numpy())
    j = names.index("left_wrist")
    u, v = np.round(out["uv"][i, j].numpy()).astype(int)
    u0, v0 = np.round(batch["uv"][i, perm[j]].numpy()).astype(int)
    assert abs(u + u0 - (size - 1)) <= 1 and v == v0
    np.testing.assert_allclose(out["image"][i, :, v0, size - 1 - u0].numpy(), batch["image"][i, :, v0, u0].numpy(),
                               atol=0.25)  # colour jitter on top of the flip
    # an off-centre principal point makes the flip inexact: training then leaves it off
    K = crop_cam.K.copy()
    K[0, 2] += 3
    assert not T.mirror_is_exact(Camera("c", crop_cam.model, size, size, K, np.eye(4), crop_cam.D))


def _fake_dataset(root, frames: int, seed: int):
    """A minimal studio dataset on disk (ego only) with blobs at the joints."""
    rng = np.random.default_rng(seed)
    cam = ego_camera(0.25)
    for sub in ("images/ego", "labels/ego", "masks/ego"):
        (root / sub).mkdir(parents=True)
    X = _points_in_view(frames * NUM_JOINTS, rng).reshape(frames, NUM_JOINTS, 3)
    c2w = np.tile(np.eye(4), (frames, 1, 1))
    c2w[:, :3, 3] = rng.normal(size=(frames, 3))
    world = X + c2w[:, None, :3, 3]
    kp = project_fisheye_np(X, cam.K, cam.D)
    for i in range(frames):
        img = np.full((cam.height, cam.width, 3), 40, np.uint8)
        lab = np.zeros((cam.height, cam.width), np.uint8)
        for u, v in kp[i]:
            cv2.circle(img, (round(u), round(v)), 3, (255, 200, 0), -1)
            cv2.circle(lab, (round(u), round(v)), 6, 3, -1)
        lab[:20, 100:200] = 11  # headset: not body
        cv2.imwrite(str(root / "images/ego" / f"{i:06d}.jpg"), img[:, :, ::-1])
        cv2.imwrite(str(root / "labels/ego" / f"{i:06d}.png"), lab)
    np.savez(root / "motion.npz", joints_world=world, head_pose=c2w, ego_keypoints_2d=kp,
             ego_keypoints_visible=np.ones((frames, NUM_JOINTS), bool))
    (root / "cameras.json").write_text(json.dumps({"cameras": [cam.to_json()]}))
    (root / "dataset.json").write_text(json.dumps({"frames": frames}))
    return root


@pytest.mark.slow
def test_training_resumes_deterministically_and_evaluates(tmp_path):
    for i in range(3):
        _fake_dataset(tmp_path / "generic" / f"person_{i:03d}", 8, seed=i)
    test_ds = _fake_dataset(tmp_path / "test", 6, seed=9)
    datasets = T.find_datasets(tmp_path / "generic")
    assert len(datasets) == 3
    # a constant learning rate: a run cut after one epoch and resumed must then repeat the two-epoch run
    cfg = T.TrainConfig(epochs=2, batch=4, lr=2e-3, warmup_steps=0, min_lr_fraction=1.0, size=64, net=SMALL,
                        threads=1, rotate_deg=5.0)
    best_a = T.train(cfg, datasets, tmp_path / "a", log=lambda s: None)
    T.train(T.TrainConfig(**{**cfg.__dict__, "epochs": 1}), datasets, tmp_path / "b", log=lambda s: None)
    T.train(cfg, datasets, tmp_path / "b", log=lambda s: None)  # resumes at epoch 1
    rows_a = [json.loads(r) for r in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    rows_b = [json.loads(r) for r in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert [r["train"]["loss"] for r in rows_a] == pytest.approx([r["train"]["loss"] for r in rows_b], rel=1e-5)
    assert (tmp_path / "a" / "curves.png").is_file() and cv2.imread(str(tmp_path / "a" / "curves.png")) is not None
    # export, personalise from the exported weights, evaluate through a bundle
    gen = T.export_onnx(best_a, tmp_path / "models" / "generic.onnx", tmp_path / "models" / "generic.safetensors")
    pcfg = T.TrainConfig(epochs=1, batch=4, lr=1e-4, warmup_steps=0, size=64, threads=1, augment=False,
                         rehearsal_frames=12)
    with pytest.raises(InvalidInputError, match="rehearsal"):  # rehearsal frames asked for, no data to draw from
        T.train(pcfg, [test_ds], tmp_path / "p0", init=tmp_path / "models" / "generic.safetensors",
                log=lambda s: None, stage="personalize")
    lines: list[str] = []
    best_p = T.train(pcfg, [test_ds], tmp_path / "p", init=tmp_path / "models" / "generic.safetensors",
                     log=lines.append, stage="personalize", rehearsal=tmp_path / "generic")
    # 5 of the subject's 6 frames train (1 validates); 24 generic frames, every 2nd -> 12 rehearsal frames
    assert any("+ 12 rehearsal frames" in m for m in lines) and any("17 train / 1 val" in m for m in lines)
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    T.export_onnx(best_p, bundle / "pose_detector.onnx")
    from egoavatar.bundle import register_component

    register_component(bundle, "pose_detector", "pose_detector.onnx", "test", "s1")
    res = eval_pose(bundle, test_ds, tmp_path / "eval.json", generic=gen)
    saved = json.loads((tmp_path / "eval.json").read_text())
    for key in ("mpjpe_cm_generic", "mpjpe_cm_personalized", "pa_mpjpe_cm_personalized", "silhouette_iou", "frames",
                "ms_per_frame_onnx"):
        assert key in saved and np.isfinite(saved[key]), key
    assert saved["frames"] == 6 and res == saved
    assert 0.0 <= saved["silhouette_iou"] <= 1.0


@pytest.mark.slow
def test_a_training_chain_validates_on_other_motions_and_resumes_from_fp16_weights(tmp_path):
    """Issue #22: a run validated on held-out motions, exported with fp16 weights that carry the chain of runs;
    the next run starts from those weights and extends the chain."""
    for i in range(2):
        _fake_dataset(tmp_path / "parts" / f"part_{i:04d}", 6, seed=i)
    val_ds = _fake_dataset(tmp_path / "val", 5, seed=7)
    cfg = T.TrainConfig(epochs=1, batch=4, lr=1e-3, warmup_steps=0, size=64, net=SMALL, threads=1, augment=False)
    lines: list[str] = []
    best = T.train(cfg, T.find_datasets(tmp_path / "parts"), tmp_path / "r1", log=lines.append, val_datasets=[val_ds])
    assert any("12 train / 5 val" in m for m in lines)  # every training frame trains; the other motions validate
    history = T.run_history(tmp_path / "r1")
    chain = T.extend_chain({"runs": [], "history": []}, {"command": "first"}, history)
    weights = tmp_path / "bundle" / "pose_detector.safetensors"
    T.export_onnx(best, tmp_path / "bundle" / "pose_detector.onnx", weights, half=True, chain=chain)
    assert T.read_chain(weights) == chain and chain["runs"][0]["run"] == 1
    full, _, _ = T.load_weights(best)
    half, _, _ = T.load_weights(weights)
    for k, v in full.items():  # fp16 on disk, fp32 in memory, equal to fp16 precision
        assert half[k].dtype == v.dtype
        torch.testing.assert_close(half[k], v, rtol=2e-3, atol=1e-3)
    T.train(cfg, T.find_datasets(tmp_path / "parts"), tmp_path / "r2", init=weights, log=lambda s: None,
            val_datasets=[val_ds])
    chain2 = T.extend_chain(T.read_chain(weights), {"command": "second"}, T.run_history(tmp_path / "r2"))
    assert [r["run"] for r in chain2["runs"]] == [1, 2] and {h["run"] for h in chain2["history"]} == {1, 2}
    T.plot_chain(chain2, tmp_path / "curves.png", "chain")
    assert cv2.imread(str(tmp_path / "curves.png")) is not None
    assert T.read_chain(tmp_path / "missing.safetensors") == {"runs": [], "history": []}


@pytest.mark.slow
def test_personalize_adopts_only_a_better_validation_and_extends_the_chain(tmp_path):
    """Issue #22: a bundle's detector chain: the first run is adopted (nothing committed), the next starts from
    the committed fp16 weights and replaces them only when its validation MPJPE is lower."""
    import shutil

    gen_ds = [_fake_dataset(tmp_path / "generic" / f"person_{i}", 6, seed=20 + i) for i in range(2)]
    cfg = T.TrainConfig(epochs=1, batch=4, lr=2e-3, warmup_steps=0, size=64, net=SMALL, threads=1, augment=False)
    generic = T.export_onnx(T.train(cfg, gen_ds, tmp_path / "g", log=lambda s: None), tmp_path / "gen.onnx",
                            tmp_path / "gen.safetensors")
    assert generic.is_file()
    parts = [_fake_dataset(tmp_path / "train" / f"part_{i:04d}", 6, seed=i) for i in range(2)]
    val = _fake_dataset(tmp_path / "val", 4, seed=9)
    bundle = tmp_path / "bundle"
    first = T.personalize(cfg, parts, bundle, tmp_path / "r1", "s1", "first", init=tmp_path / "gen.safetensors",
                          val=[val], log=lambda s: None, curves=tmp_path / "c.png")
    manifest = json.loads((bundle / "manifest.json").read_text())["components"]["pose_detector"]
    assert first["adopted"] and first["committed_val_mpjpe_cm"] is None and [r["run"] for r in manifest["runs"]] == [1]
    assert manifest["runs"][0]["frames"] == 12 and manifest["weights"] == "pose_detector.safetensors"
    before = (bundle / "pose_detector.onnx").read_bytes()
    second = T.personalize(cfg, parts, bundle, tmp_path / "r2", "s1", "second", val=[val], log=lambda s: None,
                           curves=tmp_path / "c.png")
    assert second["init"] == str(bundle / "pose_detector.safetensors")  # the chain continues from the bundle
    manifest = json.loads((bundle / "manifest.json").read_text())["components"]["pose_detector"]
    if second["adopted"]:
        assert second["val_mpjpe_cm"] < second["committed_val_mpjpe_cm"] and len(manifest["runs"]) == 2
        assert len(T.read_chain(bundle / "pose_detector.safetensors")["runs"]) == 2
    else:
        assert second["val_mpjpe_cm"] >= second["committed_val_mpjpe_cm"] and len(manifest["runs"]) == 1
        assert (bundle / "pose_detector.onnx").read_bytes() == before
    # a committed detector that validates better than any candidate is never replaced
    shutil.copy(bundle / "pose_detector.onnx", tmp_path / "keep.onnx")
    third = T.personalize(replace(cfg, lr=1.0), parts, bundle, tmp_path / "r3", "s1", "diverging", val=[val],
                          log=lambda s: None, curves=tmp_path / "c.png")
    assert not third["adopted"] and (bundle / "pose_detector.onnx").read_bytes() == (tmp_path / "keep.onnx").read_bytes()
    # the rejected runs stay on record beside the chain; the committed entry (hash, command, runs) is unchanged
    after = json.loads((bundle / "manifest.json").read_text())["components"]["pose_detector"]
    rejected = [r["command"] for r in after["rejected_runs"]]
    assert rejected == (["diverging"] if second["adopted"] else ["second", "diverging"])
    assert after["rejected_runs"][-1]["val_mpjpe_cm"] >= after["rejected_runs"][-1]["committed_val_mpjpe_cm"]
    assert {k: after[k] for k in ("sha256", "command", "runs")} == {k: manifest[k] for k in ("sha256", "command", "runs")}


@pytest.mark.slow
def test_pretrain_accumulates_from_the_committed_generic_and_adopts_only_a_better_validation(tmp_path):
    """Issue #22: the generic detector's chain: a fresh first run is adopted (fp16 weights with the chain, the runs
    in the manifest beside it); the next starts from those committed weights; a diverging run is never adopted."""
    data = [_fake_dataset(tmp_path / "generic" / f"person_{i}", 6, seed=30 + i) for i in range(2)]
    val = _fake_dataset(tmp_path / "val", 4, seed=39)
    cfg = T.TrainConfig(epochs=1, batch=4, lr=2e-3, warmup_steps=0, size=64, net=SMALL, threads=1, augment=False)
    target = tmp_path / "models" / "generic.onnx"
    with pytest.raises(InvalidInputError, match="fresh"):
        T.pretrain_chain(cfg, data, target, tmp_path / "r0", "x", init=tmp_path / "w.safetensors", fresh=True)
    first = T.pretrain_chain(cfg, data, target, tmp_path / "r1", "first", val=[val], log=lambda s: None,
                             curves=tmp_path / "c.png")
    entry = json.loads((target.parent / "manifest.json").read_text())["components"]["generic"]
    assert first["adopted"] and first["init"] is None and [r["run"] for r in entry["runs"]] == [1]
    assert entry["weights"] == "generic.safetensors" and entry["runs"][0]["command"] == "first"
    weights = target.with_suffix(".safetensors")
    assert len(T.read_chain(weights)["runs"]) == 1
    second = T.pretrain_chain(cfg, data, target, tmp_path / "r2", "second", val=[val], log=lambda s: None,
                              curves=tmp_path / "c.png")
    assert second["init"] == str(weights)  # the chain continues from the committed weights
    runs = json.loads((target.parent / "manifest.json").read_text())["components"]["generic"]["runs"]
    assert len(runs) == (2 if second["adopted"] else 1)
    before = target.read_bytes()
    third = T.pretrain_chain(replace(cfg, lr=1.0), data, target, tmp_path / "r3", "diverging", val=[val],
                             log=lambda s: None, curves=tmp_path / "c.png")
    assert not third["adopted"] and target.read_bytes() == before
    entry = json.loads((target.parent / "manifest.json").read_text())["components"]["generic"]
    assert entry["rejected_runs"][-1]["command"] == "diverging" and len(entry["runs"]) == len(runs)


def test_leg_weight_moves_the_joint_terms_emphasis_to_the_legs_only():
    from egoavatar.character.skeleton import LEG_JOINTS
    legs = list(LEG_JOINTS)
    others = [j for j in range(NUM_JOINTS) if j not in legs]
    assert torch.equal(T.joint_weights(T.LossWeights()), torch.ones(NUM_JOINTS))  # the default: today's loss
    jw = T.joint_weights(T.LossWeights(legs=3.0))
    assert abs(float(jw.mean()) - 1.0) < 1e-6
    np.testing.assert_allclose(jw[legs].numpy(), 3.0 * float(jw[others[0]]), rtol=1e-6)
    np.testing.assert_allclose(jw[others].numpy(), float(jw[others[0]]), rtol=1e-6)
    torch.manual_seed(0)
    net = PoseNet(_crop_camera(64), SMALL).eval()
    batch = _synthetic_batch(2, 64, seed=9)
    with torch.no_grad():
        plain, p0 = T.pose_loss(net, batch)
        legs3, p3 = T.pose_loss(net, batch, T.LossWeights(legs=3.0))
    assert p0["mpjpe_cm"] == p3["mpjpe_cm"]  # monitoring stays unweighted
    assert float(plain) != float(legs3)


def test_flip_distillation_teaches_one_pass_the_flip_tests_outputs(exported):
    """Issue #25: the teacher targets are the flip test's merged outputs (the same merge as EgoPoseDetector's), and
    training on them alone pulls one pass of the student towards them; without the term the loss ignores them."""
    from egoavatar.pose_detector import merge_flipped

    net, _, _ = exported
    x = torch.rand(2, 3, 128, 128, generator=torch.Generator().manual_seed(5))
    got = T.flip_teacher_targets(net, x)
    with torch.no_grad():
        raw = dict(zip(("joints_cam", "confidence", "silhouette", "uv", "distance"),
                       (t.numpy() for t in net(torch.cat([x, x.flip(-1)]))), strict=True))
    ref = merge_flipped(raw, 128)
    for key, name in (("t_joints", "joints_cam"), ("t_uv", "uv"), ("t_distance", "distance"),
                      ("t_silhouette", "silhouette")):
        np.testing.assert_allclose(got[key].numpy(), ref[name], atol=1e-5 * (128 if name == "uv" else 1), err_msg=key)
    torch.manual_seed(0)
    teacher = PoseNet(_crop_camera(64), SMALL)
    student = PoseNet(_crop_camera(64), SMALL)
    student.load_state_dict(teacher.state_dict())
    batch = _synthetic_batch(4, 64, seed=11)
    batch.update(T.flip_teacher_targets(teacher, batch["image"]))
    only_teacher = T.LossWeights(flip_distill=1.0)
    assert float(T.pose_loss(student, batch)[0]) == float(T.pose_loss(student, batch, T.LossWeights())[0])

    opt = torch.optim.Adam(student.parameters(), lr=3e-3)
    gaps = [T.train_step(student, opt, batch, only_teacher)["teacher_joints_m"] for _ in range(30)]
    assert gaps[-1] < 0.5 * gaps[0], gaps  # one pass (training mode) against the teacher's merged joints


@pytest.mark.slow
def test_a_flip_distilled_detector_runs_in_one_pass_by_default(tmp_path):
    """A run with the teacher term marks its export to run without the flip test (what EgoPoseDetector and the
    evaluation then do unless told otherwise); it needs starting weights to be the teacher."""
    ds = _fake_dataset(tmp_path / "subject", 6, seed=3)
    cfg = T.TrainConfig(epochs=1, batch=4, lr=1e-3, warmup_steps=0, size=64, net=SMALL, threads=1, augment=False)
    init = T.train(cfg, [ds], tmp_path / "r0", log=lambda s: None)
    distil = replace(cfg, weights=T.LossWeights(flip_distill=1.0))
    with pytest.raises(InvalidInputError, match="starting weights"):
        T.train(distil, [ds], tmp_path / "r1", log=lambda s: None)
    best = T.train(distil, [ds], tmp_path / "r2", init=init, log=lambda s: None)
    plain = EgoPoseDetector(T.export_onnx(init, tmp_path / "plain.onnx"), threads=1)
    one = EgoPoseDetector(T.export_onnx(best, tmp_path / "distilled.onnx"), threads=1)
    assert plain.flip_test and not one.flip_test
    assert EgoPoseDetector(tmp_path / "distilled.onnx", threads=1, flip_test=True).flip_test
    rows = [json.loads(r) for r in (tmp_path / "r2" / "log.jsonl").read_text().splitlines()]
    assert "teacher_joints_m" in rows[-1]["train"] and "teacher_joints_m" not in rows[-1]["val"]
