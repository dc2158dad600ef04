"""The studio's acceptance: a small capture writes the documented dataset, consistently."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from egoavatar.studio.capture import read_head_pose_csv

ROOT = Path(__file__).resolve().parents[1]
CLIP = ROOT.parent / "shared" / "mocap" / "cmu_mb" / "02_01.bvh"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("studio") / "ds"
    motion = str(CLIP) if CLIP.is_file() else "02_01"
    cmd = [sys.executable, "-m", "egoavatar.cli.main", "studio", "capture", "--subject", "s1", "--sequence", "test_hmd",
           "--motion", motion, "--frames", "12", "--views", "4", "--size", "96", "--out", str(out)]
    subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True, text=True)
    return out


def test_files_exist_as_documented(dataset):
    for name in ("cameras.json", "motion.npz", "meshes.npz", "ego.mp4", "head_pose.csv", "README.md", "dataset.json"):
        assert (dataset / name).is_file(), name
    cams = json.loads((dataset / "cameras.json").read_text())["cameras"]
    names = [c["name"] for c in cams]
    assert names.count("ego") == 1 and len(names) == 5
    for c in cams:
        assert set(c) >= {"name", "model", "width", "height", "K", "D", "world_to_camera"}
        img = cv2.imread(str(dataset / "images" / c["name"] / "000011.jpg"))
        assert img.shape[:2] == (c["height"], c["width"])
        mask = cv2.imread(str(dataset / "masks" / c["name"] / "000011.png"), cv2.IMREAD_GRAYSCALE)
        assert 0.002 < (mask > 0).mean() < 0.6  # the body is there, and it is not everything
    m = np.load(dataset / "motion.npz")
    assert m["theta"].shape == (12, 54) and m["joints_world"].shape == (12, 25, 3)
    assert m["head_pose"].shape == (12, 4, 4) and m["ego_keypoints_2d"].shape == (12, 25, 2)
    assert float(m["fps"]) == 25.0


def test_cv2_projection_reproduces_ego_keypoints(dataset):
    m = np.load(dataset / "motion.npz")
    ego = next(c for c in json.loads((dataset / "cameras.json").read_text())["cameras"] if c["name"] == "ego")
    K, D = np.array(ego["K"]), np.array(ego["D"])
    for t in range(len(m["theta"])):
        w2c = np.linalg.inv(m["head_pose"][t])
        rvec, _ = cv2.Rodrigues(w2c[:3, :3])
        p, _ = cv2.fisheye.projectPoints(m["joints_world"][t][None].astype(np.float64), rvec, w2c[:3, 3], K, D)
        assert np.abs(p[0] - m["ego_keypoints_2d"][t]).max() < 0.5


def test_head_pose_csv_matches_motion_and_video_length(dataset):
    m = np.load(dataset / "motion.npz")
    np.testing.assert_allclose(read_head_pose_csv(dataset / "head_pose.csv"), m["head_pose"], atol=1e-5)
    with av.open(str(dataset / "ego.mp4")) as c:
        frames = sum(1 for _ in c.decode(video=0))
        rate = c.streams.video[0].average_rate
    assert frames == 12 and float(rate) == 25.0


def test_ground_truth_is_not_lbs(dataset):
    meta = json.loads((dataset / "dataset.json").read_text())
    assert meta["cloth_minus_lbs_cm"]["loose_mean"] > 0.3  # more than a few millimetres
    meshes = np.load(dataset / "meshes.npz")
    assert meshes["body_vertices"].shape[1] > 3 * meshes["template_vertices"].shape[1] // 2
    np.testing.assert_array_equal(meshes["template_vertices"], meshes["body_vertices"][:, meshes["template_body_vertex"]])


def test_bad_arguments_are_clear(tmp_path):
    r = subprocess.run([sys.executable, "-m", "egoavatar.cli.main", "studio", "capture", "--sequence", "nope",
                        "--out", str(tmp_path / "x")], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "unknown sequence" in r.stderr
    r = subprocess.run([sys.executable, "-m", "egoavatar.cli.main", "studio", "capture", "--views", "99",
                        "--out", str(tmp_path / "y")], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "training views" in r.stderr
