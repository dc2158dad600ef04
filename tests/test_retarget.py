"""Retargeting BVH clips onto our skeleton, resampling, and the pose metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import roma
import torch

from egoavatar.bvh import Bvh, bvh_global, character_bvh, read_bvh, write_bvh
from egoavatar.character import skeleton as S
from egoavatar.errors import InvalidInputError
from egoavatar.evaluation.metrics import mpjpe, nearest_pa_mpjpe, pa_mpjpe
from egoavatar.studio.mocap import load_clip
from egoavatar.studio.retarget import _ground_height, resample, resolve_joint_map, retarget, source_frame

K = S.KEYPOINT_NAMES.index


def smooth_theta(char, T: int, seed: int) -> torch.Tensor:  # [T, 54] float64 within the limits
    """Random smooth motion spanning 95 % of every DoF's range, with a wandering root."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = char.theta_min.double(), char.theta_max.double()
    t = torch.arange(T, dtype=torch.float64)[:, None] / 25.0
    freq = 0.2 + 1.3 * torch.rand(2, 54, generator=g, dtype=torch.float64)
    phase = 2 * math.pi * torch.rand(2, 54, generator=g, dtype=torch.float64)
    u = (torch.sin(2 * math.pi * freq[0] * t + phase[0]) + 0.5 * torch.sin(2 * math.pi * freq[1] * t + phase[1])) / 1.5
    theta = (lo + hi) / 2 + 0.95 * (hi - lo) / 2 * u
    theta[:, 0:3] = torch.cumsum(0.01 * torch.randn(T, 3, generator=g, dtype=torch.float64), 0)
    theta[:, 3:6] = 0.6 * torch.randn(1, 3, generator=g, dtype=torch.float64) + 0.4 * u[:, 3:6]
    return char.clamp(theta)


def keypoints(char, theta: torch.Tensor) -> torch.Tensor:
    return char.keypoints(theta.double())


def transformed(bvh: Bvh, Q: np.ndarray) -> Bvh:
    """The same motion written in another world frame p' = Q·p (Q a signed axis permutation, det ±1)."""
    det = round(float(np.linalg.det(Q)))
    channels, cols, signs = [], [], []
    for start, cs in zip(bvh.channel_starts(), bvh.channels, strict=True):
        names = []
        for k, c in enumerate(cs):
            a = "XYZ".index(c[0])
            b = int(np.argmax(np.abs(Q[:, a])))
            sign = Q[b, a] * (det if c.endswith("rotation") else 1)  # rotation axes are pseudovectors
            names.append("XYZ"[b] + c[1:])
            cols.append(start + k)
            signs.append(sign)
        channels.append(tuple(names))
    motion = bvh.motion[:, cols] * np.array(signs)
    return Bvh(list(bvh.names), list(bvh.parents), bvh.offsets @ Q.T, channels, motion, bvh.frame_time,
               {j: Q @ e for j, e in bvh.end_sites.items()}, source=f"{bvh.source} (transformed)")


# ----------------------------------------------------------------------------------------- round trips
def test_round_trip_through_bvh_reproduces_keypoints(s1, tmp_path):
    theta = smooth_theta(s1, 120, seed=0)
    path = write_bvh(tmp_path / "motion.bvh", s1, theta, fps=25.0)
    out = retarget(read_bvh(path), s1, origin=None, source_floor=0.0)
    assert out.dtype == torch.float32 and out.shape == theta.shape
    err = (keypoints(s1, out) - keypoints(s1, theta)).norm(dim=-1)
    assert float(err.max()) < 0.01  # the contract; achieved: about 2e-6 m
    assert float(err.max()) < 1e-4


def test_round_trip_resamples_50_to_25_fps(s1, tmp_path):
    theta = smooth_theta(s1, 101, seed=1)
    path = write_bvh(tmp_path / "motion50.bvh", s1, theta, fps=50.0)
    out = retarget(read_bvh(path), s1, origin=None, fps=25.0, source_floor=0.0)
    assert out.shape[0] == 51
    err = (keypoints(s1, out) - keypoints(s1, theta[::2])).norm(dim=-1)
    assert float(err.max()) < 1e-4


@pytest.mark.parametrize("frame", ["mirrored", "facing -z", "z up"])
def test_source_frames_and_handedness_are_converted(s1, frame):
    theta = smooth_theta(s1, 30, seed=2)
    ours = character_bvh(s1, theta, 25.0)
    Q = {"mirrored": np.diag([-1.0, 1.0, 1.0]), "facing -z": np.diag([-1.0, 1.0, -1.0]),
         "z up": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])}[frame]
    other = transformed(ours, Q)
    R0, P0 = bvh_global(ours)
    R1, P1 = bvh_global(other)
    Qt = torch.as_tensor(Q)
    torch.testing.assert_close(P1, P0 @ Qt.T)  # the helper really re-expresses the motion
    torch.testing.assert_close(R1, Qt @ R0 @ Qt.T)
    _, mapping = resolve_joint_map(other)
    np.testing.assert_allclose(source_frame(other, mapping), Q.T, atol=1e-12)
    a, b = retarget(ours, s1, origin=None, source_floor=0.0), retarget(other, s1, origin=None, source_floor=0.0)
    assert float((keypoints(s1, a) - keypoints(s1, b)).norm(dim=-1).max()) < 1e-4


# ----------------------------------------------------------------------------------------- joint maps
def test_custom_joint_map_and_missing_joints(s1):
    ours = character_bvh(s1, smooth_theta(s1, 10, seed=3), 25.0)
    renamed = Bvh([f"mixamorig:{n}" for n in ours.names], ours.parents, ours.offsets, ours.channels, ours.motion,
                  ours.frame_time, ours.end_sites)
    with pytest.raises(InvalidInputError, match="cannot recognise the joint names"):
        retarget(renamed, s1)
    custom = {n: f"mixamorig:{n}" for n in S.JOINT_NAMES}
    torch.testing.assert_close(retarget(renamed, s1, joint_map=custom), retarget(ours, s1))
    custom["left_knee"] = "mixamorig:LeftLeg"
    with pytest.raises(InvalidInputError, match=r"left_knee <- mixamorig:LeftLeg"):
        retarget(renamed, s1, joint_map=custom)
    with pytest.raises(InvalidInputError, match="not our joints: knee"):
        retarget(renamed, s1, joint_map={"root": "mixamorig:root", "knee": "x"})
    broken = Bvh([n.replace("left_hip", "LHip") for n in ours.names], ours.parents, ours.offsets, ours.channels,
                 ours.motion, ours.frame_time, ours.end_sites, source="broken.bvh")
    with pytest.raises(InvalidInputError, match=r"broken.bvh: joint map 'egoavatar'.*left_hip <- left_hip"):
        retarget(broken, s1)
    with pytest.raises(InvalidInputError, match="unknown joint map"):
        retarget(ours, s1, joint_map="mixamo")


def test_the_naming_schemes_are_detected():
    assert resolve_joint_map(load_clip("02_01"))[0] == "cmu_mb"
    assert resolve_joint_map(load_clip("16_01"))[0] == "cmu_asf"
    assert resolve_joint_map(load_clip("10_04"))[0] == "daz"


# ----------------------------------------------------------------------------------------- real clips
def _check_plausible(char, clip: Bvh, theta: torch.Tensor, floor_tol: float = 0.05) -> torch.Tensor:
    assert torch.isfinite(theta).all()
    assert bool(((theta >= char.theta_min - 1e-6) & (theta <= char.theta_max + 1e-6)).all())
    n = clip.num_frames
    assert theta.shape[0] == math.floor((n - 1) * clip.frame_time * 25.0 + 1e-6) + 1
    assert abs(theta.shape[0] / 25.0 - clip.duration) < 1 / 25.0 + clip.frame_time
    kp = keypoints(char, theta)
    assert abs(float(kp[..., 1].min())) < floor_tol  # the feet reach the floor, and not far through it
    return kp


def test_cmu_walk_retargets_to_a_plausible_walk(s1):
    clip = load_clip("02_01")
    theta = retarget(clip, s1)
    kp = _check_plausible(s1, clip, theta)
    lowest = kp[..., 1].min(dim=1).values
    assert float(lowest.max()) < 0.12  # some foot is near the floor in every frame of a walk
    assert abs(_ground_height(s1, theta.double())) < 1e-3  # grounded: our lowest points meet the floor
    feet = kp[:, [K("left_ankle"), K("right_ankle")], 1]
    assert float(feet.max()) < 0.35 and float(feet.min()) > 0.03
    root = s1.joint_centers[0] + theta[:, 0:3]
    assert abs(float(root[0, 0])) < 1e-5 and abs(float(root[0, 2])) < 1e-5  # starts above the origin
    travel = float((root[-1, [0, 2]] - root[0, [0, 2]]).norm())
    assert 2.0 < travel < 4.0  # CMU 02_01 walks about 3 m in 2.9 s
    assert 0.8 < float(root[:, 1].mean()) < 1.0
    head = kp[:, K("neck"), 1]
    assert float(head.min()) > 1.3  # upright throughout


@pytest.mark.parametrize("name", ["10_04", "16_01", "06_15"])
def test_other_skeletons_retarget_plausibly(s1, name):
    clip = load_clip(name)
    _check_plausible(s1, clip, retarget(clip, s1))


def test_elbow_hinge_follows_the_source_forearm(s1):
    clip = load_clip("02_05")  # punches: strong elbow flexion
    theta = retarget(clip, s1, fps=30.0, origin=None)
    _, mapping = resolve_joint_map(clip)
    C = torch.as_tensor(source_frame(clip, mapping, clip.rest_frame))
    P = bvh_global(clip)[1] @ C.T
    kp = keypoints(s1, theta)
    errs = []
    for side, src in (("left", "Left"), ("right", "Right")):
        ours = kp[:, K(f"{side}_wrist")] - kp[:, K(f"{side}_elbow")]
        theirs = P[:, clip.joint(f"{src}Hand")] - P[:, clip.joint(f"{src}ForeArm")]
        cos = (ours * theirs).sum(-1) / ours.norm(dim=-1) / theirs.norm(dim=-1)
        errs.append(torch.rad2deg(torch.acos(cos.clamp(-1, 1))).mean())
    assert max(errs) < 8.0  # mean forearm direction error (degrees); ~22 without the hinge calibration


def test_resampling_preserves_duration_and_interpolates():
    omega = 1.3  # rad/s about a fixed axis, linear root motion: slerp and lerp are exact
    for src_fps in (120.0, 60.0, 30.0, 24.0, 25.0, 7.0):
        n = int(src_fps * 3.7) + 1
        t = torch.arange(n, dtype=torch.float64) / src_fps
        axis = torch.tensor([0.3, 0.8, -0.5], dtype=torch.float64)
        axis = axis / axis.norm()
        R = roma.rotvec_to_rotmat(omega * t[:, None] * axis)[:, None]
        P = (t[:, None] * torch.tensor([0.5, 0.0, -1.0], dtype=torch.float64))[:, None]
        R2, P2 = resample(R, P, 1.0 / src_fps, 25.0)
        k = R2.shape[0]
        assert k == math.floor((n - 1) / src_fps * 25.0 + 1e-6) + 1
        assert abs(k / 25.0 - n / src_fps) <= 1 / 25.0 + 1 / src_fps
        tk = torch.arange(k, dtype=torch.float64) / 25.0
        torch.testing.assert_close(R2[:, 0], roma.rotvec_to_rotmat(omega * tk[:, None] * axis))
        torch.testing.assert_close(P2[:, 0], tk[:, None] * torch.tensor([0.5, 0.0, -1.0], dtype=torch.float64))


def test_retarget_rejects_bad_arguments(s1):
    clip = load_clip("02_01")
    with pytest.raises(InvalidInputError, match="fps"):
        retarget(clip, s1, fps=0.0)
    with pytest.raises(InvalidInputError, match="source_rest"):
        retarget(clip, s1, source_rest="tpose")
    with pytest.raises(InvalidInputError, match="no calibration frame"):
        retarget(load_clip("10_04"), s1, source_rest="calibration")


# ----------------------------------------------------------------------------------------- metrics
def test_pa_mpjpe_is_similarity_invariant():
    g = torch.Generator().manual_seed(0)
    gt = torch.randn(4, 25, 3, generator=g, dtype=torch.float64)
    R = roma.random_rotmat(4, dtype=torch.float64)
    pred = 1.7 * gt @ R.transpose(-1, -2) + torch.randn(4, 1, 3, generator=g, dtype=torch.float64)
    assert float(pa_mpjpe(pred, gt).max()) < 1e-10
    assert float(mpjpe(pred, gt).min()) > 0.1
    noisy = gt + 0.01 * torch.randn(4, 25, 3, generator=g, dtype=torch.float64)
    assert bool((pa_mpjpe(noisy, gt) <= mpjpe(noisy, gt) + 1e-12).all())
    mirrored = gt * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)  # reflections are not allowed
    assert float(pa_mpjpe(mirrored, gt).min()) > 0.01
    assert isinstance(pa_mpjpe(gt.numpy(), gt.numpy()), np.ndarray)
    with pytest.raises(InvalidInputError, match="differ in shape"):
        pa_mpjpe(gt, gt[:, :10])
    with pytest.raises(InvalidInputError, match=r"\[\.\.\., J, 3\]"):
        mpjpe(gt[..., :2], gt[..., :2])


def test_nearest_pa_mpjpe_matches_brute_force():
    g = torch.Generator().manual_seed(1)
    test = torch.randn(7, 25, 3, generator=g, dtype=torch.float64)
    train = torch.randn(30, 25, 3, generator=g, dtype=torch.float64)
    train[5] = 0.8 * test[2] + 0.3  # an exact (similar) copy of test pose 2
    brute = torch.stack([pa_mpjpe(train, t.expand_as(train)).min() for t in test])
    for chunk in (1 << 17, 50, 7, 1):
        torch.testing.assert_close(nearest_pa_mpjpe(test, train, chunk_pairs=chunk), brute)
    assert float(nearest_pa_mpjpe(test, train)[2]) < 1e-10
    with pytest.raises(InvalidInputError, match="must agree"):
        nearest_pa_mpjpe(test, train[:, :10])
