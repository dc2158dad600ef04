"""The one reader of the studio's dataset format (docs/STUDIO.md), on a small hand-made capture."""

from __future__ import annotations

import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from egoavatar.cameras import Camera, look_at
from egoavatar.dataset import StudioDataset, write_npz
from egoavatar.errors import InvalidInputError
from egoavatar.headset import LABEL_HEADSET, ego_camera


def _capture(root, frames: int = 2):
    dome = Camera("cam00", "pinhole", 16, 16, np.array([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]]),
                  look_at(np.array([0.0, 1.0, 3.0]), np.array([0.0, 1.0, 0.0])))
    (root / "cameras.json").write_text(json.dumps({"cameras": [dome.to_json(), ego_camera(0.05).to_json()]}))
    np.savez(root / "motion.npz", theta=np.zeros((frames, 54), np.float32), head_pose=np.tile(np.eye(4), (frames, 1, 1)))
    np.savez(root / "meshes.npz", body_vertices=np.zeros((frames, 4, 3), np.float32),
             body_faces=np.array([[0, 1, 2], [1, 2, 3], [0, 2, 3]], np.int32))
    for kind, ext, value in (("images", "jpg", 200), ("masks", "png", 255), ("labels", "png", LABEL_HEADSET)):
        (root / kind / "cam00").mkdir(parents=True)
        cv2.imwrite(str(root / kind / "cam00" / f"000000.{ext}"), np.full((16, 16, 3 if ext == "jpg" else 1), value,
                                                                         np.uint8))
    (root / "dataset.json").write_text(json.dumps({"frames": frames, "subject": "s1"}))  # written last


def test_it_reads_every_part_of_a_capture(tmp_path):
    _capture(tmp_path)
    data = StudioDataset(tmp_path)
    assert data.frames == 2 and data.meta["subject"] == "s1"
    assert [c.name for c in data.dome_cameras] == ["cam00"] and data.ego_camera.model == "opencv_fisheye"
    assert data.motion()["theta"].shape == (2, 54) and data.meshes()["body_vertices"].shape == (2, 4, 3)
    assert len(data.body_faces(SimpleNamespace(meta={"body_main_faces": 2}))) == 2
    assert len(data.body_faces(SimpleNamespace(meta={}))) == 3
    assert data.image("cam00", 0).shape == (16, 16, 3) and abs(int(data.image("cam00", 0).mean()) - 200) <= 2
    assert (data.mask("cam00", 0) == 255).all() and (data.labels("cam00", 0) == LABEL_HEADSET).all()
    with pytest.raises(InvalidInputError, match=r"missing masks/cam00/000001\.png"):
        data.mask("cam00", 1)


def test_an_unfinished_capture_is_refused_with_the_hint(tmp_path):
    with pytest.raises(InvalidInputError, match=r"not a finished studio dataset .*make it with X"):
        StudioDataset(tmp_path, "; make it with X")


def test_write_npz_replaces_a_cache_whole_or_not_at_all(tmp_path):
    class Unreadable:
        def __array__(self, *a, **k):
            raise RuntimeError("the detector died mid-run")

    out = write_npz(tmp_path / "cache.npz", a=np.arange(3))
    with pytest.raises(RuntimeError):
        write_npz(out, a=Unreadable())
    np.testing.assert_array_equal(np.load(out)["a"], np.arange(3))  # the old cache, intact
    assert [p.name for p in tmp_path.iterdir()] == ["cache.npz"]  # no temporary left behind
    np.testing.assert_array_equal(np.load(write_npz(out, a=np.ones(2)))["a"], np.ones(2))
