"""End to end with processes: `egoavatar stack up` (redis, the four stage services and the gateway as child
processes). With the real stages (the committed S1 models): a short clip of the sample through
clients/rest (MP4, BVH, GLB, predicted Gaussians) and clients/headset in live mode. With
`--passthrough`: the whole sample through both clients, crash restart, Redis auth, a clean SIGTERM."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
import redis
from gateway_harness import stack_process

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "assets" / "samples" / "s1_test_hmd"
TOKEN = "tokA-e2e-0001"
N_SHORT = 40


def children(pid: int) -> dict[int, str]:
    """{pid: command line} of the processes whose parent is ``pid``."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                    out[int(d.name)] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except (OSError, ValueError, IndexError):
                pass
    return out


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    with stack_process(tmp_path_factory.mktemp("logs"), {"tenantA": TOKEN, "tenantB": "tokB-e2e-0002"},
                       passthrough=True) as s:
        yield s


@pytest.fixture(scope="module")
def real_stack(tmp_path_factory):
    """The real stage services; a generous drain so that a loaded machine still answers every live frame."""
    with stack_process(tmp_path_factory.mktemp("real-logs"), {"tenantA": TOKEN},
                       env={"EGOAVATAR_LIVE_DRAIN_S": "60"}) as s:
        yield s


@pytest.fixture(scope="module")
def short_clip(tmp_path_factory) -> tuple[Path, Path]:
    """The sample's first N_SHORT frames as a new MP4 (PyAV) and the matching head-pose rows."""
    d = tmp_path_factory.mktemp("short")
    with av.open(str(SAMPLE / "ego.mp4")) as src, av.open(str(d / "ego.mp4"), "w") as dst:
        out = dst.add_stream("libx264", rate=25)
        out.width, out.height, out.pix_fmt = 320, 256, "yuv420p"
        for i, frame in enumerate(src.decode(video=0)):
            if i == N_SHORT:
                break
            dst.mux(out.encode(av.VideoFrame.from_ndarray(frame.to_ndarray(format="rgb24"), format="rgb24")))
        dst.mux(out.encode())
    rows = (SAMPLE / "head_pose.csv").read_text().splitlines()
    (d / "head_pose.csv").write_text("\n".join(rows[: N_SHORT + 1]) + "\n")
    return d / "ego.mp4", d / "head_pose.csv"


def small_camera(head_pose_csv: Path, size: int = 96) -> dict:
    """A fixed 96x96 virtual camera 3.5 m in front of where the wearer starts, wide enough for the first seconds."""
    from egoavatar.cameras import look_at
    from egoavatar.studio.capture import read_head_pose_csv

    head = read_head_pose_csv(head_pose_csv)[0][:3, 3]
    target = np.array([head[0], 0.9, head[2]])
    return {"name": "small", "width": size, "height": size, "fov_deg": 60.0,
            "world_to_camera": look_at(target + np.array([0.0, 0.3, 3.5]), target).tolist()}


def avatar_pixels(rgb: np.ndarray) -> float:
    """Fraction of the pixels brighter than the black background."""
    return float((rgb.max(axis=-1) > 40).mean())


def run_client(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "EGOAVATAR_TOKEN": TOKEN})


@pytest.mark.slow
def test_real_stages_end_to_end(real_stack, short_clip, tmp_path):
    import json

    from egoavatar.bvh import parse_bvh
    from egoavatar.splatting import load_ply

    video, head_pose = short_clip
    out = tmp_path / "results"
    t = time.monotonic()
    r = run_client("clients.rest", "--url", real_stack.url, "--quiet", "run", str(video), "--head-pose", str(head_pose),
                   "--views", json.dumps([small_camera(head_pose)]), "--outputs", "gaussians", "--frame", "0",
                   "--frame", str(N_SHORT - 1), "--out", str(out), timeout=600)
    assert r.returncode == 0, r.stderr + r.stdout
    print(f"{N_SHORT} frames, real stages: upload to results {time.monotonic() - t:.1f} s")
    job = json.loads((out / "job.json").read_text())
    stages = job["timings"]["stages"]
    assert job["motion"] == "pipeline" and stages["geometry"]["mean_ms"] > 5 and stages["render"]["mean_ms"] > 5, stages
    with av.open(str(out / "video.mp4")) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == N_SHORT and frames[0].shape == (96, 96, 3)  # one frame per input frame
    covered = [avatar_pixels(f) for f in frames]
    assert min(covered) > 0.01 and max(covered) < 0.6, covered  # the avatar on a black background, every frame
    assert np.abs(frames[0].astype(int) - frames[-1]).mean() > 1  # it moves
    bvh = parse_bvh((out / "motion.bvh").read_text())
    assert bvh.num_frames == N_SHORT and abs(bvh.frame_time - 0.04) < 1e-3
    assert np.ptp(bvh.motion, axis=0).max() > 1.0  # solved motion, not the rest pose repeated (degrees / cm)
    for seq in (0, N_SHORT - 1):
        assert job["downloads"][f"mesh_{seq:06d}.glb"]["source"] == "pipeline"
        assert (out / f"mesh_{seq:06d}.glb").read_bytes()[:4] == b"glTF"
        assert job["downloads"][f"gaussians_{seq:06d}.ply"]["source"] == "pipeline"  # the predicted Gaussians
        g = load_ply(out / f"gaussians_{seq:06d}.ply")
        assert g.means.shape[0] > 1000 and bool(np.isfinite(g.means.numpy()).all())
        assert float(np.ptp(g.means.numpy()[:, 1])) > 1.0  # spread over a standing body's height

    live = tmp_path / "live"
    r = run_client("clients.headset", "--target", real_stack.grpc_target, str(video), "--head-pose", str(head_pose),
                   "--out", str(live), "--json", timeout=300)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    print(json.dumps(s))
    assert s["sent"] == s["received"] == N_SHORT and s["delivered"] + sum(s["errors"].values()) == N_SHORT
    assert set(s["errors"]) <= {"dropped"} and s["delivered"] >= 3, s
    assert 0 < s["latency"]["p50_ms"] <= s["latency"]["p99_ms"] < 30000
    assert s["stage_mean_ms"]["geometry"] > 5 and s["stage_mean_ms"]["render"] > 5
    jpgs = sorted(live.glob("*_front.jpg"))
    assert len(jpgs) == s["delivered"]
    for jpg in jpgs:
        assert 0.01 < avatar_pixels(cv2.imread(str(jpg))) < 0.6, jpg


@pytest.mark.slow
def test_stack_end_to_end(stack, tmp_path):
    out = tmp_path / "results"
    t = time.monotonic()
    r = run_client("clients.rest", "--url", stack.url, "--quiet", "run", str(SAMPLE / "ego.mp4"), "--head-pose",
                   str(SAMPLE / "head_pose.csv"), "--out", str(out), "--frame", "0")
    assert r.returncode == 0, r.stderr
    print(f"upload to results: {time.monotonic() - t:.1f} s")
    with av.open(str(out / "video.mp4")) as c:
        assert sum(1 for _ in c.decode(video=0)) == 300  # one frame per input frame
    bvh = (out / "motion.bvh").read_text()
    assert bvh.startswith("HIERARCHY") and "Frames: 300" in bvh
    from egoavatar.splatting import load_ply

    assert load_ply(out / "gaussians_000000.ply").means.shape[0] > 1000
    assert (out / "mesh_000000.glb").read_bytes()[:4] == b"glTF"

    r = run_client("clients.headset", "--target", stack.grpc_target, str(SAMPLE / "ego.mp4"), "--head-pose",
                   str(SAMPLE / "head_pose.csv"), "--views", "front,ego")
    assert r.returncode == 0, r.stderr
    print(r.stdout)
    m = re.search(r"sent (\d+), received (\d+), rendered (\d+), dropped (\d+)", r.stdout)
    sent, received, rendered, dropped = map(int, m.groups())
    # LIVE flow: every frame is answered, rendered or dropped; how many render depends on the machine's load (the
    # frame rate is a benchmark figure: benchmarks/bench_gateway.py), not on correctness
    assert sent == received == 300 and rendered + dropped == 300 and rendered > 0
    p50 = float(re.search(r"p50 ([\d.]+) ms", r.stdout).group(1))
    assert 0 < p50 < 2000  # bounded (LIVE drops instead of queueing), with room for a loaded machine


@pytest.mark.slow
def test_stack_security_restart_and_sigterm(stack):
    # Redis has a password; the services listen on the loopback interface only
    with pytest.raises(redis.AuthenticationError):
        redis.Redis.from_url(stack.redis_url).xlen("ea:in:pose")
    kids = children(stack.proc.pid)
    stages = {pid: cmd for pid, cmd in kids.items() if cmd.split()[1:3] == ["-m", "services"]}  # egoavatar-service NAME
    assert len(stages) == 5, kids
    # a crashed stage comes back
    render = next(pid for pid, cmd in stages.items() if cmd.split()[1:] == ["-m", "services", "render"])
    os.kill(render, signal.SIGKILL)
    deadline = time.monotonic() + 15
    while not any(c.split()[1:] == ["-m", "services", "render"] and p != render for p, c in children(stack.proc.pid).items()):
        assert time.monotonic() < deadline, "render was not restarted"
        time.sleep(0.2)
    # SIGTERM stops everything, cleanly
    stack.proc.send_signal(signal.SIGTERM)
    assert stack.proc.wait(30) == 0
    for pid in stages:
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text()
    log = (stack.logs / "gateway-0.log").read_text()
    assert "gateway stopped" in log


def test_stack_up_refuses_bad_options():
    r = subprocess.run([sys.executable, "-m", "egoavatar.cli.stack", "up", "--replicas", "teleporter=2"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "SERVICE=N" in r.stderr and r.stdout == ""


def test_gateway_process_refuses_unsafe_configuration():
    env = {k: v for k, v in os.environ.items() if not k.startswith("EGOAVATAR_")}
    r = subprocess.run([sys.executable, "-m", "services.gateway.server"], cwd=ROOT, capture_output=True, text=True,
                       timeout=60, env={**env, "EGOAVATAR_ENVIRONMENT": "production",
                                        "EGOAVATAR_REDIS_URL": "redis://:change-me@redis:6379/0"})
    assert r.returncode == 2
    assert "EGOAVATAR_TOKENS is empty" in r.stderr and "placeholder" in r.stderr
