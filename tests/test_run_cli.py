"""`egoavatar run`: the embedded pipeline on a short real clip, into folders that do not exist yet."""

from __future__ import annotations

import threading
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from egoavatar.cli.main import app
from egoavatar.errors import InvalidInputError
from egoavatar.head_pose import read_head_pose_csv
from egoavatar.pipeline.embedded import EmbeddedPipeline
from egoavatar.views import REST_ROOT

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


def _frames_and_poses(n: int):
    with av.open(str(SAMPLE / "ego.mp4")) as src:
        frames = [f.to_ndarray(format="rgb24") for _, f in zip(range(n), src.decode(video=0), strict=False)]
    return frames, read_head_pose_csv(SAMPLE / "head_pose.csv")[:n]


def _wire(res) -> bytes:
    """A FrameResult's bytes without its wall-clock capture time."""
    res = type(res).FromString(res.SerializeToString())
    res.frame.header.capture_time = res.error.header.capture_time = 0
    return res.SerializeToString()


@pytest.mark.slow
def test_the_overlapped_stream_gives_the_frame_by_frame_results_bad_frames_included():
    frames, poses = _frames_and_poses(N)
    poses = poses.copy()
    poses[2] = np.nan  # a frame without a valid headset pose: an error result, the rest go on
    pipe = EmbeddedPipeline("s1", ["front", "orbit"], "realtime")
    root, expected = REST_ROOT, []
    for seq, (rgb, c2w) in enumerate(zip(frames, poses, strict=True)):
        res = pipe.frame(seq, rgb, c2w, root)
        if res.WhichOneof("result") == "frame":
            root = np.asarray(res.frame.theta[:3]) + REST_ROOT
        expected.append(res)
    assert [r.WhichOneof("result") for r in expected] == ["frame", "frame", "error", "frame", "frame", "frame"]
    # every stage that finished a frame timed it, wall and the process's CPU (the rendered frames' render took some)
    assert [len(pipe.times.cpu_ms[s]) for s in ("pose", "render")] == [5, 5] and min(pipe.times.cpu_ms["render"]) > 0
    fresh = EmbeddedPipeline("s1", ["front", "orbit"], "realtime", stages=pipe.stages)  # a new session, same models
    got = list(fresh.stream(zip(frames, poses, strict=True)))
    assert [_wire(r) for r in got] == [_wire(r) for r in expected]
    assert expected[2].error.stage == "pose" and got[2].error.message == expected[2].error.message


def test_the_stream_reraises_its_input_s_failure_and_stops_when_left_early():
    frames, poses = _frames_and_poses(3)
    pipe = EmbeddedPipeline("s1", ["front"], "realtime")

    def broken():
        yield frames[0], poses[0]
        raise OSError("the camera went away")

    with pytest.raises(OSError, match="went away"):
        list(pipe.stream(broken()))
    stream = pipe.stream(zip(frames, poses, strict=True))
    assert next(stream).WhichOneof("result") == "frame"
    stream.close()  # leaving early: the stage threads stop, nothing hangs
    assert not [t for t in threading.enumerate() if t.name.startswith("embedded-")]


@pytest.mark.slow
def test_a_whole_video_streams_as_an_upload_the_ik_stage_shown_the_frames_ahead():
    """stream(total=N) (what `egoavatar run` does) is an upload: the ik stage reads the windowed prior's reach ahead,
    a frame that failed in pose shown as None; its θ are what the stage gives when handed those frames directly."""
    frames, poses = _frames_and_poses(N)
    poses = poses.copy()
    poses[2] = np.nan
    pipe = EmbeddedPipeline("s1", ["front"], "realtime")
    ik = pipe.stages["ik"]
    if ik.windowed is None:
        pytest.skip("no committed windowed motion prior (make motion-prior)")
    got = list(pipe.stream(zip(frames, poses, strict=True), total=N))
    dets = []
    for seq, (rgb, c2w) in enumerate(zip(frames, poses, strict=True)):
        try:
            dets.append(pipe.stages["pose"].process(pipe.ego_frame(seq, rgb, c2w, REST_ROOT, N), None)[0])
        except InvalidInputError:
            dets.append(None)
    state, want, causal_state, causal = None, {}, None, {}
    for seq, d in enumerate(dets):
        if d is None:
            continue
        n = ik.lookahead(d)
        out, state = ik.process_ahead(d, state, dets[seq + 1:seq + 1 + n])
        want[seq] = np.asarray(out.theta)
        out, causal_state = ik.process(d, causal_state)
        causal[seq] = np.asarray(out.theta)
    assert [r.WhichOneof("result") for r in got] == ["frame", "frame", "error", "frame", "frame", "frame"]
    for seq, r in enumerate(got):
        if seq in want:
            np.testing.assert_array_equal(np.asarray(r.frame.theta), want[seq])
    assert any(not np.array_equal(want[s], causal[s]) for s in want)  # the upload's prior is not the live one
