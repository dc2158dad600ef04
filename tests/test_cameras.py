"""Camera models against OpenCV's own fisheye functions."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from egoavatar.cameras import Camera, project_fisheye, unproject_fisheye_np
from egoavatar.headset import EGO_D, ego_camera
from egoavatar.studio.rig import dome_cameras


def _points(n=500, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p[:, 2] = np.abs(p[:, 2]) + 0.05  # the front hemisphere, where cv2.fisheye is defined
    return p


@pytest.mark.parametrize("scale", [0.1, 0.25, 1.0])
def test_fisheye_projection_matches_cv2(scale):
    cam = ego_camera(scale)
    p = _points()
    ours = project_fisheye(torch.tensor(p), torch.tensor(cam.K), torch.tensor(cam.D)).numpy()
    ref, _ = cv2.fisheye.projectPoints(p[None], np.zeros(3), np.zeros(3), cam.K, cam.D)
    np.testing.assert_allclose(ours, ref[0], atol=1e-6)


def test_fisheye_unprojection_matches_cv2_and_inverts():
    cam = ego_camera(0.25)
    p = _points(seed=1)
    px = cam.project(p @ np.eye(3))  # identity pose
    rays = unproject_fisheye_np(px, cam.K, cam.D)
    np.testing.assert_allclose(rays, p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-7)
    und = cv2.fisheye.undistortPoints(px[None].astype(np.float64), cam.K, cam.D)[0]
    # cv2's fixed-iteration inverse is only reliable away from the 90° rim
    mid = np.arccos(rays[:, 2]) < np.deg2rad(75)
    assert mid.sum() > 300
    np.testing.assert_allclose((rays[:, :2] / rays[:, 2:])[mid], und[mid], atol=1e-5)


def test_fisheye_torch_gradients_are_finite():
    cam = ego_camera(0.25)
    p = torch.tensor(_points(20), requires_grad=True)
    project_fisheye(p, torch.tensor(cam.K), torch.tensor(cam.D)).sum().backward()
    assert torch.isfinite(p.grad).all()
    assert torch.autograd.gradcheck(lambda q: project_fisheye(q, torch.tensor(cam.K), torch.tensor(cam.D)),
                                    (p.detach()[:4].clone().requires_grad_(),))


def test_distortion_is_monotone_over_the_field_of_view():
    th = torch.linspace(0, np.deg2rad(100), 400, dtype=torch.float64)
    from egoavatar.cameras import fisheye_distort_theta

    td = fisheye_distort_theta(th, torch.tensor(EGO_D))
    assert (td[1:] > td[:-1]).all()


def test_pixel_rays_hit_their_pixels():
    cam = ego_camera(0.1)
    cam.world_to_camera = np.linalg.inv(np.array([[1, 0, 0, 0.3], [0, 0, 1, 1.5], [0, -1, 0, 0.2], [0, 0, 0, 1.0]]))
    o, d, valid = cam.pixel_rays()
    px = cam.project(o[valid] + 2.0 * d[valid])
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    np.testing.assert_allclose(px, np.stack([u.ravel(), v.ravel()], -1)[valid], atol=1e-6)
    assert valid.mean() > 0.4
    # a second camera of the same intrinsics re-uses the cached unprojection: the same rays under its own pose,
    # and what a caller does to the returned arrays does not reach the cache
    valid[:] = False
    moved = Camera("ego", cam.model, cam.width, cam.height, cam.K, np.eye(4), cam.D, cam.fov_deg)
    o2, d2, valid2 = moved.pixel_rays()
    assert valid2.any() and (o2 == 0).all()
    np.testing.assert_allclose(d2, d @ np.linalg.inv(cam.camera_to_world[:3, :3]).T, atol=1e-12)
    other = Camera("ego", cam.model, cam.width, cam.height, cam.K * [[1.1], [1.1], [1]], np.eye(4), cam.D, cam.fov_deg)
    assert not np.allclose(other.pixel_rays()[1], d2)


def test_dome_layout_and_json_round_trip():
    cams = dome_cameras(64)
    assert len(cams) == 37 and sum(c.name.startswith("holdout") for c in cams) == 5
    centres = np.stack([c.camera_to_world[:3, 3] for c in cams])
    assert (centres[:, 1] > 0.2).all() and np.allclose(np.linalg.norm(centres - [0, 1, 0], axis=1)[centres[:, 1] > 0.3], 4.0, atol=0.8)
    c = Camera.from_json(cams[3].to_json())
    np.testing.assert_allclose(c.world_to_camera, cams[3].world_to_camera)
    # every dome camera sees the studio centre in its image
    for cam in cams:
        u, v = cam.project(np.array([[0.0, 1.0, 0.0]]))[0]
        assert abs(u - cam.width / 2) < 1 and abs(v - cam.height / 2) < 1
