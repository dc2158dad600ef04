"""The compose stack in Docker (issue #20), run by `make compose-test` (deploy/compose/compose-test.sh builds the
images and sets EGOAVATAR_COMPOSE_TEST=1; skipped otherwise): docker-compose.yml with deploy/compose/test.yml
(host networking, loopback, port ranges), render and pose scaled to 2, a 40-frame REST job rendered through a
`docker kill` of a render replica, tenants kept apart, then `compose down -v`. Prints the figures."""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import time
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import av
import httpx
import numpy as np
import pytest
import redis
from test_gateway_e2e import avatar_pixels
from test_readiness import _free_run

from egoavatar.pipeline.topology import distinct_ports
from egoavatar.pipeline.transport import RedisBus
from egoavatar.v1 import egoavatar_pb2 as pb
from egoavatar.video import Mp4Writer

pytestmark = pytest.mark.skipif(os.environ.get("EGOAVATAR_COMPOSE_TEST") != "1",
                                reason="needs the Docker engine and the images: make compose-test")

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "assets" / "samples" / "s1_test_hmd"
IMAGE = os.environ.get("EGOAVATAR_COMPOSE_IMAGE", "egoavatar:compose-test")
FRAMES = 40
SCALE = {"render": 2, "pose": 2}
EXPECTED = {"redis": 1, "pose": 2, "ik": 1, "geometry": 1, "render": 2, "gateway": 1}
TOKENS = {"tenantA": secrets.token_hex(16), "tenantB": secrets.token_hex(16)}
FIGURES: dict[str, float | str] = {}


@dataclass
class Stack:
    compose: list[str]
    env: dict[str, str]
    url: str
    redis_url: str
    logs: Path
    containers: dict[str, list[str]] = field(default_factory=dict)

    def run(self, *args: str, timeout: float = 300) -> str:
        r = subprocess.run([*self.compose, *args], env=self.env, cwd=ROOT, capture_output=True, text=True,
                           timeout=timeout)
        assert r.returncode == 0, f"docker compose {' '.join(args)}: {r.stderr[-3000:]}"
        return r.stdout

    def ps(self) -> list[dict]:
        out = self.run("ps", "--all", "--format", "json")
        return [json.loads(line) for line in out.splitlines() if line.strip()]


def _docker(*args: str, timeout: float = 120) -> str:
    r = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"docker {' '.join(args)}: {r.stderr[-2000:]}"
    return r.stdout


def _networks() -> set[str]:
    return set(_docker("network", "ls", "--format", "{{.Name}}").split())


@pytest.fixture(scope="module")
def stack(tmp_path_factory) -> Stack:
    logs = tmp_path_factory.mktemp("compose")
    # 4 gRPC ports per stage (2 replicas at most), 8 metrics ports for the 6 stage containers
    ranges = {s: _free_run(8 if s == "metrics" else 4) for s in ("pose", "ik", "geometry", "render", "metrics")}
    env = {**os.environ,
           "REDIS_PASSWORD": secrets.token_hex(24),
           "EGOAVATAR_TOKENS": ",".join(f"{t}:{k}" for t, k in TOKENS.items()),
           "EGOAVATAR_VERSION": IMAGE.rsplit(":", 1)[1],
           "CT_REDIS_IMAGE": os.environ.get("EGOAVATAR_COMPOSE_REDIS_IMAGE", "egoavatar-redis:bookworm"),
           **dict(zip(("CT_REDIS_PORT", "CT_HTTP_PORT", "CT_HEADSET_PORT"), map(str, distinct_ports(3)), strict=True)),
           "CT_METRICS_PORTS": f"{ranges['metrics']}-{ranges['metrics'] + 7}",
           **{f"CT_{s.upper()}_PORTS": f"{p}-{p + 3}" for s, p in ranges.items() if s != "metrics"}}
    project = f"egoavatar-ct-{os.getpid()}"
    compose = ["docker", "compose", "-p", project, "-f", "docker-compose.yml", "-f", "deploy/compose/test.yml"]
    s = Stack(compose, env, f"http://127.0.0.1:{env['CT_HTTP_PORT']}",
              f"redis://:{env['REDIS_PASSWORD']}@127.0.0.1:{env['CT_REDIS_PORT']}/0", logs)
    # the networking rule: the resolved model has no network of its own, every service is on the host's
    model = json.loads(s.run("config", "--format", "json"))
    assert not model.get("networks"), model.get("networks")
    for name, svc in model["services"].items():
        assert svc.get("network_mode") == "host" and not svc.get("ports") and not svc.get("networks"), name
    before = _networks()
    scale = [a for svc, n in SCALE.items() for a in ("--scale", f"{svc}={n}")]
    t0 = time.monotonic()
    try:
        s.run("up", "--detach", "--no-build", "--wait", "--wait-timeout", "900", *scale, timeout=960)
        FIGURES["cold_start_to_healthy_s"] = round(time.monotonic() - t0, 1)
        assert _networks() == before  # no network was created
        for c in s.ps():
            s.containers.setdefault(c["Service"], []).append(c["Name"])
        yield s
    finally:
        (logs / "compose.log").write_text(subprocess.run([*compose, "logs", "--no-color", "--timestamps"], env=env,
                                                         cwd=ROOT, capture_output=True, text=True).stdout)
        s.run("down", "--volumes", "--timeout", "30")
        left = _docker("ps", "-a", "-q", "--filter", f"label=com.docker.compose.project={project}").split()
        volumes = _docker("volume", "ls", "-q", "--filter", f"label=com.docker.compose.project={project}").split()
        assert not left and not volumes, (left, volumes)
        print(f"\ncompose logs: {logs / 'compose.log'}")
        _write_figures()


def _write_figures() -> None:
    FIGURES["image"] = IMAGE
    FIGURES["image_size_mb"] = round(int(_docker("image", "inspect", "-f", "{{.Size}}", IMAGE).strip()) / 1e6)
    if os.environ.get("EGOAVATAR_COMPOSE_BUILD_S"):
        FIGURES["offline_build_s"] = float(os.environ["EGOAVATAR_COMPOSE_BUILD_S"])
    print("figures: " + json.dumps(FIGURES))
    if os.environ.get("EGOAVATAR_COMPOSE_FIGURES"):
        Path(os.environ["EGOAVATAR_COMPOSE_FIGURES"]).write_text(json.dumps(FIGURES, indent=1) + "\n")


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> tuple[Path, Path]:
    """The sample's first FRAMES frames (MP4) and their head-pose rows."""
    d = tmp_path_factory.mktemp("clip")
    with av.open(str(SAMPLE / "ego.mp4")) as c:
        frames = [f.to_ndarray(format="rgb24") for _, f in zip(range(FRAMES), c.decode(video=0), strict=False)]
    w = Mp4Writer(d / "clip.mp4", Fraction(25), frames[0].shape[1], frames[0].shape[0])
    for f in frames:
        w.write(f)
    w.close()
    rows = (SAMPLE / "head_pose.csv").read_text().splitlines()
    (d / "clip.csv").write_text("\n".join(rows[: FRAMES + 1]) + "\n")
    return d / "clip.mp4", d / "clip.csv"


def auth(tenant: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {TOKENS[tenant]}"}


@pytest.mark.skipif(os.environ.get("EGOAVATAR_COMPOSE_COMPARE") != "1", reason="the comparison: EGOAVATAR_COMPOSE_COMPARE=1")
def test_the_same_job_through_egoavatar_stack_up(clip, tmp_path):
    """Before the containers start (the module's stack fixture is made on first use): the baseline figure."""
    from gateway_harness import stack_process
    from redis_server import redis_server

    with redis_server() as url, stack_process(tmp_path / "logs", TOKENS, redis_url=url, replicas="render=2,pose=2") as st:
        run_job(st.url, url, clip)  # the first job loads nothing (warm-up did) but fills caches: measure the second
        run = run_job(st.url, url, clip)
        check_rendered(st.url, run, tmp_path)
    FIGURES["stack_up_job_frames_per_s"] = round(FRAMES / run.seconds, 2)


def test_the_stack_is_healthy_scaled_and_on_loopback(stack):
    running: dict[str, list[dict]] = {}
    for c in stack.ps():
        running.setdefault(c["Service"], []).append(c)
    assert {k: len(v) for k, v in running.items()} == EXPECTED
    for name, cs in running.items():
        for c in cs:
            assert c["State"] == "running" and c["Health"] == "healthy", (name, c["State"], c["Health"])
    with httpx.Client(base_url=stack.url, timeout=30) as http:
        ready = http.get("/readyz")
        assert ready.status_code == 200 and ready.json()["checks"]["warm"] == "ok", ready.json()
        assert http.get("/v1/avatars", headers=auth("tenantA")).status_code == 200
        assert http.get("/v1/jobs").status_code == 401
    gateway = stack.containers["gateway"][0]
    for client in ("egoavatar-rest", "egoavatar-headset"):  # the clients are in the image
        assert "--token" in _docker("exec", gateway, client, "--help")
    for name in stack.containers["render"]:  # read-only root, not root, host network
        cfg = json.loads(_docker("inspect", name))[0]["HostConfig"]
        assert cfg["NetworkMode"] == "host" and cfg["ReadonlyRootfs"] is True
    # the replicas of a stage took distinct ports of their range (the same settings, one network namespace)
    ports = {c: json.loads(_docker("inspect", c))[0]["Config"]["Env"] for c in stack.containers["render"]}
    assert len({tuple(sorted(e for e in env if e.startswith("EGOAVATAR_GRPC_PORT="))) for env in ports.values()}) == 1
    served = set()
    for c in stack.containers["render"]:
        log = subprocess.run(["docker", "logs", c], capture_output=True, text=True).stdout
        line = next(json.loads(x) for x in log.splitlines() if '"stage render serving' in x)
        served.add(line["msg"].split("gRPC ")[1].split(",")[0])
    assert len(served) == 2, served


@dataclass
class JobRun:
    job: dict
    headers: list[pb.FrameHeader]  # every entry of the job's result stream, duplicates included
    seconds: float  # upload to done
    killed: str | None = None


def run_job(url: str, redis_url: str, clip: tuple[Path, Path], kill: str | None = None, kill_after: int = 8) -> JobRun:
    """Upload ``clip`` as tenantA (one `front` view), read the job's result stream as it fills (the gateway deletes
    it at the end) and, after ``kill_after`` results, `docker kill` the container ``kill``."""
    video, head_pose = clip
    bus = RedisBus(redis.Redis.from_url(redis_url))
    with httpx.Client(base_url=url, timeout=120) as http:
        t0 = time.monotonic()
        r = http.post("/v1/jobs", headers=auth("tenantA"), data={"views": "front", "avatar": "s1"},
                      files={"video": ("clip.mp4", video.read_bytes(), "video/mp4"),
                             "head_pose": ("head_pose.csv", head_pose.read_bytes(), "text/csv")})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        headers, last, killed, job = [], "0-0", None, {}
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            for _, items in bus.r.xread({bus.out_stream(job_id): last}, count=256, block=100) or []:
                for entry_id, fields in items:
                    last = entry_id
                    res = pb.FrameResult()
                    res.ParseFromString(fields[b"p"])
                    assert res.WhichOneof("result") == "frame", res.error
                    headers.append(res.frame.header)
            if kill and killed is None and len(headers) >= kill_after:
                _docker("kill", kill)  # mid-job: the survivor claims the victim's pending frames
                killed = kill
            job = http.get(f"/v1/jobs/{job_id}", headers=auth("tenantA")).json()
            if job["state"] in ("done", "failed"):
                break
        assert job.get("state") == "done", job
        return JobRun(job, headers, time.monotonic() - t0, killed)


def check_rendered(url: str, run: JobRun, tmp_path: Path) -> None:
    """Every frame exactly once, and the MP4 has FRAMES frames of rendered avatar."""
    job_id = run.job["id"]
    assert run.job["frames_done"] == run.job["frames_total"] == FRAMES
    seqs = sorted(h.seq for h in run.headers)
    assert seqs == list(range(FRAMES)), seqs
    with httpx.Client(base_url=url, timeout=120) as http:
        mp4 = http.get(f"/v1/jobs/{job_id}/video", headers=auth("tenantA"))
        assert mp4.status_code == 200
    (tmp_path / f"{job_id}.mp4").write_bytes(mp4.content)
    with av.open(str(tmp_path / f"{job_id}.mp4")) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == FRAMES
    covered = [avatar_pixels(f) for f in frames]
    assert min(covered) > 0.01 and max(covered) < 0.6, covered  # the avatar on a black background, every frame
    assert np.abs(frames[0].astype(int) - frames[-1]).mean() > 1  # it moves


def test_a_rest_job_renders_every_frame(stack, clip, tmp_path):
    run_job(stack.url, stack.redis_url, clip)  # as for stack up: the second job is the figure
    run = run_job(stack.url, stack.redis_url, clip)
    check_rendered(stack.url, run, tmp_path)
    FIGURES["job_frames_per_s"] = round(FRAMES / run.seconds, 2)
    FIGURES["job_seconds"] = round(run.seconds, 1)


def test_a_render_replica_killed_mid_job_loses_no_frame(stack, clip, tmp_path):
    victim = stack.containers["render"][0]
    run = run_job(stack.url, stack.redis_url, clip, kill=victim)
    assert run.killed == victim
    check_rendered(stack.url, run, tmp_path)
    workers = {s.worker for h in run.headers for s in h.trace.spans if s.stage == "render"}
    assert len(workers) == 2, workers  # the victim rendered some frames, the survivor the rest
    states = {c["Name"]: c["State"] for c in stack.ps() if c["Service"] == "render"}
    assert states[victim] == "exited" and list(states.values()).count("running") == 1, states
    FIGURES["killed_job_seconds"] = round(run.seconds, 1)


def test_a_tenant_cannot_read_another_tenants_job(stack, clip):
    with httpx.Client(base_url=stack.url, timeout=60) as http:
        jobs = http.get("/v1/jobs", headers=auth("tenantA")).json()
        assert jobs, "tenantA has no job"
        job_id = jobs[0]["id"]
        assert http.get(f"/v1/jobs/{job_id}", headers=auth("tenantA")).status_code == 200
        for path in (f"/v1/jobs/{job_id}", f"/v1/jobs/{job_id}/video", f"/v1/jobs/{job_id}/frames/0",
                     f"/v1/jobs/{job_id}/motion.bvh"):
            assert http.get(path, headers=auth("tenantB")).status_code == 404, path
        assert http.delete(f"/v1/jobs/{job_id}", headers=auth("tenantB")).status_code == 404
        assert job_id not in {j["id"] for j in http.get("/v1/jobs", headers=auth("tenantB")).json()}
