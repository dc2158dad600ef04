"""The stage services with their real models (not pass-through): bad input next to a good session, and
kill -9 of a stateful worker and the render worker mid-stream. Few frames and a 64-pixel output view
keep them short; test_pipeline_services.py has the longer pass-through versions."""

from __future__ import annotations

import logging
import signal
import socket
import threading
import time
from pathlib import Path

import cv2
import grpc
import numpy as np
import pytest
from redis_server import redis_server
from test_pipeline_services import sample_frames

from egoavatar.pipeline.client import ResultReader, result_header, submit
from egoavatar.pipeline.healthcheck import check
from egoavatar.pipeline.messages import ego_frame as make_ego_frame
from egoavatar.pipeline.topology import LocalStack
from egoavatar.pipeline.transport import RedisBus
from egoavatar.studio.capture import read_head_pose_csv
from egoavatar.v1 import egoavatar_pb2 as pb
from egoavatar.v1 import egoavatar_pb2_grpc as pbg
from egoavatar.views import camera_to_proto, named_view

ROOT = Path(__file__).resolve().parents[1]
STAGES = ["pose", "ik", "geometry", "render"]
VIEW = 64
pytestmark = pytest.mark.slow


def head_poses() -> np.ndarray:
    return read_head_pose_csv(ROOT / "assets" / "samples" / "s1_test_hmd" / "head_pose.csv")


def ego_frame(session: str, seq: int, image: bytes, camera_to_world, avatar: str = "s1", width: int = 320,
              height: int = 256) -> pb.EgoFrame:
    view = pb.VirtualCamera()
    camera_to_proto(named_view("front", np.array([0.0, 0.9, 0.0]), seq, size=VIEW), view)
    return make_ego_frame(image, "jpeg", width, height, camera_to_world, session_id=session, seq=seq, avatar=avatar,
                          views=[view])


def assert_rendered(res: pb.FrameResult) -> None:
    assert res.WhichOneof("result") == "frame", res.error
    img = cv2.imdecode(np.frombuffer(res.frame.views[0].image, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (VIEW, VIEW, 3) and img.mean() > 1.0  # a real render, not an empty frame
    assert [s.stage for s in res.frame.header.trace.spans] == STAGES


def assert_error(res: pb.FrameResult, stage: str, code: str, *words: str) -> None:
    assert res.WhichOneof("result") == "error", f"expected error {code!r}, got a rendered frame"
    e = res.error
    assert (e.stage, e.code) == (stage, code), (e.stage, e.code, e.message)
    for w in words:
        assert w in e.message, (w, e.message)


def test_bad_input_gets_clear_errors_and_the_good_session_completes(tmp_path):
    n_good = 6
    images, poses = sample_frames(n_good), head_poses()
    nan_pose = poses[3].copy()
    nan_pose[1, 3] = np.nan
    env = {"EGOAVATAR_LEASE_MS": "2000", "EGOAVATAR_BLOCK_MS": "50", "EGOAVATAR_GAP_TIMEOUT_S": "120"}
    with redis_server() as url, LocalStack(url, env=env, log_dir=tmp_path, services=STAGES) as stack:
        stack.up(timeout_s=300)
        bus = RedisBus.from_url(url)
        t0 = time.time()
        # session "bad": one bad frame of each kind, then a good frame (its stateful stages must not stall)
        bad = [
            lambda: bus.publish("pose", "EgoFrame", "bad", 0, b"\x0a\xff\xff\xff\x0fnot a protobuf"),
            lambda: submit(bus, ego_frame("bad", 1, b"\xff\xd8\xff\xe0 no jpeg after all", poses[1])),
            lambda: submit(bus, ego_frame("bad", 2, images[2], poses[2], width=640, height=512)),
            lambda: submit(bus, ego_frame("bad", 3, images[3], nan_pose)),
            lambda: submit(bus, ego_frame("bad", 4, images[4], poses[4])),
        ]
        others = [  # an avatar that does not exist, and a path where a bundle name belongs
            lambda: submit(bus, ego_frame("stranger", 0, images[0], poses[0], avatar="nobody")),
            lambda: submit(bus, ego_frame("stranger", 1, images[1], poses[1], avatar="nobody")),
            lambda: submit(bus, ego_frame("pathy", 0, images[0], poses[0], avatar=str(ROOT / "assets/avatars/s1"))),
        ]
        for i in range(n_good):  # interleaved with the good session's frames
            submit(bus, ego_frame("good", i, images[i], poses[i]))
            for send in (bad[i:i + 1] + others[i:i + 1]):
                send()
        got = {s: ResultReader(bus, s).collect(n, 300) for s, n in (("good", n_good), ("bad", 5), ("stranger", 2),
                                                                         ("pathy", 1))}
        elapsed = time.time() - t0

        # the good session: every frame rendered, in order
        assert [result_header(r).seq for r in got["good"]] == list(range(n_good))
        for r in got["good"]:
            assert_rendered(r)
        # one clear error per bad frame, from the stage that refused it
        r = got["bad"]
        assert [result_header(x).seq for x in r] == list(range(5))
        assert_error(r[0], "pose", "dead_letter", "malformed protobuf payload", "EgoFrame")
        assert_error(r[1], "pose", "invalid_input", "cannot decode the jpeg image")
        assert_error(r[2], "pose", "invalid_input", "320×256", "640×512")
        assert_error(r[3], "pose", "invalid_input", "headset pose contains NaN")
        assert_rendered(r[4])
        for x in got["stranger"]:
            assert_error(x, "pose", "not_found", "unknown avatar 'nobody'", "known: s1")
        assert_error(got["pathy"][0], "pose", "invalid_input", "is not a bundle name")
        # the malformed entry is dead-lettered with its reason, and its session marked failed
        dlq = bus.r.xrange(bus.dlq)
        assert len(dlq) == 1
        fields = dlq[0][1]
        assert (fields[b"s"], fields[b"q"], fields[b"stage"]) == (b"bad", b"0", b"pose")
        assert b"malformed protobuf payload" in fields[b"reason"]
        session = bus.r.hgetall(f"{bus.prefix}:session:bad")
        assert session[b"state"] == b"failed" and b"malformed" in session[b"error"]
        # exactly one result per frame
        for s, n in (("good", n_good), ("bad", 5), ("stranger", 2), ("pathy", 1)):
            assert bus.r.xlen(bus.out_stream(s)) == n

        # direct gRPC calls map the same errors to status codes; the server keeps serving
        pose = next(p for p in stack.procs if p.service == "pose")
        with grpc.insecure_channel(f"127.0.0.1:{pose.grpc_port}") as ch:
            stub = pbg.PoseDetectionStub(ch)
            for frame, code, words in ((ego_frame("g", 0, b"junk", poses[0]), grpc.StatusCode.INVALID_ARGUMENT,
                                        "cannot decode"),
                                       (ego_frame("g", 0, images[0], poses[0], avatar="nobody"),
                                        grpc.StatusCode.NOT_FOUND, "unknown avatar")):
                with pytest.raises(grpc.RpcError) as exc:
                    stub.Detect(frame, timeout=60)
                assert exc.value.code() == code and words in exc.value.details()
            det = stub.Detect(ego_frame("g", 0, images[0], poses[0]), timeout=60)
            assert len(det.joints_world) == 75 and np.isfinite(det.joints_world).all()
        # no worker died
        assert all(p.popen.poll() is None for p in stack.procs)
        assert all(check("127.0.0.1", p.grpc_port) for p in stack.procs)
    print(f"bad input next to a good session: {elapsed:.1f} s")


def test_kill_9_of_stateful_and_render_workers_with_real_models(tmp_path):
    n = 40
    images, poses = sample_frames(n), head_poses()
    env = {"EGOAVATAR_LEASE_MS": "1000", "EGOAVATAR_CLAIM_IDLE_MS": "1500", "EGOAVATAR_BLOCK_MS": "50",
           "EGOAVATAR_GAP_TIMEOUT_S": "300"}
    with redis_server() as url, LocalStack(url, env=env, log_dir=tmp_path, services=STAGES) as stack:
        stack.up(timeout_s=300)
        bus = RedisBus.from_url(url)
        reader = ResultReader(bus, "crash")
        got, kills, pending = [], {}, {}  # kills: stage -> (wall time of the kill, its replacement's worker id)

        def push(lo: int, hi: int, delay_s: float = 0.0) -> None:
            for i in range(lo, hi):
                submit(bus, ego_frame("crash", i, images[i], poses[i]))
                time.sleep(delay_s)

        def collect_until(count: int) -> None:
            deadline = time.monotonic() + 300
            while len(got) < count and time.monotonic() < deadline:
                got.extend(reader.poll())

        def in_hand(stage: str, proc) -> int:
            """Entries the worker has read and not yet acknowledged (waits up to 30 s for some)."""
            prefix, deadline = f"{socket.gethostname()}:{proc.popen.pid}:", time.monotonic() + 30  # worker_id()
            while True:
                count = sum(len(bus.r.xpending_range(s, stage, "-", "+", 1000, consumername=c["name"]))
                            for s in bus.stage_streams(stage) if bus.r.exists(s)
                            for c in bus.r.xinfo_consumers(s, stage) if c["name"].decode().startswith(prefix))
                if count or time.monotonic() > deadline:
                    return count
                time.sleep(0.005)

        push(0, 10)
        for k, (at, victims) in enumerate(((6, ("geometry", "ik")), (18, ("render",)))):
            collect_until(at)
            lo = 10 + 15 * k
            feeder = threading.Thread(target=push, args=(lo, lo + 15, 0.1))
            feeder.start()
            t_kill = {}
            for stage in victims:  # mid-stream: each victim is killed with frames in hand
                victim = next(p for p in stack.procs if p.service == stage)
                pending[stage] = in_hand(stage, victim)
                stack.kill(victim, signal.SIGKILL)
                t_kill[stage] = time.time()
            replacements = [stack.start(stage) for stage in victims]
            for stage, p in zip(victims, replacements, strict=True):
                kills[stage] = (t_kill[stage], f"{socket.gethostname()}:{p.popen.pid}:")  # worker_id()'s prefix
            feeder.join()
            stack.wait_ready(timeout_s=300, procs=replacements)
        collect_until(n)
        t_end = time.time()

        seqs = [result_header(r).seq for r in got]
        assert seqs == list(range(n)), seqs
        for r in got:
            assert_rendered(r)
        assert bus.r.xlen(bus.out_stream("crash")) == n  # no duplicates
        recovery = {}
        for stage, (t_kill, prefix) in kills.items():
            spans = [next(s for s in r.frame.header.trace.spans if s.stage == stage) for r in got]
            workers = [s.worker for s in spans]
            new_worker = next((w for w in workers if w.startswith(prefix)), None)
            assert new_worker, f"the {stage} replacement processed nothing: the kill was not mid-stream"
            assert len(set(workers)) == 2, workers  # the victim, then its replacement
            recovery[stage] = round(min(s.end for s in spans if s.worker == new_worker) - t_kill, 1)
        assert all(pending.values()), pending  # every victim died with frames in hand
        for stage in ("ik", "geometry"):  # stateful stages processed the session strictly in order
            starts = [next(s.start for s in r.frame.header.trace.spans if s.stage == stage) for r in got]
            assert starts == sorted(starts)
        assert all(p.popen.poll() is None for p in stack.procs)
    print(f"{n} frames, kill -9 of geometry + ik, then of render: all results {t_end - kills['geometry'][0]:.1f} s after "
          f"the first kill; frames in the victims' hands: {pending}; seconds from a kill to its replacement's "
          f"first frame (process start and model loading included): {recovery}")


def _serve_in_thread(url: str, warmup: str):
    from egoavatar.pipeline.topology import free_port
    from services.stage import ServiceSettings, serve

    port, stop = free_port(), threading.Event()
    s = ServiceSettings(stage="render", redis_url=url, grpc_port=port, warmup=warmup, block_ms=50)
    t = threading.Thread(target=serve, args=(s, stop), daemon=True)
    t.start()
    return port, stop, t


def _first_serving(port: int, t: threading.Thread, timeout_s: float = 120.0) -> tuple[float, int]:
    """-> (time of the first SERVING answer, how many NOT_SERVING/refused answers came before it)."""
    not_yet, deadline = 0, time.monotonic() + timeout_s
    while time.monotonic() < deadline and t.is_alive():
        if check("127.0.0.1", port, timeout=0.5):
            return time.time(), not_yet
        not_yet += 1
        time.sleep(0.05)
    raise AssertionError("the render service never said SERVING")


class _Records(logging.Handler):
    """The service logger's records (serve() replaces the root logger's handlers, so not caplog)."""

    def __init__(self):
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record):
        self.records.append(record)


def test_a_service_is_serving_only_after_its_warm_up():
    log, rec = logging.getLogger("egoavatar.service"), _Records()
    log.addHandler(rec)
    try:
        with redis_server() as url:
            port, stop, t = _serve_in_thread(url, "s1")
            try:
                serving_at, before = _first_serving(port, t)
                warm = [r for r in rec.records if r.getMessage().startswith("stage render warm in")]
                assert warm and warm[0].created <= serving_at and before > 0
            finally:
                stop.set()
                t.join(30)
            # a failed warm-up: never SERVING (issue #20; tests/test_readiness.py)
    finally:
        log.removeHandler(rec)
