"""Issue #26's chaos acceptance with real processes: a real redis-server (durable, AOF everysec), the four stage
services as processes (pass-through stages with a little work per frame), gateway processes over real HTTP, and
SIGKILL. A job must survive the loss of the gateway that runs it (adopted by the same gateway restarted, or by a
second replica), and the loss of Redis (restarted by `egoavatar stack up` from its append-only file), with every
frame's result exactly once and in order; REST answers 503 with a message while Redis is away.
Run alone with `make chaos`; the recovery figures go to docs/BENCHMARKS.md ("Reliability (issue #26)")."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import threading
import time
from fractions import Fraction
from pathlib import Path

import av
import cv2
import httpx
import numpy as np
import pytest
import redis
from gateway_harness import stack_process, start_gateway, wait_ready

from clients.headset import stream
from egoavatar.pipeline.local_redis import RedisServer
from egoavatar.pipeline.topology import LocalStack
from egoavatar.v1 import egoavatar_pb2 as pb
from egoavatar.video import Mp4Writer

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "assets" / "samples" / "s1_test_hmd"
TOKENS = {"tenantA": "tokA-chaos-0001", "tenantB": "tokB-chaos-0002"}
FRAMES = 60
WORK_S = "0.04"  # per frame and stage: a 60-frame job lasts seconds, long enough to kill things mid-job
STAGES = ["pose", "ik", "geometry", "render"]
FIGURES: dict[str, float] = {}


def auth(tenant: str = "tenantA") -> dict[str, str]:
    return {"Authorization": f"Bearer {TOKENS[tenant]}"}


def grey(seq: int) -> int:
    """The pass-through render stage's grey level for frame ``seq`` (egoavatar.pipeline.stage.PassThrough)."""
    return 96 + (seq * 7) % 64


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("clip")
    frames = []
    with av.open(str(SAMPLE / "ego.mp4")) as c:
        for f in c.decode(video=0):
            frames.append(cv2.resize(f.to_ndarray(format="rgb24"), (160, 128)))
            if len(frames) == FRAMES:
                break
    w = Mp4Writer(d / "clip.mp4", Fraction(25), 160, 128)
    for f in frames:
        w.write(f)
    w.close()
    return d / "clip.mp4"


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """A durable Redis and the four stage services as processes (pass-through)."""
    logs = tmp_path_factory.mktemp("stage-logs")
    server = RedisServer("chaos-redis-pw", durable=True)
    server.start()
    env = {"EGOAVATAR_PASSTHROUGH": "1", "EGOAVATAR_PASSTHROUGH_WORK_S": WORK_S}
    try:
        with LocalStack(server.url, env=env, log_dir=logs, services=STAGES) as stack:
            stack.up(timeout_s=180)
            yield server
    finally:
        server.stop()


class ResultWatch:
    """Every entry of a job's result stream, as it appears (the gateway deletes the stream when the job ends)."""

    def __init__(self, redis_url: str, job_id: str):
        self.r = redis.Redis.from_url(redis_url)
        self.key, self.seqs, self.stop = f"ea:out:{job_id}", [], threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        last = "0-0"
        while not self.stop.is_set():
            try:
                resp = self.r.xread({self.key: last}, count=256, block=100)
            except redis.RedisError:  # Redis killed on purpose
                time.sleep(0.2)
                continue
            for _, items in resp or []:
                for entry_id, fields in items:
                    last = entry_id.decode()
                    res = pb.FrameResult()
                    res.ParseFromString(fields[b"p"])
                    self.seqs.append((res.frame if res.WhichOneof("result") == "frame" else res.error).header.seq)

    def close(self) -> list[int]:
        self.stop.set()
        self.thread.join(5)
        return self.seqs


def submit(url: str, clip: Path, tenant: str = "tenantA") -> str:
    r = httpx.post(f"{url}/v1/jobs", headers=auth(tenant), files={"video": ("c.mp4", clip.read_bytes(), "video/mp4")},
                   timeout=60)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def job_state(url: str, job_id: str, tenant: str = "tenantA") -> dict:
    r = httpx.get(f"{url}/v1/jobs/{job_id}", headers=auth(tenant), timeout=10)
    assert r.status_code == 200, r.text
    return r.json()


def wait_progress(url: str, job_id: str, frames: int, timeout_s: float = 120) -> None:
    deadline = time.monotonic() + timeout_s
    while (job := job_state(url, job_id))["frames_done"] < frames:
        assert job["state"] in ("queued", "running"), job
        assert time.monotonic() < deadline, job
        time.sleep(0.05)


def wait_finished(url: str, job_id: str, timeout_s: float, tenant: str = "tenantA") -> dict:
    deadline = time.monotonic() + timeout_s
    while (job := job_state(url, job_id, tenant))["state"] not in ("done", "failed"):
        assert time.monotonic() < deadline, job
        time.sleep(0.1)
    return job


def check_every_frame_once_in_order(url: str, job_id: str, seqs: list[int], tmp: Path, tenant: str = "tenantA") -> None:
    """The job's results: each frame's result once in the result stream; the stored frames and the MP4 in order."""
    assert sorted(seqs) == list(range(FRAMES)), f"results per frame: {sorted(seqs)}"
    for seq in (0, 1, FRAMES // 2, FRAMES - 1):
        jpg = httpx.get(f"{url}/v1/jobs/{job_id}/frames/{seq}", headers=auth(tenant), timeout=10)
        assert jpg.status_code == 200
        img = cv2.imdecode(np.frombuffer(jpg.content, np.uint8), cv2.IMREAD_GRAYSCALE)
        assert abs(float(img.mean()) - grey(seq)) < 1.0, seq
    video = httpx.get(f"{url}/v1/jobs/{job_id}/video", headers=auth(tenant), timeout=30)
    assert video.status_code == 200
    (tmp / f"{job_id}.mp4").write_bytes(video.content)
    with av.open(str(tmp / f"{job_id}.mp4")) as c:
        levels = [float(f.to_ndarray(format="gray").mean()) for f in c.decode(video=0)]
    assert len(levels) == FRAMES
    off = [i for i, v in enumerate(levels) if abs(v - grey(i)) > 2.5]
    assert not off, f"frames out of place: {off[:10]} ({[round(levels[i], 1) for i in off[:10]]})"


@contextlib.contextmanager
def gateways(pipeline: RedisServer, tmp: Path, n: int):
    data = tmp / "jobs"
    data.mkdir(exist_ok=True)
    gws = [start_gateway(pipeline.url, data, TOKENS, tmp / f"gateway-{i}.log", env={"EGOAVATAR_WARMUP": ""})
           for i in range(n)]
    try:
        for g in gws:
            wait_ready(g)
        yield gws
    finally:
        for g in gws:
            if g.proc.poll() is None:
                g.proc.terminate()
        for g in gws:
            with contextlib.suppress(subprocess.TimeoutExpired):
                g.proc.wait(30)


def runner_pid(redis_url: str, job_id: str) -> int:
    """The pid of the gateway process that runs the job (the runner id is gw-<pid>-<random>)."""
    runner = redis.Redis.from_url(redis_url).hget(f"ea:gw:job:{job_id}", "runner")
    return int(runner.decode().split("-")[1])


def test_kill_9_of_the_gateway_mid_job_the_restarted_gateway_finishes_it(pipeline, clip, tmp_path):
    with gateways(pipeline, tmp_path, 1) as [gw]:
        job_id = submit(gw.url, clip)
        watch = ResultWatch(pipeline.url, job_id)
        wait_progress(gw.url, job_id, FRAMES // 4)
        gw.proc.send_signal(signal.SIGKILL)
        gw.proc.wait(10)
        killed_at = job_state_direct(pipeline.url, job_id)
        assert killed_at["state"] == "running" and int(killed_at["frames_done"]) < FRAMES
        back = start_gateway(pipeline.url, tmp_path / "jobs", TOKENS, tmp_path / "gateway-back.log",
                             env={"EGOAVATAR_WARMUP": ""}, http_port=int(gw.url.rsplit(":", 1)[1]))
        try:
            t_kill = time.monotonic()
            wait_ready(back)
            t_back = time.monotonic()
            job = wait_finished(back.url, job_id, timeout_s=60)
            FIGURES["gateway_restart_s"] = round(t_back - t_kill, 1)
            FIGURES["gateway_kill_job_done_after_return_s"] = round(time.monotonic() - t_back, 1)
            FIGURES["gateway_kill_job_done_after_kill_s"] = round(time.monotonic() - t_kill, 1)
            assert job["state"] == "done", job
            assert time.monotonic() - t_back < 30
            assert job["frames_done"] == FRAMES
            check_every_frame_once_in_order(back.url, job_id, watch.close(), tmp_path)
        finally:
            back.proc.terminate()
            back.proc.wait(30)


def job_state_direct(redis_url: str, job_id: str) -> dict[str, str]:
    raw = redis.Redis.from_url(redis_url).hgetall(f"ea:gw:job:{job_id}")
    return {k.decode(): v.decode() for k, v in raw.items()}


def test_two_gateway_replicas_one_killed_mid_job_the_other_adopts_it(pipeline, clip, tmp_path):
    with gateways(pipeline, tmp_path, 2) as gws:
        jobs = [submit(gws[0].url, clip), submit(gws[1].url, clip, "tenantB")]
        watches = [ResultWatch(pipeline.url, j) for j in jobs]
        wait_progress(gws[0].url, jobs[0], FRAMES // 4)
        pid = runner_pid(pipeline.url, jobs[0])
        victim = next(g for g in gws if g.proc.pid == pid)
        survivor = next(g for g in gws if g is not victim)
        victim.proc.send_signal(signal.SIGKILL)
        victim.proc.wait(10)
        t_kill = time.monotonic()
        for job_id, tenant, watch in zip(jobs, ("tenantA", "tenantB"), watches, strict=True):
            job = wait_finished(survivor.url, job_id, timeout_s=60, tenant=tenant)
            assert job["state"] == "done", job
            check_every_frame_once_in_order(survivor.url, job_id, watch.close(), tmp_path, tenant)
        FIGURES["replica_kill_jobs_done_after_s"] = round(time.monotonic() - t_kill, 1)
        assert time.monotonic() - t_kill < 30 + 20  # the lease (10 s) + the rest of the job


def test_sigterm_hands_a_running_job_to_the_other_replica_at_once(pipeline, clip, tmp_path):
    with gateways(pipeline, tmp_path, 2) as gws:
        job_id = submit(gws[0].url, clip)
        watch = ResultWatch(pipeline.url, job_id)
        wait_progress(gws[0].url, job_id, FRAMES // 4)
        victim = next(g for g in gws if g.proc.pid == runner_pid(pipeline.url, job_id))
        survivor = next(g for g in gws if g is not victim)
        t_term = time.monotonic()
        victim.proc.send_signal(signal.SIGTERM)
        assert victim.proc.wait(60) == 0
        job = wait_finished(survivor.url, job_id, timeout_s=60)
        assert job["state"] == "done", job
        check_every_frame_once_in_order(survivor.url, job_id, watch.close(), tmp_path)
        FIGURES["replica_sigterm_job_done_after_s"] = round(time.monotonic() - t_term, 1)
        assert runner_pid(pipeline.url, job_id) == survivor.proc.pid


def test_kill_9_of_redis_under_stack_up_jobs_continue_and_rest_says_503(clip, tmp_path):
    """`egoavatar stack up` (pass-through stages): kill -9 of its Redis mid-job while a headset streams; the stack
    restarts it from the append-only file; every job from before the kill is kept and completes; REST meanwhile
    answers 503; the live session goes on (every frame answered, frames delivered again after the restart)."""
    env = {"EGOAVATAR_PASSTHROUGH_WORK_S": WORK_S, "EGOAVATAR_WARMUP": ""}
    with stack_process(tmp_path / "logs", TOKENS, passthrough=True, env=env) as st:
        jobs = [submit(st.url, clip, t) for t in ("tenantA", "tenantB", "tenantA")]  # 2 run, 1 waits (2 workers)
        redis_pid = int(subprocess.check_output(["pgrep", "-P", str(st.proc.pid), "redis-server"]).split()[0])
        url = _redis_url(st.proc.pid)  # with the password, which stack up does not print
        watches = [ResultWatch(url, j) for j in jobs]
        wait_progress(st.url, jobs[0], FRAMES // 4)
        headset = LiveStream(st.grpc_target, TOKENS["tenantB"], frames=250)  # 10 s at 25 fps
        time.sleep(1.5)  # everysec: what is older than a second is on disk
        os.kill(redis_pid, signal.SIGKILL)
        t_kill = time.monotonic()
        during = httpx.get(f"{st.url}/v1/jobs/{jobs[0]}", headers=auth(), timeout=10)  # stack up waits 1 s
        assert during.status_code == 503, during.text
        assert "Redis" in during.json()["detail"] and int(during.headers["retry-after"]) >= 1
        client = redis.Redis.from_url(url)
        while True:
            with contextlib.suppress(redis.RedisError):
                if client.ping():
                    break
            assert time.monotonic() - t_kill < 30, "stack up did not restart its Redis"
            time.sleep(0.1)
        FIGURES["redis_back_after_kill_s"] = round(time.monotonic() - t_kill, 1)
        t_back = time.time()
        listed = httpx.get(f"{st.url}/v1/jobs", headers=auth(), timeout=10).json()
        assert {j["id"] for j in listed} >= {jobs[0], jobs[2]}  # no record from before the kill lost
        for job_id, tenant, watch in zip(jobs, ("tenantA", "tenantB", "tenantA"), watches, strict=True):
            job = wait_finished(st.url, job_id, timeout_s=90, tenant=tenant)
            assert job["state"] == "done", job
            check_every_frame_once_in_order(st.url, job_id, watch.close(), tmp_path, tenant)
        FIGURES["redis_kill_jobs_done_after_s"] = round(time.monotonic() - t_kill, 1)
        FIGURES["redis_kill_jobs_kept"] = len(jobs)
        stats = headset.result()
        assert stats.received == stats.sent == 250, stats.summary()  # one answer per frame, through the outage
        after = sum(t > t_back for t in headset.delivered_at)
        assert after > 0, stats.summary()
        FIGURES["redis_kill_live_delivered_before_after"] = [len(headset.delivered_at) - after, after]


class LiveStream:
    """A headset streaming the sample at 25 fps (LIVE) from a thread; when each delivered frame came back."""

    def __init__(self, target: str, token: str, frames: int):
        self.delivered_at: list[float] = []
        self.error: BaseException | None = None
        self.stats = None
        self.thread = threading.Thread(target=self._run, args=(target, token, frames), daemon=True)
        self.thread.start()

    def _run(self, target: str, token: str, frames: int) -> None:
        def on_result(res: pb.FrameResult, t: float) -> None:
            if res.WhichOneof("result") == "frame":
                self.delivered_at.append(t)

        try:
            self.stats = stream(target, token, SAMPLE / "ego.mp4", max_frames=frames, on_result=on_result)
        except BaseException as exc:
            self.error = exc

    def result(self):
        self.thread.join(120)
        if self.error is not None:
            raise self.error
        return self.stats


def _redis_url(stack_pid: int) -> str:
    """EGOAVATAR_REDIS_URL from the environment of one of stack up's services."""
    for pid in subprocess.check_output(["pgrep", "-P", str(stack_pid)]).split():
        for var in Path(f"/proc/{int(pid)}/environ").read_bytes().split(b"\0"):
            if var.startswith(b"EGOAVATAR_REDIS_URL="):
                return var.split(b"=", 1)[1].decode()
    raise AssertionError("no service of stack up has EGOAVATAR_REDIS_URL")


@pytest.fixture(scope="module")
def long_clip(clip, tmp_path_factory) -> Path:
    """The clip five times over (300 frames): REST jobs that outlast a live measurement."""
    with av.open(str(clip)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    path = tmp_path_factory.mktemp("long") / "long.mp4"
    w = Mp4Writer(path, Fraction(25), 160, 128)
    for f in frames * 5:
        w.write(f)
    w.close()
    return path


@pytest.fixture()
def light_pipeline(tmp_path):
    """Like ``pipeline``, with 10 ms of work per frame and stage: a live headset alone does not saturate it (with
    40 ms every stage is busy all the time with the headset's 25 frames/s alone, and any other work costs it frames,
    as CPU-bound stages at full load do: docs/BENCHMARKS.md has the real stages)."""
    server = RedisServer("chaos-light-pw", durable=True)
    server.start()
    env = {"EGOAVATAR_PASSTHROUGH": "1", "EGOAVATAR_PASSTHROUGH_WORK_S": "0.01"}
    try:
        with LocalStack(server.url, env=env, log_dir=tmp_path / "stage-logs", services=STAGES) as stack:
            stack.up(timeout_s=180)
            yield server
    finally:
        server.stop()


def test_a_live_headset_keeps_its_rate_beside_two_tenants_rest_jobs(light_pipeline, long_clip, tmp_path):
    """One headset at 25 fps (LIVE), alone and while tenant A's and tenant B's REST jobs run: at least 80 % of its
    alone frame rate, p95 latency within 1.5x of alone (+ 50 ms for the machine's noise); alone is measured before
    and after (the mean of both: the shared machine's load drifts)."""
    with gateways(light_pipeline, tmp_path, 1) as [gw]:
        def headset() -> dict:
            s = stream(gw.grpc_target, TOKENS["tenantA"], SAMPLE / "ego.mp4", max_frames=150, views=("front",))
            assert s.received == s.sent == 150
            return {"fps": s.summary()["fps_out"], "p95_ms": float(np.percentile(s.latencies_ms, 95))}

        stream(gw.grpc_target, TOKENS["tenantA"], SAMPLE / "ego.mp4", max_frames=10, realtime=False, lossless=True)
        alone = headset()
        jobs = [submit(gw.url, long_clip, t) for t in ("tenantA", "tenantB")]
        wait_progress(gw.url, jobs[0], 10)
        beside = headset()
        states = [job_state(gw.url, j, t) for j, t in zip(jobs, ("tenantA", "tenantB"), strict=True)]
        assert [s["state"] for s in states] == ["running", "running"]  # the jobs ran all along
        # fair shares: the tenants' jobs take turns, a job's in-flight window (32 frames) at a time; neither starves
        deadline = time.monotonic() + 60
        while min(job_state(gw.url, j, t)["frames_done"] for j, t in zip(jobs, ("tenantA", "tenantB"), strict=True)) < 40:
            assert time.monotonic() < deadline
            time.sleep(0.2)
        for j, t in zip(jobs, ("tenantA", "tenantB"), strict=True):
            httpx.delete(f"{gw.url}/v1/jobs/{j}", headers=auth(t), timeout=10)
        after = headset()
        alone = {k: (alone[k] + after[k]) / 2 for k in alone}
        FIGURES["live_alone_fps_p95_ms"] = [round(alone["fps"], 2), round(alone["p95_ms"], 1)]
        FIGURES["live_beside_two_jobs_fps_p95_ms"] = [beside["fps"], round(beside["p95_ms"], 1)]
        assert beside["fps"] >= 0.8 * alone["fps"], (alone, beside)
        assert beside["p95_ms"] <= 1.5 * alone["p95_ms"] + 50, (alone, beside)


def test_zz_figures():
    print(json.dumps(FIGURES))
