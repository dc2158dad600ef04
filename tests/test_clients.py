"""clients/rest and clients/headset (library and command line) against an in-process gateway."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import av
import pytest
from gateway_harness import local_gateway

from clients.headset.__main__ import main as headset_main
from clients.rest import ApiError, EgoAvatarClient
from clients.rest.__main__ import main as rest_main
from egoavatar.video import Mp4Writer

SAMPLE = Path(__file__).resolve().parents[1] / "assets" / "samples" / "s1_test_hmd"
A = "tokA-test-0001"


@pytest.fixture(scope="module")
def gw(tmp_path_factory):
    with local_gateway(tmp_path_factory.mktemp("jobs")) as g:
        yield g


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("clip")
    w = Mp4Writer(d / "clip.mp4", Fraction(25), 320, 256)
    with av.open(str(SAMPLE / "ego.mp4")) as c:
        for i, f in enumerate(c.decode(video=0)):
            if i == 15:
                break
            w.write(f.to_ndarray(format="rgb24"))
    w.close()
    rows = (SAMPLE / "head_pose.csv").read_text().splitlines()[:16]
    (d / "clip.csv").write_text("\n".join(rows) + "\n")
    return d / "clip.mp4", d / "clip.csv"


def frames_in(path: Path) -> int:
    with av.open(str(path)) as c:
        return sum(1 for _ in c.decode(video=0))


def test_rest_client_library(gw, clip):
    seen: list[int] = []
    with EgoAvatarClient(gw.url, A) as client:
        assert [a["name"] for a in client.avatars()] == ["s1", "s2", "s3"]
        job_id = client.upload(clip[0], clip[1], views="front", progress=seen.append)
        assert sum(seen) == clip[0].stat().st_size  # the progress callback saw every byte
        job = client.wait(job_id, timeout_s=60)
        assert job["state"] == "done" and job["frames_done"] == 15
        assert job_id in [j["id"] for j in client.jobs()]
        with pytest.raises(ApiError) as e:
            client.download(job_id, "frames/99", clip[0].parent / "x.jpg")
        assert e.value.status == 404
        client.delete(job_id)
        with pytest.raises(ApiError, match="HTTP 404"):
            client.job(job_id)
    with EgoAvatarClient(gw.url, "wrong-token") as client, pytest.raises(ApiError) as e:
        client.avatars()
    assert e.value.status == 401


def test_rest_command_line(gw, clip, tmp_path, capsys):
    out = tmp_path / "res"
    assert rest_main(["--url", gw.url, "--token", A, "--quiet", "run", str(clip[0]), "--head-pose", str(clip[1]),
                      "--views", "front,ego", "--out", str(out), "--frame", "0", "--frame", "14"]) == 0
    printed = capsys.readouterr().out
    job_id = printed.split("job: ")[1].split()[0]
    assert "done: 15 frames" in printed
    assert frames_in(out / "video.mp4") == 15
    assert (out / "motion.bvh").read_text().startswith("HIERARCHY")
    for name in ("mesh_000000.glb", "mesh_000014.glb", "gaussians_000000.ply", "gaussians_000014.ply"):
        assert (out / name).stat().st_size > 1000, name
    job = json.loads((out / "job.json").read_text())
    assert job["id"] == job_id and job["downloads"]["motion.bvh"]["motion"] == "pipeline"
    # pass-through stages return no Gaussians: the PLY is made from the mesh, and the client says so
    assert job["downloads"]["gaussians_000000.ply"]["source"].startswith("from-mesh")
    assert f"wrote {out / 'gaussians_000000.ply'} (from-mesh" in printed
    assert rest_main(["--url", gw.url, "--token", A, "status", job_id]) == 0
    assert json.loads(capsys.readouterr().out)["state"] == "done"
    assert rest_main(["--url", gw.url, "--token", A, "download", job_id, "--out", str(tmp_path / "again")]) == 0
    assert frames_in(tmp_path / "again" / "video.mp4") == 15
    assert rest_main(["--url", gw.url, "--token", A, "delete", job_id]) == 0
    capsys.readouterr()
    assert rest_main(["--url", gw.url, "--token", A, "status", job_id]) == 1
    assert "HTTP 404" in capsys.readouterr().err
    assert rest_main(["--url", gw.url, "--token", "nope", "avatars"]) == 1
    assert "HTTP 401" in capsys.readouterr().err
    assert rest_main(["--url", gw.url, "avatars"]) == 2


def test_headset_command_line(gw, clip, tmp_path, capsys):
    out = tmp_path / "frames"
    assert headset_main([str(clip[0]), "--target", gw.grpc_target, "--token", A, "--head-pose", str(clip[1]),
                         "--views", "front,orbit", "--out", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["sent"] == s["received"] == 15 and s["delivered"] + s["dropped"] == 15
    assert set(s["latency"]) == {"p50_ms", "p95_ms", "p99_ms"} and s["latency"]["p50_ms"] > 0
    assert len(list(out.glob("*_front.jpg"))) == s["delivered"] == len(list(out.glob("*_orbit.jpg")))
    assert headset_main([str(clip[0]), "--target", gw.grpc_target, "--token", A, "--frames", "5", "--fast"]) == 0
    text = capsys.readouterr().out
    assert "sent 5, received 5" in text and "p95" in text and "dropped" in text
    assert headset_main([str(clip[0]), "--target", gw.grpc_target, "--token", "nope"]) == 1
    assert "UNAUTHENTICATED" in capsys.readouterr().err
    assert headset_main(["--target", gw.grpc_target, "--token", A]) == 2
