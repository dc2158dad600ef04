"""`egoavatar run`: the embedded pipeline on a short real clip, into folders that do not exist yet."""

from __future__ import annotations

from pathlib import Path

import av
import cv2
import pytest
from typer.testing import CliRunner

from egoavatar.cli.main import app

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "assets" / "samples" / "s1_test_hmd"
N = 6


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """The sample's first N frames and head poses."""
    d = tmp_path_factory.mktemp("clip")
    with av.open(str(SAMPLE / "ego.mp4")) as src:
        frames = [f.to_ndarray(format="rgb24") for _, f in zip(range(N), src.decode(video=0), strict=False)]
    from egoavatar.video import write_video

    write_video(d / "ego.mp4", frames, 25.0)
    lines = (SAMPLE / "head_pose.csv").read_text().splitlines()
    (d / "head_pose.csv").write_text("\n".join(lines[: N + 1]) + "\n")
    return d


@pytest.mark.slow
def test_run_writes_video_motion_and_contact_sheet(clip, tmp_path):
    out = tmp_path / "new" / "folder" / "demo.mp4"
    r = CliRunner().invoke(app, ["run", str(clip / "ego.mp4"), "--head-pose", str(clip / "head_pose.csv"),
                                 "--views", "front,orbit", "--out", str(out), "--bvh", str(tmp_path / "m" / "x.bvh"),
                                 "--contact-sheet", str(tmp_path / "s" / "sheet.png")])
    assert r.exit_code == 0, r.output
    with av.open(str(out)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == N
    h, w = frames[0].shape[:2]
    assert w > 2 * h  # egocentric input | front | orbit, side by side
    assert frames[0][:, w // 2:].mean() > 1  # the renders are not black
    assert "Frames: 6" in (tmp_path / "m" / "x.bvh").read_text()
    assert cv2.imread(str(tmp_path / "s" / "sheet.png")) is not None
    assert "frames/s" in r.output


def test_run_refuses_a_non_video(tmp_path):
    bad = tmp_path / "not_a_video.mp4"
    bad.write_bytes(b"this is not an mp4")
    r = CliRunner().invoke(app, ["run", str(bad), "--out", str(tmp_path / "o.mp4")])
    assert r.exit_code == 2 and "Traceback" not in r.output
