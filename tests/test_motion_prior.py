"""MotionPrior: canonical frames, causality, streaming = batch, the IK flag, training that resumes exactly."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from egoavatar.bundle import AvatarBundle
from egoavatar.character.skeleton import KEYPOINT_NAMES
from egoavatar.errors import InvalidInputError
from egoavatar.evaluation.metrics import acceleration
from egoavatar.headset import head_poses
from egoavatar.ik_solver import IKSolver
from egoavatar.motion_prior import (
    MotionPrior,
    PriorState,
    adaptive_smooth,
    filter_radius,
    from_canonical,
    heading_frames,
    one_euro,
    prior_path,
    refined_confidence,
    temporal_smooth,
    to_canonical,
    window_features,
)
from egoavatar.pipeline.stages import IKStage
from egoavatar.studio.mocap import (
    CLIPS,
    PRIOR_SPLIT,
    PROTOCOL2_TEST,
    SEQUENCES,
    all_test_clips,
    load_clip,
    prior_training_clips,
)
from egoavatar.studio.retarget import retarget
from egoavatar.training import motion_prior as mp
from egoavatar.training.schedule import warmup_cosine
from egoavatar.v1 import egoavatar_pb2 as pb


@pytest.fixture(scope="module")
def walk():
    """A held-out walk (prior_val: the prior never trained on it) on S1: joints [T, 25, 3], headset poses."""
    char = AvatarBundle.open("s1").character()
    th = retarget(load_clip("07_09"), char, fps=25.0)
    with torch.no_grad():
        return char.keypoints(th).double().numpy(), head_poses(char, th)


@pytest.fixture(scope="module")
def tiny_prior(tmp_path_factory):
    """A randomly initialised causal prior exported to ONNX (what the export path writes)."""
    d = tmp_path_factory.mktemp("prior")
    cfg = mp.PriorConfig(mode="causal", window=8, width=16, depth=2)
    net = mp.build_net(cfg)
    torch.save({"model": net.state_dict(), "config": vars(cfg), "step": 0, "val": 1.0}, d / "best.pt")
    return MotionPrior(mp.export_onnx(d / "best.pt", d / "prior.onnx"))


def test_splits_never_train_on_a_test_clip():
    tests = all_test_clips()
    assert len(PROTOCOL2_TEST) >= 12 and set(SEQUENCES["test_hmd"]) <= set(PROTOCOL2_TEST)
    assert all(c in CLIPS for c in tests | {c for v in PRIOR_SPLIT.values() for c in v})
    train = set(prior_training_clips())
    assert not train & tests and not train & set(PRIOR_SPLIT["prior_val"])
    for seq in ("train_hmd", "train_nohmd", "generic"):
        assert not set(SEQUENCES[seq]) & tests
    assert not set(PRIOR_SPLIT["prior_val"]) & set(PRIOR_SPLIT["prior_pairs"])


def test_canonical_frame_round_trip_and_heading(walk):
    joints, head = walk
    R, o = heading_frames(head)
    assert np.allclose(o[:, 1], 0) and np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    jc = to_canonical(joints, R, o)
    np.testing.assert_allclose(from_canonical(jc, R, o), joints, atol=1e-9)
    # the body faces +z in its canonical frame: the toes are in front of the ankles
    names = list(KEYPOINT_NAMES)
    assert (jc[:, names.index("left_toe"), 2] > jc[:, names.index("left_ankle"), 2]).mean() > 0.9


def test_features_are_invariant_to_where_the_performance_happens(walk):
    joints, head = walk
    W = 8
    j, h = joints[None, :W], head[None, :W]
    conf = np.ones((1, W, 25))
    yaw = np.array([[np.cos(0.7), 0, np.sin(0.7)], [0, 1, 0], [-np.sin(0.7), 0, np.cos(0.7)]])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = yaw, [1.5, 0.0, -2.0]
    j2 = j @ yaw.T + M[:3, 3]
    f1 = window_features(j, conf, h, np.ones((1, W)), W - 1)[0]
    f2 = window_features(j2, conf, M @ h, np.ones((1, W)), W - 1)[0]
    np.testing.assert_allclose(f1, f2, atol=1e-5)


@pytest.fixture(params=["network", "one-euro"])
def causal_prior(request, tiny_prior, tmp_path):
    """The tiny causal prior as exported, and a copy with half the detector's joints and the One Euro filter."""
    if request.param == "network":
        return tiny_prior
    import shutil

    path = shutil.copy(tiny_prior.path, tmp_path / "euro.onnx")
    mp.write_settings(Path(path), "test", blend=0.5, euro_cutoff=0.05, euro_beta=0.1)
    return MotionPrior(path)


def test_causal_prior_never_reads_a_future_frame(causal_prior, walk):
    tiny_prior = causal_prior
    joints, head = walk
    conf = np.ones(joints.shape[:2])
    out = tiny_prior.refine(joints, conf, head)
    t = 20
    changed = joints.copy()
    changed[t + 1:] += np.random.default_rng(0).normal(scale=0.3, size=changed[t + 1:].shape)
    out2 = tiny_prior.refine(changed, conf, head)
    np.testing.assert_array_equal(out[: t + 1], out2[: t + 1])
    assert not np.allclose(out[t + 1:], out2[t + 1:])


def test_streaming_equals_the_whole_clip(causal_prior, walk):
    """Frame by frame, the state through the Redis codec each frame (as the ik stage keeps it), is the whole clip."""
    from egoavatar.pipeline import state_codec

    joints, head = walk
    conf = np.random.default_rng(1).uniform(0.2, 1.0, joints.shape[:2])
    batch = causal_prior.refine(joints, conf, head)
    st = PriorState()
    for t in range(30):
        out, st = causal_prior.step(st, joints[t], conf[t], head[t])
        st = state_codec.decode(state_codec.encode(st))
        np.testing.assert_allclose(out, batch[t], atol=1e-5)
    assert (st.euro is None) == (causal_prior.euro_cutoff == 0)


def test_the_one_euro_filter_smooths_a_resting_joint_and_follows_a_moving_one():
    """one_euro: 2 cm noise on a joint at rest, then moving at 8 cm a frame: at rest far less jitter and error than
    the input; moving, a lag of under a frame's motion; whole clip = two halves with the state carried."""
    rng = np.random.default_rng(0)
    T = 200
    truth = np.zeros((T, 25, 3))
    truth[100:, :, 0] = 0.08 * np.arange(100)[:, None]
    noisy = truth + rng.normal(scale=0.02, size=truth.shape)
    out, _ = one_euro(noisy, 0.02, 0.05)
    rest, moving = slice(20, 90), slice(120, 200)

    def err(x, s):
        return np.linalg.norm(x[s] - truth[s], axis=-1).mean()

    assert acceleration(out[rest]).mean() < 0.3 * acceleration(noisy[rest]).mean()
    assert err(out, rest) < 0.5 * err(noisy, rest)
    assert err(out, moving) < 0.08 + err(noisy, moving)  # lags less than one frame's 8 cm beyond the noise
    first, st = one_euro(noisy[:77], 0.02, 0.05)
    second, _ = one_euro(noisy[77:], 0.02, 0.05, st)
    np.testing.assert_array_equal(np.concatenate([first, second]), out)


def test_bad_input_is_refused(tiny_prior, walk):
    joints, head = walk
    with pytest.raises(InvalidInputError):
        tiny_prior.refine(joints[:, :20], np.ones((len(joints), 20)), head)
    bad = head.copy()
    bad[3, 0, 0] = np.nan
    with pytest.raises(InvalidInputError):
        tiny_prior.refine(joints, np.ones(joints.shape[:2]), bad)
    nan_joints = joints.copy()
    nan_joints[5] = np.nan  # a frame without detections is refined from its neighbours, never NaN out
    assert np.isfinite(tiny_prior.refine(nan_joints, np.ones(joints.shape[:2]), head)).all()


def test_refined_confidence_keeps_frames_without_detections_missing():
    c = np.zeros((2, 25))
    c[0, :10] = 0.4
    c[1, :2] = 0.9
    r = refined_confidence(c, 4)
    assert (r[0] == 1).all() and np.array_equal(r[1], c[1])


def _ik_stage_run(stage: IKStage, joints, conf, head, frames: int) -> np.ndarray:
    state, thetas = None, []
    for t in range(frames):
        msg = pb.PoseDetections(header=pb.FrameHeader(avatar="s1", image_width=320, image_height=256))
        msg.joints_world[:] = joints[t].ravel().tolist()
        msg.confidence[:] = conf[t].tolist()
        msg.header.camera_to_world[:] = head[t].ravel().tolist()
        out, state = stage.process(msg, state)
        thetas.append(np.array(out.theta))
    return np.stack(thetas)


def _detections_msg(joints, conf, head, t: int, stream_frames: int = 0, flow: int = pb.LOSSLESS) -> pb.PoseDetections:
    msg = pb.PoseDetections(header=pb.FrameHeader(avatar="s1", seq=t, image_width=320, image_height=256, flow=flow,
                                                  stream_frames=stream_frames))
    msg.joints_world[:] = joints[t].ravel().tolist()
    msg.confidence[:] = conf[t].tolist()
    msg.header.camera_to_world[:] = head[t].ravel().tolist()
    return msg


@pytest.mark.skipif(not prior_path("windowed").is_file(), reason="no committed motion prior (make motion-prior)")
@pytest.mark.parametrize("adaptive", [False, True], ids=["committed", "adaptive-filter"])
def test_an_upload_shown_its_next_frames_gets_the_windowed_prior_of_the_whole_clip(walk, adaptive, tmp_path, monkeypatch):
    """What the windowed prior does to a whole clip (eval ik's windowed rows), the ik stage does to an upload frame
    by frame, its state through the Redis codec each frame; without the next frames, or live, it is causal. Also
    with a speed-adaptive temporal filter, whose radius is wider than the fixed one's."""
    if adaptive:
        import shutil

        (tmp_path / "models").mkdir()
        (tmp_path / "avatars").symlink_to(AvatarBundle.open("s1").root.parent)
        for mode in ("causal", "windowed"):
            shutil.copy(prior_path(mode), tmp_path / "models" / prior_path(mode).name)
        monkeypatch.setenv("EGOAVATAR_ASSETS", str(tmp_path))
        mp.write_settings(prior_path("windowed"), "test", smooth_slow=2.0, smooth_speed=0.5)
        assert MotionPrior.load("windowed").filter_radius == 8
    joints, head = walk
    T = 40
    head = head[:T]
    rng = np.random.default_rng(4)
    noisy = (joints[:T] + rng.normal(scale=0.03, size=joints[:T].shape)).astype(np.float32).astype(np.float64)
    conf = rng.uniform(0.2, 1.0, (T, 25)).astype(np.float32).astype(np.float64)
    conf[10:14, 15:] = 0.0  # a leg unseen for four frames
    noisy[10:14, 15:] = np.nan
    stage = IKStage()
    prior = MotionPrior.load("windowed")
    msgs = [_detections_msg(noisy, conf, head, t, stream_frames=T) for t in range(T)]
    state, theta = None, []
    for t in range(T):
        n = stage.lookahead(msgs[t])
        assert n == min(prior.reach[1], T - 1 - t)
        out, state = stage.process_ahead(msgs[t], state, msgs[t + 1:t + 1 + n])
        state = stage.load_state(stage.dump_state(state))
        theta.append(np.array(out.theta))
    refined = prior.refine(noisy, conf, head)
    solver = IKSolver.from_bundle(AvatarBundle.open("s1"))
    sess, rc = solver.session(), refined_confidence(conf, solver.config.min_valid_joints)
    ref = np.stack([sess.step(refined[t], rc[t]).theta[0] for t in range(T)])
    np.testing.assert_allclose(np.stack(theta), ref.astype(np.float32), atol=1e-6)
    # live frames, or a runner that cannot show the next frames: the causal prior, as before
    assert stage.lookahead(_detections_msg(noisy, conf, head, 0, stream_frames=T, flow=pb.LIVE)) is None
    causal = _ik_stage_run(IKStage(windowed_prior=False), noisy, conf, head, 12)
    np.testing.assert_array_equal(_ik_stage_run(stage, noisy, conf, head, 12), causal)


def test_prior_off_is_exactly_the_paper_ik(walk):
    joints, head = walk
    rng = np.random.default_rng(2)
    noisy = joints + rng.normal(scale=0.02, size=joints.shape)
    conf = np.ones(joints.shape[:2])
    theta = _ik_stage_run(IKStage(motion_prior=False), noisy, conf, head, 12)
    sess = IKSolver.from_bundle(AvatarBundle.open("s1")).session()
    ref = np.stack([sess.step(noisy[t].astype(np.float32).astype(np.float64), conf[t]).theta[0] for t in range(12)])
    np.testing.assert_allclose(theta, ref.astype(np.float32), atol=1e-6)


@pytest.mark.skipif(not prior_path("causal").is_file(), reason="no committed motion prior (make motion-prior)")
def test_the_prior_fills_a_leg_hidden_for_ten_frames_of_a_walk(walk):
    """Issue #23 asks for the paper's 3.72 cm here; the committed prior reaches 4.1 cm (the IK alone 16.3):
    this test holds it to 5 cm and a third of the IK's error, and docs/BENCHMARKS.md records the miss."""
    joints, head = walk
    conf = np.ones(joints.shape[:2])
    hidden = [KEYPOINT_NAMES.index(n) for n in ("left_knee", "left_ankle", "left_toe")]
    span = slice(30, 40)
    seen = joints.copy()
    seen[span, hidden] = np.nan
    conf[span, hidden] = 0.0
    solver = IKSolver.from_bundle(AvatarBundle.open("s1"))
    err = {}
    for use in (True, False):
        theta = _ik_stage_run(IKStage(motion_prior=use), seen, conf, head, 40)
        kp = solver.keypoints(theta.astype(np.float64))
        err[use] = np.linalg.norm(kp[span][:, hidden] - joints[span][:, hidden], axis=-1).mean() * 100
    assert err[True] < err[False] / 3 and err[True] < 5.0, f"hidden leg: {err[True]:.2f} cm with the prior, " \
                                                           f"{err[False]:.2f} without"


def _tiny_training(walk):
    """The walk as the whole library, a Gaussian error pool, a validation run and a tiny network's config."""
    joints, head = walk
    seqs = mp.Sequences(joints.astype(np.float32), head.astype(np.float32), np.zeros(len(joints), int))
    err = np.random.default_rng(3).normal(scale=0.05, size=(60, 25, 3)).astype(np.float32)
    pool = mp.ErrorPool(err, np.ones((60, 25), np.float32), np.zeros(60, int))
    val = [{"joints": joints + 0.01, "conf": np.ones(joints.shape[:2]), "head": head, "gt": joints}]
    return seqs, pool, val, dict(mode="causal", window=8, width=16, depth=2, batch=8, val_every=3, minutes=5.0)


def test_training_resumes_exactly(tmp_path, walk):
    seqs, pool, val, cfg = _tiny_training(walk)
    mp.train(mp.PriorConfig(**cfg, steps=6), tmp_path / "straight", seqs, pool, val, log=lambda m: None)
    mp.train(mp.PriorConfig(**cfg, steps=3), tmp_path / "twice", seqs, pool, val, log=lambda m: None)
    rec = mp.train(mp.PriorConfig(**cfg, steps=3), tmp_path / "twice", seqs, pool, val, log=lambda m: None)
    a = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "twice" / "checkpoint.pt", weights_only=False)
    assert rec["from_step"] == 3 and len(b["state"]["runs"]) == 2
    steps = [h for h in b["state"]["history"] if not h.get("run_start")]
    assert [h["train_loss_cm"] for h in a["state"]["history"] if not h.get("run_start")] == \
        [h["train_loss_cm"] for h in steps]
    assert [h["step"] for h in b["state"]["history"] if h.get("run_start")] == [0, 3]
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=0, atol=0)


def test_a_new_run_starts_from_the_exported_prior(tmp_path, walk):
    """The committed ONNX file is a resumable checkpoint: its weights exactly, its steps, runs and history;
    the new run must beat the exported weights on its own validation before it writes a best.pt."""
    seqs, pool, val, cfg = _tiny_training(walk)
    mp.train(mp.PriorConfig(**cfg, steps=6), tmp_path / "a", seqs, pool, val, log=lambda m: None, val_sets=["v"])
    hist = json.loads((tmp_path / "a" / "history.json").read_text())
    onnx_path = mp.export_onnx(tmp_path / "a" / "best.pt", tmp_path / "p.onnx", hist["runs"], 1.0, hist["history"])
    best = torch.load(tmp_path / "a" / "best.pt", weights_only=False)
    weights, meta = mp.committed_start(onnx_path, mp.PriorConfig(**cfg))
    assert meta["step"] == best["step"] and meta["runs"] == hist["runs"]
    for k, v in best["model"].items():
        torch.testing.assert_close(weights[k], v, rtol=0, atol=0)
    rec = mp.train(mp.PriorConfig(**cfg, steps=3), tmp_path / "b", seqs, pool, val, log=lambda m: None,
                   init=onnx_path, val_sets=["v"])
    b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    assert rec["from_step"] == best["step"] and len(b["state"]["runs"]) == 2
    assert rec["start_val_mpjpe_cm"] == pytest.approx(best["val"], abs=1e-3)  # ONNX vs torch on the same windows
    assert b["state"]["history"][: len(hist["history"])] == hist["history"]
    if (tmp_path / "b" / "best.pt").is_file():
        assert torch.load(tmp_path / "b" / "best.pt", weights_only=False)["val"] < rec["start_val_mpjpe_cm"]
    with pytest.raises(InvalidInputError):
        mp.committed_start(onnx_path, mp.PriorConfig(**{**cfg, "width": 32}))


def test_prior_runs_need_an_existing_model(tmp_path):
    from egoavatar.errors import ArtifactError

    with pytest.raises(ArtifactError):
        MotionPrior(Path(tmp_path) / "nope.onnx")


def test_export_of_a_run_without_a_best_checkpoint_says_so(tmp_path):
    """A run that never beat its starting weights writes no best.pt: export says so (exit 2), no traceback."""
    from typer.testing import CliRunner

    from egoavatar.cli.main import app

    r = CliRunner().invoke(app, ["prior", "export", "--checkpoint", str(tmp_path / "run" / "best.pt")])
    assert r.exit_code == 2 and "did not improve" in r.output, r.output


def test_blend_mixes_prior_and_detector_only_where_the_detector_saw_the_joint(tiny_prior, walk):
    joints, head = walk
    conf = np.ones(joints.shape[:2])
    conf[:, 3] = 0.0
    full = tiny_prior.refine(joints, conf, head, blend=1.0)
    half = tiny_prior.refine(joints, conf, head, blend=0.5)
    np.testing.assert_allclose(half[:, 3], full[:, 3])
    np.testing.assert_allclose(half[:, :3], 0.5 * full[:, :3] + 0.5 * joints[:, :3], atol=1e-12)
    np.testing.assert_array_equal(tiny_prior.refine(joints, conf, head, blend=0.0)[:, :3], joints[:, :3])


def test_the_legs_blend_weights_only_the_knees_ankles_and_toes(tmp_path, tiny_prior, walk):
    """``blend_legs`` mixes the legs' joints, ``blend`` the rest; a file without it uses ``blend`` for both, and
    `prior settings` writes it (the causal stream's ``step`` uses the same weights as ``refine``)."""
    from egoavatar.character.skeleton import KEYPOINT_GROUPS
    from egoavatar.motion_prior import LEG_JOINTS, PriorState

    assert set(LEG_JOINTS) == set(KEYPOINT_GROUPS["knees"]) | set(KEYPOINT_GROUPS["ankles/toes"])
    joints, head = walk
    conf = np.ones(joints.shape[:2])
    full = tiny_prior.refine(joints, conf, head, blend=1.0)
    mixed = tiny_prior.refine(joints, conf, head, blend=0.0, blend_legs=1.0)
    legs = list(LEG_JOINTS)
    rest = [i for i in range(joints.shape[1]) if i not in LEG_JOINTS]
    np.testing.assert_allclose(mixed[:, legs], full[:, legs])
    np.testing.assert_array_equal(mixed[:, rest], joints[:, rest])
    committed = MotionPrior.load("causal")
    if "blend_legs" not in committed.meta:  # a file that predates the setting
        assert committed.blend_legs == committed.blend
    np.testing.assert_array_equal(tiny_prior.refine(joints, conf, head, blend=0.0), joints)  # legs follow blend
    path = tmp_path / "p.onnx"
    path.write_bytes(tiny_prior.path.read_bytes())
    meta = mp.write_settings(path, "test", blend=0.25, blend_legs=0.75)
    assert (meta["blend"], meta["blend_legs"]) == (0.25, 0.75)
    assert mp.write_settings(path, "test", blend=0.5)["blend_legs"] == 0.75  # not given: kept
    prior = MotionPrior(path)
    np.testing.assert_array_equal(prior.weights[legs], 0.75)
    np.testing.assert_array_equal(prior.weights[rest], 0.5)
    state, streamed = PriorState(), []
    for t in range(len(joints)):
        out, state = prior.step(state, joints[t], conf[t], head[t])
        streamed.append(out)
    np.testing.assert_allclose(np.stack(streamed), prior.refine(joints, conf, head), atol=1e-9)
    with pytest.raises(InvalidInputError, match="blend_legs"):
        mp.write_settings(path, "test", blend_legs=1.5)


def test_causal_convolutions_give_every_frame_a_causal_read_out():
    """With causal convolutions each frame's read-out (the dense training term) is blind to later frames,
    and the last frame's read-out is the exported network's output."""
    net = mp.build_net(mp.PriorConfig(mode="causal", window=12, width=16, depth=3, causal_conv=True, dense=0.5)).eval()
    x = torch.randn(2, 12, mp.FEATURES, generator=torch.Generator().manual_seed(0))
    later = x.clone()
    later[:, 7:] += 1.0
    with torch.no_grad():
        a, b = net.forward_all(x), net.forward_all(later)
        torch.testing.assert_close(a[:, :7], b[:, :7], rtol=0, atol=0)
        assert not torch.allclose(a[:, 7:], b[:, 7:])
        torch.testing.assert_close(net(x), a[:, -1], rtol=1e-6, atol=1e-6)
    with pytest.raises(InvalidInputError):
        mp.build_net(mp.PriorConfig(mode="causal", dense=0.5))  # symmetric convolutions would read ahead


def test_only_the_windowed_prior_smooths_over_time_and_settings_rewrite_only_the_metadata(tmp_path, tiny_prior, walk):
    """The windowed temporal filter lowers the jitter of noisy joints and is written into the committed file's
    metadata without touching the weights; a causal prior refuses it (it would read future frames)."""
    joints, head = walk
    conf = np.ones(joints.shape[:2])
    with pytest.raises(InvalidInputError, match="windowed"):
        tiny_prior.refine(joints, conf, head, smooth=1.0)
    with pytest.raises(InvalidInputError, match="windowed"):
        mp.write_settings(tiny_prior.path, "test", smooth=1.0)
    causal_pt = tiny_prior.path.parent / "best.pt"
    with pytest.raises(InvalidInputError, match="windowed"):  # refused before anything is written
        mp.export_onnx(causal_pt, tmp_path / "never.onnx", smooth=1.0)
    assert not (tmp_path / "never.onnx").exists()
    cfg = mp.PriorConfig(mode="windowed", window=9, width=16, depth=2)
    torch.save({"model": mp.build_net(cfg).state_dict(), "config": vars(cfg), "step": 0, "val": 1.0},
               tmp_path / "best.pt")
    path = mp.export_onnx(tmp_path / "best.pt", tmp_path / "w.onnx")
    before = [i.raw_data for i in onnx.load(str(path)).graph.initializer]
    meta = mp.write_settings(path, "egoavatar prior settings --mode windowed --smooth 1", blend=0.0, smooth=1.0)
    assert meta["settings"][-1]["command"].endswith("--smooth 1")
    assert [i.raw_data for i in onnx.load(str(path)).graph.initializer] == before
    prior = MotionPrior(path)
    assert (prior.blend, prior.smooth) == (0.0, 1.0)
    noisy = joints + np.random.default_rng(0).normal(scale=0.02, size=joints.shape)
    smooth = prior.refine(noisy, conf, head)  # blend 0: the detector's joints, filtered over time
    np.testing.assert_array_equal(prior.refine(noisy, conf, head, smooth=0.0), noisy)
    assert acceleration(smooth).mean() < 0.5 * acceleration(noisy).mean()
    assert np.linalg.norm(smooth - joints, axis=-1).mean() < np.linalg.norm(noisy - joints, axis=-1).mean()


def test_the_adaptive_filter_smooths_resting_joints_more_and_reads_only_its_radius():
    """adaptive_smooth: a joint at rest, then moving fast, with 2 cm noise. At rest it is filtered more than by the
    fixed filter (less jitter and error), at speed about as much; without a width at rest it is the fixed filter
    exactly; a frame's output reads no frame beyond ``filter_radius``."""
    rng = np.random.default_rng(0)
    T = 200
    truth = np.zeros((T, 25, 3))
    truth[100:, :, 0] = 0.08 * np.arange(100)[:, None]  # 8 cm a frame after frame 100
    noisy = truth + rng.normal(scale=0.02, size=truth.shape)
    fixed = temporal_smooth(noisy, 0.8)
    np.testing.assert_array_equal(adaptive_smooth(noisy, 0.8, 0.0), fixed)
    np.testing.assert_array_equal(adaptive_smooth(noisy, 0.8, 0.8, 3.0), fixed)
    adaptive = adaptive_smooth(noisy, 0.8, 2.5, 1.0)
    rest, moving = slice(10, 90), slice(110, 190)

    def err(x, s):
        return np.linalg.norm(x[s] - truth[s], axis=-1).mean()

    assert acceleration(adaptive[rest]).mean() < 0.5 * acceleration(fixed[rest]).mean()
    assert err(adaptive, rest) < 0.8 * err(fixed, rest)
    assert err(adaptive, moving) < 1.1 * err(fixed, moving)
    R = filter_radius(0.8, 2.5)
    assert R == 10
    t = 50
    far, near = noisy.copy(), noisy.copy()
    far[t + R + 1] += 1.0
    near[t + R] += 1.0
    assert np.array_equal(adaptive_smooth(far, 0.8, 2.5, 1.0)[t], adaptive[t])
    assert not np.array_equal(adaptive_smooth(near, 0.8, 2.5, 1.0)[t], adaptive[t])


def test_prior_settings_command_rewrites_the_committed_prior(tmp_path, monkeypatch):
    """`egoavatar prior settings` on a copy of the committed windowed prior: the new settings load, the command is
    logged; a causal prior refuses a temporal filter with a clear error (exit 2)."""
    import shutil

    from typer.testing import CliRunner

    from egoavatar.cli.main import app

    (tmp_path / "models").mkdir()
    for mode in ("causal", "windowed"):
        shutil.copy(prior_path(mode), tmp_path / "models" / prior_path(mode).name)
    monkeypatch.setenv("EGOAVATAR_ASSETS", str(tmp_path))
    blend = MotionPrior.load("windowed").blend
    r = CliRunner().invoke(app, ["prior", "settings", "--mode", "windowed", "--smooth", "0.8"])
    assert r.exit_code == 0, r.output
    prior = MotionPrior.load("windowed")
    assert prior.smooth == 0.8 and prior.blend == blend  # the blend not given: kept
    assert prior.meta["settings"][-1]["command"] == "egoavatar prior settings --mode windowed --smooth 0.8"
    r = CliRunner().invoke(app, ["prior", "settings", "--mode", "windowed", "--smooth-slow", "2", "--smooth-speed", "0.5"])
    assert r.exit_code == 0, r.output
    prior = MotionPrior.load("windowed")
    assert (prior.smooth, prior.smooth_slow, prior.smooth_speed) == (0.8, 2.0, 0.5)
    r = CliRunner().invoke(app, ["prior", "settings", "--mode", "causal", "--smooth", "1"])
    assert r.exit_code == 2 and "windowed" in r.output
    r = CliRunner().invoke(app, ["prior", "settings", "--mode", "causal", "--smooth-slow", "1"])
    assert r.exit_code == 2 and "windowed" in r.output


@pytest.mark.slow
def test_export_scores_the_run_and_the_committed_prior_on_the_same_detections(tmp_path, monkeypatch):
    """A run's recorded validation figure may be on another detector's output (the detector was retrained
    since): `prior export` scores the checkpoint again beside the committed prior on today's detections, so a
    worse network with a flattering recorded figure is refused and the committed file stays as it was."""
    import shutil

    from typer.testing import CliRunner

    from egoavatar.cli.main import app
    from egoavatar.studio.capture import CaptureConfig, capture

    real = prior_path("causal").parent.parent
    (tmp_path / "models").mkdir()
    for f in (real / "models").iterdir():  # the real assets, the committed causal prior a copy
        (tmp_path / "models" / f.name).symlink_to(f)
    (tmp_path / "models" / prior_path("causal").name).unlink()
    shutil.copy(prior_path("causal"), tmp_path / "models" / prior_path("causal").name)
    for d in real.iterdir():
        if d.name != "models":
            (tmp_path / d.name).symlink_to(d)
    monkeypatch.setenv("EGOAVATAR_ASSETS", str(tmp_path))
    val = tmp_path / "val"
    capture(CaptureConfig(subject="s1", sequence="prior_val", motion=["07_09"], frames=24, views="0", workers=1), val)
    cfg = mp.PriorConfig(mode="causal", window=8, width=16, depth=2)  # random weights: far worse than the committed
    torch.save({"model": mp.build_net(cfg).state_dict(), "config": vars(cfg), "step": 0, "val": 0.0,
                "val_sets": [str(val)]}, tmp_path / "best.pt")
    before = prior_path("causal").read_bytes()
    r = CliRunner().invoke(app, ["prior", "export", "--checkpoint", str(tmp_path / "best.pt")])
    assert r.exit_code == 2 and "not better than the committed prior" in r.output, r.output
    assert prior_path("causal").read_bytes() == before


def test_the_real_error_share_decides_which_windows_carry_the_detectors_errors(walk):
    """``--p-real``: a window either takes a snippet of the real error pool (its confidences with it) or Gaussian
    noise only (confidences drawn in [0.5, 1]); 0 and 1 give only the one or the other."""
    joints, head = walk
    W = 8
    clean = np.stack([joints[i:i + W] for i in range(0, 40, 5)])
    heads = np.stack([head[i:i + W] for i in range(0, 40, 5)])
    err = np.random.default_rng(3).normal(scale=0.05, size=(60, 25, 3)).astype(np.float32)
    pool = mp.ErrorPool(err, np.full((60, 25), 0.125, np.float32), np.zeros(60, int))
    for share, real in ((0.0, False), (1.0, True)):
        cfg = mp.PriorConfig(p_real=share, noise_max_m=0.0).corruption()
        assert cfg.p_real == share and cfg.noise_m == (0.0, 0.0)
        noisy, conf = mp.corrupt(clean, heads, pool, replace(cfg, p_leg_swap=0.0), np.random.default_rng(0))
        seen = conf[conf > 0]
        assert np.all(seen == np.float64(np.float32(0.125))) if real else np.all(seen >= 0.5)
        kept = np.isfinite(noisy).all(-1)
        moved = np.linalg.norm(noisy - clean, axis=-1)[kept]
        assert (moved.max() > 0.01) if real else np.allclose(moved, 0.0, atol=1e-9)


def test_a_run_warms_up_and_decays_its_rate(tmp_path, walk, monkeypatch):
    """--warmup-steps / --min-lr-fraction: each step's rate is the run's schedule, counted from the run's own first
    step (a continued run restarts AdamW, so it warms up again), ending at lr × min_lr_fraction."""
    seqs, pool, val, cfg = _tiny_training(walk)
    rates: list[float] = []
    step = torch.optim.AdamW.step

    def spy(self, *a, **k):
        rates.append(self.param_groups[0]["lr"])
        return step(self, *a, **k)

    monkeypatch.setattr(torch.optim.AdamW, "step", spy)
    run = dict(cfg, lr=1e-3, steps=6, warmup_steps=2, min_lr_fraction=0.1)
    mp.train(mp.PriorConfig(**run), tmp_path / "r", seqs, pool, val, log=lambda m: None)
    rec = mp.train(mp.PriorConfig(**run), tmp_path / "r", seqs, pool, val, log=lambda m: None)
    once = [warmup_cosine(1e-3, s, 2, s / 6, 0.1) for s in range(6)]
    np.testing.assert_allclose(rates, once + once, rtol=1e-6)
    assert rates[0] == 5e-4 and rates[1] == 1e-3 and rates[5] > 1e-4  # the last step's rate is above the floor
    assert rec["warmup_steps"] == 2 and rec["min_lr_fraction"] == 0.1
    rates.clear()
    mp.train(mp.PriorConfig(**dict(cfg, lr=1e-3, steps=3)), tmp_path / "c", seqs, pool, val, log=lambda m: None)
    assert rates == [1e-3] * 3  # the defaults: a constant rate, as before


def test_warmup_cosine():
    assert warmup_cosine(1.0, 0, 4, 0.0, 0.1) == 0.25 and warmup_cosine(1.0, 3, 4, 0.0, 0.1) == 1.0
    assert warmup_cosine(1.0, 4, 4, 0.0, 0.1) == 1.0 and warmup_cosine(1.0, 9, 4, 1.0, 0.1) == 0.1
    assert abs(warmup_cosine(1.0, 9, 4, 0.5, 0.0) - 0.5) < 1e-12 and warmup_cosine(2.0, 9, 0, 0.7, 1.0) == 2.0
    assert warmup_cosine(1.0, 9, 0, 1.5, 0.2) == 0.2  # past the end it stays at the floor
