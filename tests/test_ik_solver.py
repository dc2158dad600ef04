"""IKSolver: exact kinematics, recovery, limits, temporal smoothing and degenerate inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from anny_reference import random_theta

from egoavatar.bundle import AvatarBundle
from egoavatar.character import skeleton as S
from egoavatar.errors import InvalidInputError
from egoavatar.ik_solver import (
    FLAG_HELD,
    FLAG_JUMP,
    FLAG_OK,
    FLAG_RELOCALISED,
    IKConfig,
    IKSolver,
    energies,
    keypoints_and_jacobian,
)


@pytest.fixture(scope="module")
def char():
    return AvatarBundle.open("s1").character()


def smooth_motion(char, T: int, seed: int) -> np.ndarray:
    """A smooth random motion within the limits (cosine blend between random key poses)."""
    keys = random_theta(char, 4, seed).numpy() * 0.5
    keys[:, :3] = np.random.default_rng(seed).normal(scale=0.3, size=(4, 3))
    keys[:, 3:6] *= 0.4
    t = np.linspace(0, 3, T)
    i = np.minimum(t.astype(int), 2)
    w = (1 - np.cos(np.pi * (t - i)))[:, None] / 2
    return keys[i] * (1 - w) + keys[i + 1] * w


def test_kinematics_match_the_character_and_finite_differences(char):
    ik = IKSolver(char)
    th = random_theta(char, 3, 0).numpy()
    kp, J = keypoints_and_jacobian(ik.rig, th)
    np.testing.assert_allclose(kp, char.keypoints(torch.tensor(th)).numpy(), atol=1e-6)
    eps = 1e-6
    for d in [0, 4, 7, 20, 33, 53]:
        tp, tm = th.copy(), th.copy()
        tp[:, d] += eps
        tm[:, d] -= eps
        fd = (keypoints_and_jacobian(ik.rig, tp, False)[0] - keypoints_and_jacobian(ik.rig, tm, False)[0]) / (2 * eps)
        np.testing.assert_allclose(J[..., d], fd, atol=1e-6)


def test_recovers_a_known_pose_from_its_own_joints(char):
    cfg = IKConfig(w_reg=0.0, w_temporal=0.0, fine_iterations=25)
    ik = IKSolver(char, config=cfg)
    theta = smooth_motion(char, 8, seed=1)
    joints = ik.keypoints(theta)
    res = ik.solve_batch(joints, sweeps=0)
    err = np.linalg.norm(res.keypoints - joints, axis=-1)
    assert err.max() < 1e-3, err.max()
    assert (res.flags == FLAG_OK).all()


def test_respects_dof_limits(char):
    ik = IKSolver(char)
    theta = np.zeros((1, S.NUM_DOF))
    knee = S.DOF_NAMES.index("left_knee_x")
    theta[0, knee] = -0.8  # a knee bent backwards, far outside [-5°, 150°]
    joints = keypoints_and_jacobian(ik.rig, theta, False)[0]
    res = ik.solve_batch(joints, sweeps=0)
    assert res.theta[0, knee] > char.theta_min[knee].item() - 0.03


def test_temporal_term_lowers_jitter(char):
    theta = smooth_motion(char, 60, seed=2)
    base = IKSolver(char).keypoints(theta)
    noisy = base + np.random.default_rng(0).normal(scale=0.02, size=base.shape)
    conf = np.full(25, 0.5)  # a detector's typical confidence: the L1-type data term no longer dominates

    def jitter(cfg):
        s = IKSolver(char, config=cfg).session()
        kp = np.stack([s.step(j, conf).keypoints[0] for j in noisy])
        # still tracking: no worse than the input noise itself
        assert np.linalg.norm(kp - base, axis=-1).mean() < np.linalg.norm(noisy - base, axis=-1).mean()
        return np.linalg.norm(kp[2:] - 2 * kp[1:-1] + kp[:-2], axis=-1).mean()

    without = jitter(IKConfig(w_temporal=0.0))
    assert jitter(IKConfig(w_temporal=0.25)) < 0.8 * without
    assert jitter(IKConfig()) < 0.95 * without  # the default (0.1) trades some smoothing for less lag


def test_a_velocity_prediction_in_the_temporal_term_lags_less(char):
    """E_Temporal against J(θ^{τ−1}) pulls a fast motion back; against J(θ^{τ−1}) + (J(θ^{τ−1}) − J(θ^{τ−2}))
    (temporal_velocity = 1) it does not pull a constant-velocity motion at all."""
    theta = np.zeros((40, S.NUM_DOF))
    theta[:, 0] = np.linspace(0.0, 1.6, 40)  # walking sideways at 1 m/s (25 fps), nothing else moving
    joints = IKSolver(char).keypoints(theta)
    conf = np.full(25, 0.5)

    def lag(beta: float) -> float:
        s = IKSolver(char, config=IKConfig(w_temporal=0.2, temporal_velocity=beta)).session()
        kp = np.stack([s.step(j, conf).keypoints[0] for j in joints])
        return float(np.linalg.norm(kp[5:] - joints[5:], axis=-1).mean())

    paper, predicted = lag(0.0), lag(1.0)
    assert predicted < 0.25 * paper and predicted < 0.005, (paper, predicted)


def test_streaming_and_batch_agree(char):
    ik = IKSolver(char)
    theta = smooth_motion(char, 20, seed=3)
    joints = ik.keypoints(theta)
    s = ik.session()
    stream = np.stack([s.step(j).keypoints[0] for j in joints])
    batch = ik.solve_batch(joints).keypoints
    assert np.linalg.norm(stream - joints, axis=-1).mean() < 0.01
    assert np.linalg.norm(batch - joints, axis=-1).mean() < 0.01


def test_degenerate_inputs_never_crash_and_are_flagged(char):
    ik = IKSolver(char)
    theta = smooth_motion(char, 12, seed=4)
    joints = ik.keypoints(theta)
    s = ik.session()
    r = s.step(joints[0])
    assert r.flags[0] == FLAG_OK
    bad = joints[1].copy()
    bad[3] = np.nan
    bad[5] = np.inf
    r = s.step(bad)  # NaN / inf joints are ignored
    assert np.isfinite(r.theta).all() and r.flags[0] == FLAG_OK
    conf = np.ones(25)
    conf[:20] = 0.0  # five joints left: still solvable
    assert s.step(joints[2], conf).flags[0] == FLAG_OK
    held = s.step(np.full((25, 3), np.nan))  # nothing detected: hold the previous pose
    assert held.flags[0] == FLAG_HELD and np.allclose(held.theta[0], s.theta)
    jumped = joints[3] + np.array([1.0, 0.0, 0.0])  # a sudden 1 m jump is rejected at first ...
    flags = [s.step(jumped).flags[0] for _ in range(5)]
    assert flags[0] == FLAG_JUMP and flags[-1] & FLAG_RELOCALISED  # ... and accepted if it persists
    assert np.isfinite(s.theta).all()
    with pytest.raises(InvalidInputError):
        s.step(np.zeros((24, 3)))
    # batch mode with an empty frame in the middle
    j2 = joints.copy()
    j2[5] = np.nan
    res = ik.solve_batch(j2)
    assert res.flags[5] == FLAG_HELD and np.allclose(res.theta[5], res.theta[4])
    assert np.isfinite(res.theta).all()


def test_energies_follow_the_paper(char):
    ik = IKSolver(char)
    theta = np.zeros((1, S.NUM_DOF))
    kp = ik.keypoints(theta)
    target = kp + np.array([0.0, 0.1, 0.0])
    e = energies(ik.rig, ik.config, theta, target, np.ones((1, 25)), kp, ik.mean_theta)
    assert e["data"][0] == pytest.approx(25 * 0.1 * ik.config.w_data)  # Σ_j ‖·‖₂, not squared
    assert e["temporal"][0] == pytest.approx(0.0) and e["limit"][0] == 0.0


def test_turning_on_the_spot_through_pi_keeps_tracking(char):
    """Two full turns about the vertical: the root rotation vector must not run past π into 2π."""
    from egoavatar.ik_solver import wrap_root_rotation

    T = 80
    theta = np.tile(smooth_motion(char, 1, seed=5)[0] * 0.3, (T, 1))
    theta[:, 3:6] = 0.0
    yaw = np.linspace(0.0, 4 * np.pi, T)  # 9° per frame
    theta[:, 4] = np.angle(np.exp(1j * yaw))  # the same rotations, as a mocap clip writes them: within ±π
    ik = IKSolver(char)
    joints = ik.keypoints(theta)
    s = ik.session()
    res = [s.step(j) for j in joints]
    err = np.stack([np.linalg.norm(r.keypoints[0] - j, axis=-1).mean() for r, j in zip(res, joints, strict=True)])
    assert err.max() < 0.01, err.max()
    assert max(np.linalg.norm(r.theta[0, 3:6]) for r in res) <= np.pi + 1e-9
    # wrapping keeps the rotation
    import roma
    import torch

    w = np.array([[0.0, 0.0, 0.0, 0.3, 3.5, -0.2] + [0.0] * 48])
    R0 = roma.rotvec_to_rotmat(torch.tensor(w[:, 3:6]))
    R1 = roma.rotvec_to_rotmat(torch.tensor(wrap_root_rotation(w)[:, 3:6]))
    np.testing.assert_allclose(R0.numpy(), R1.numpy(), atol=1e-12)
    assert np.linalg.norm(wrap_root_rotation(w)[0, 3:6]) < np.pi


def test_a_warm_start_trapped_in_a_wrong_pose_is_rescued(char):
    """Good detections of a stride after the session's left leg went wrong (folded up: too close for a jump):
    the warm-started fit alone stays wrong for frames; the rescue re-solves from a cold start and keeps the
    better fit."""
    from dataclasses import replace

    dof = S.DOF_NAMES.index
    theta = np.zeros((12, S.NUM_DOF))
    theta[:, [dof("left_hip_x"), dof("right_hip_x"), dof("left_knee_x"), dof("right_knee_x")]] = [-0.6, 0.5, 0.3, 0.9]
    joints = IKSolver(char).keypoints(theta)
    errors = {}
    for rescue in (0.0, IKConfig().rescue_error_m):
        solver = IKSolver(char, config=replace(IKConfig(), rescue_error_m=rescue))
        s = solver.session()
        for j in joints[:8]:
            s.step(j)
        wrong = s.theta.copy()
        wrong[[dof("left_hip_x"), dof("left_knee_x")]] = [1.2, 2.0]
        s.theta, s.keypoints = wrong, solver.keypoints(wrong[None])[0]
        s.keypoints_before = s.keypoints
        res = [s.step(j) for j in joints[8:]]
        assert all(r.flags[0] == FLAG_OK for r in res)  # not a jump: the normal warm-started path
        errors[rescue] = [float(np.linalg.norm(r.keypoints[0] - j, axis=-1).mean()) for r, j in zip(res, joints[8:], strict=True)]
    assert min(errors[0.0][:3]) > 0.05, errors  # trapped for frames
    assert max(errors[IKConfig().rescue_error_m]) < 0.005, errors
