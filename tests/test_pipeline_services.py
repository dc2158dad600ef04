"""The compose topology as real processes: crash recovery with kill -9, scaling, bad input.

These run the stage services in pass-through mode (the transport under test, models aside); the
end-to-end run with the real models is in test_pipeline_e2e.py."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import av
import cv2
import pytest
from redis_server import redis_server

from egoavatar.pipeline.client import ResultReader, result_header, submit
from egoavatar.pipeline.healthcheck import check
from egoavatar.pipeline.messages import ego_frame
from egoavatar.pipeline.topology import LocalStack, interpolate, load_compose
from egoavatar.pipeline.transport import RedisBus
from egoavatar.v1 import egoavatar_pb2 as pb

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "assets" / "samples" / "s1_test_hmd" / "ego.mp4"
PASS = {"EGOAVATAR_PASSTHROUGH": "1", "EGOAVATAR_PASSTHROUGH_WORK_S": "0.004", "EGOAVATAR_LEASE_MS": "1000",
        "EGOAVATAR_CLAIM_IDLE_MS": "1000", "EGOAVATAR_BLOCK_MS": "50"}


def sample_frames(n: int) -> list[bytes]:
    out = []
    with av.open(str(SAMPLE)) as c:
        for f in c.decode(video=0):
            _ok, jpg = cv2.imencode(".jpg", f.to_ndarray(format="bgr24"))
            out.append(jpg.tobytes())
            if len(out) == n:
                break
    return out


def push(bus: RedisBus, session: str, images: list[bytes], start: int = 0, delay_s: float = 0.0) -> None:
    for i, img in enumerate(images, start):
        submit(bus, ego_frame(img, "jpeg", 320, 256, session_id=session, seq=i, avatar="s1"))
        if delay_s:
            time.sleep(delay_s)


def test_compose_interpolation_and_services():
    compose = load_compose()
    assert {"redis", "pose", "ik", "geometry", "render"} <= set(compose["services"])
    assert interpolate("redis://:${REDIS_PASSWORD:-x}@redis", {}) == "redis://:x@redis"
    assert interpolate("${A}-$$B", {"A": "1"}) == "1-$B"
    for name in ("pose", "ik", "geometry", "render"):
        spec = compose["services"][name]
        assert "container_name" not in spec and "ports" not in spec  # scalable workers
        assert spec["environment"]["EGOAVATAR_STAGE"] == name


@pytest.mark.slow
def test_kill_9_of_each_stage_loses_nothing(tmp_path):
    images = sample_frames(120)
    with redis_server() as url, LocalStack(url, env=PASS, log_dir=tmp_path) as stack:
        stack.up()
        bus = RedisBus.from_url(url)
        reader = ResultReader(bus, "crash")
        got, recoveries = [], {}
        push(bus, "crash", images[:30])
        got += reader.collect(30, 60)
        for k, stage in enumerate(("pose", "ik", "geometry", "render")):
            victim = next(p for p in stack.procs if p.service == stage)
            push(bus, "crash", images[30 + 20 * k: 40 + 20 * k], start=30 + 20 * k, delay_s=0.002)
            stack.kill(victim, signal.SIGKILL)  # mid-stream
            t_kill = time.monotonic()
            push(bus, "crash", images[40 + 20 * k: 50 + 20 * k], start=40 + 20 * k)
            replacement = stack.start(stage)
            stack.wait_ready(procs=[replacement])
            got += reader.collect(20, 60)
            recoveries[stage] = time.monotonic() - t_kill
        seqs = [result_header(r).seq for r in got]
        assert seqs == list(range(110)), seqs
        assert all(r.WhichOneof("result") == "frame" for r in got)
        assert bus.r.xlen(bus.out_stream("crash")) == 110  # no duplicates
        print("recovery seconds:", {k: round(v, 2) for k, v in recoveries.items()})


@pytest.mark.slow
def test_two_replicas_two_sessions(tmp_path):
    images = sample_frames(60)
    replicas = {"pose": 2, "ik": 2, "geometry": 2, "render": 2}
    with redis_server() as url, LocalStack(url, replicas=replicas, env=PASS, log_dir=tmp_path) as stack:
        stack.up()
        assert sum(check("127.0.0.1", p.grpc_port) for p in stack.procs) == 8
        bus = RedisBus.from_url(url)
        for s in ("one", "two"):
            push(bus, s, images)
        for s in ("one", "two"):
            res = ResultReader(bus, s).collect(60, 60)
            assert [result_header(r).seq for r in res] == list(range(60))
            assert all(r.WhichOneof("result") == "frame" for r in res)
            workers = {sp.worker for r in res for sp in r.frame.header.trace.spans if sp.stage == "render"}
        assert len(workers) >= 1


def test_sigterm_is_graceful(tmp_path):
    with redis_server() as url, LocalStack(url, env=PASS, log_dir=tmp_path, services=["ik"]) as stack:
        stack.up()
        p = stack.procs[0]
        t = time.monotonic()
        stack.kill(p, signal.SIGTERM)
        assert p.popen.returncode == 0 and time.monotonic() - t < 8


def test_direct_calls_keep_state_for_a_bounded_number_of_sessions():
    from egoavatar.pipeline.messages import STAGE_TYPES
    from egoavatar.pipeline.stage import PassThrough
    from services.stage import StageServicer

    servicer = StageServicer(PassThrough("ik", *STAGE_TYPES["ik"], stateful=True), max_sessions=3)
    for s in ("a", "b", "c", "a", "d"):  # "b" is the least recently used when "d" arrives
        d = pb.PoseDetections()
        d.header.session_id, d.header.seq = s, servicer.states.get(s, -1) + 1
        servicer._one(d, None)
    assert list(servicer.states) == ["c", "a", "d"] and servicer.states["a"] == 1
