"""End to end with processes: `egoavatar stack up --passthrough` (redis, the four stage services and the
gateway as child processes), the sample through clients/rest and clients/headset, crash restart,
Redis auth, and a clean SIGTERM."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import av
import pytest
import redis

from egoavatar.pipeline.topology import free_port

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "assets" / "samples" / "s1_test_hmd"
TOKEN = "tokA-e2e-0001"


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
    logs = tmp_path_factory.mktemp("logs")
    port, grpc_port = free_port(), free_port()
    err = open(logs / "stack.err", "w+")  # noqa: SIM115 - read after the process ends
    proc = subprocess.Popen([sys.executable, "-m", "egoavatar.cli.stack", "up", "--port", str(port), "--grpc-port",
                             str(grpc_port), "--token", f"tenantA:{TOKEN}", "--token", "tenantB:tokB-e2e-0002",
                             "--passthrough", "--log-dir", str(logs)], cwd=ROOT, stdout=subprocess.PIPE, stderr=err,
                            text=True)
    line = proc.stdout.readline()  # blocks until ready (or the process dies)
    assert line == f"gateway: http://127.0.0.1:{port}\n", (line, (logs / "stack.err").read_text())
    err.seek(0)
    redis_port = int(re.search(r"redis: 127\.0\.0\.1:(\d+)", err.read()).group(1))
    yield {"proc": proc, "url": f"http://127.0.0.1:{port}", "grpc": f"127.0.0.1:{grpc_port}", "redis_port": redis_port,
           "logs": logs}
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)


def run_client(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "EGOAVATAR_TOKEN": TOKEN})


@pytest.mark.slow
def test_stack_end_to_end(stack, tmp_path):
    out = tmp_path / "results"
    t = time.monotonic()
    r = run_client("clients.rest", "--url", stack["url"], "--quiet", "run", str(SAMPLE / "ego.mp4"), "--head-pose",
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

    r = run_client("clients.headset", "--target", stack["grpc"], str(SAMPLE / "ego.mp4"), "--head-pose",
                   str(SAMPLE / "head_pose.csv"), "--views", "front,ego")
    assert r.returncode == 0, r.stderr
    print(r.stdout)
    m = re.search(r"sent (\d+), received (\d+), rendered (\d+), dropped (\d+)", r.stdout)
    sent, received, rendered, _dropped = map(int, m.groups())
    assert sent == received == 300 and rendered >= 240
    p50 = float(re.search(r"p50 ([\d.]+) ms", r.stdout).group(1))
    assert 0 < p50 < 500


@pytest.mark.slow
def test_stack_security_restart_and_sigterm(stack):
    # Redis has a password; the services listen on the loopback interface only
    with pytest.raises(redis.AuthenticationError):
        redis.Redis(port=stack["redis_port"]).xlen("ea:in:pose")
    kids = children(stack["proc"].pid)
    stages = {pid: cmd for pid, cmd in kids.items() if "services/" in cmd or "services.gateway" in cmd}
    assert len(stages) == 5, kids
    # a crashed stage comes back
    render = next(pid for pid, cmd in stages.items() if "services/render/server.py" in cmd)
    os.kill(render, signal.SIGKILL)
    deadline = time.monotonic() + 15
    while not any("services/render/server.py" in c and p != render for p, c in children(stack["proc"].pid).items()):
        assert time.monotonic() < deadline, "render was not restarted"
        time.sleep(0.2)
    # SIGTERM stops everything, cleanly
    stack["proc"].send_signal(signal.SIGTERM)
    assert stack["proc"].wait(30) == 0
    for pid in stages:
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text()
    log = (stack["logs"] / "gateway-0.log").read_text()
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
