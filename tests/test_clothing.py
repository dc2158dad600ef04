"""The studio's clothing carries deformation that skinning cannot explain."""

from __future__ import annotations

import numpy as np
import pytest

from egoavatar.bundle import AvatarBundle
from egoavatar.character import skeleton as S
from egoavatar.studio.clothing import ClothSimulator, vertex_normals


@pytest.fixture(scope="module")
def s3():
    return AvatarBundle.open("s3").character()


def _swing(T: int, amplitude: float, phase: float) -> np.ndarray:
    th = np.zeros((T, S.NUM_DOF), np.float32)
    t = np.arange(T) / 25.0
    th[:, S.DOF_NAMES.index("root_ry")] = amplitude * np.sin(2 * np.pi * 0.8 * t + phase)
    th[:, S.DOF_NAMES.index("spine_middle_y")] = 0.3 * amplitude * np.sin(2 * np.pi * 0.8 * t + phase)
    return th


def test_same_pose_different_history_gives_different_surfaces(s3):
    final = np.zeros(S.NUM_DOF, np.float32)
    a = np.concatenate([_swing(30, 0.9, 0.0), final[None]])
    b = np.concatenate([_swing(30, -0.9, 0.0), final[None]])
    outs = []
    for th in (a, b):
        sim = ClothSimulator(s3, "s3", seed=0)
        for x in th:
            gt, lbs = sim.step(x)
        outs.append((gt, lbs))
    (ga, la), (gb, lb) = outs
    np.testing.assert_allclose(la, lb, atol=1e-6)  # same pose: same skinning
    loose = sim.body_looseness > 0.5
    assert np.linalg.norm(ga - gb, axis=1)[loose].max() > 0.01  # but the cloth differs by > 1 cm


def test_cloth_differs_from_lbs_on_loose_regions_and_not_on_skin(s3):
    sim = ClothSimulator(s3, "s3", seed=1)
    th = _swing(40, 0.8, 0.3)
    th[:, S.DOF_NAMES.index("left_elbow_x")] = 1.3
    diffs = []
    for x in th:
        gt, lbs = sim.step(x)
        diffs.append(np.linalg.norm(gt - lbs, axis=1))
    d = np.stack(diffs)
    loose = sim.body_looseness > 0.5
    skin = s3.body.garment.numpy() == 0
    assert d[:, loose].mean() > 0.005  # more than a few millimetres
    assert d[:, skin].max() < 1e-6
    # no interpenetration: the displacement never points into the body
    n = vertex_normals(lbs, s3.body.faces.numpy())
    assert ((gt - lbs) * n).sum(1).min() > -1e-3


def test_stochastic_motion_depends_on_the_seed_only(s3):
    th = np.zeros((10, S.NUM_DOF), np.float32)
    runs = []
    for seed in (0, 0, 1):
        sim = ClothSimulator(s3, "s3", seed=seed)
        for x in th:
            gt, _ = sim.step(x)
        runs.append(gt)
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.abs(runs[0] - runs[2]).max() > 1e-3


def test_wrinkles_grow_with_flexion(s3):
    sim = ClothSimulator(s3, "s3")
    th = np.zeros(S.NUM_DOF)
    straight = sim.wrinkles(th)
    th[S.DOF_NAMES.index("left_elbow_x")] = 1.5
    bent = sim.wrinkles(th)
    assert (bent - straight).max() > 0.003 and (bent >= 0).all()
