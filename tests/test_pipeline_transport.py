"""Redis Streams transport with real Redis: ordering, replicas, dedupe, dead letters, live dropping."""

from __future__ import annotations

import threading
import time

import pytest
from redis_server import redis_server

from egoavatar.pipeline.client import ResultReader, result_header, submit
from egoavatar.pipeline.messages import STAGE_TYPES
from egoavatar.pipeline.stage import PassThrough
from egoavatar.pipeline.transport import RedisBus
from egoavatar.pipeline.worker import StageWorker, WorkerConfig
from egoavatar.v1 import egoavatar_pb2 as pb


@pytest.fixture()
def url():
    with redis_server() as u:
        yield u


class Topology:
    """Pass-through workers for the four stages, as threads."""

    def __init__(self, url: str, replicas: int = 1, work_s: float = 0.0, cfg: WorkerConfig | None = None):
        self.url, self.workers, self.threads = url, [], []
        for name in ("pose", "ik", "geometry", "render"):
            for r in range(replicas):
                self.add(name, f"{name}-{r}", work_s, cfg)

    def add(self, name: str, consumer: str, work_s: float = 0.0, cfg: WorkerConfig | None = None) -> StageWorker:
        stage = PassThrough(name, *STAGE_TYPES[name], stateful=name in ("ik", "geometry"), work_s=work_s)
        w = StageWorker(stage, RedisBus.from_url(self.url), cfg or WorkerConfig(block_ms=50, lease_ms=1000), consumer)
        t = threading.Thread(target=w.run, daemon=True)
        t.start()
        self.workers.append(w)
        self.threads.append(t)
        return w

    def close(self) -> None:
        for w in self.workers:
            w.stop.set()
        for t in self.threads:
            t.join(5)


def frames(session: str, n: int, flow=pb.LOSSLESS, start: int = 0):
    for i in range(start, start + n):
        f = pb.EgoFrame()
        f.header.session_id, f.header.seq, f.header.avatar, f.header.flow = session, i, "s1", flow
        yield f


def test_two_replicas_two_sessions_in_order(url):
    topo = Topology(url, replicas=2, work_s=0.001)
    bus = RedisBus.from_url(url)
    try:
        for s in ("alpha", "beta"):
            for f in frames(s, 60):
                submit(bus, f)
        for s in ("alpha", "beta"):
            res = ResultReader(bus, s).collect(60, 30)
            assert [result_header(r).seq for r in res] == list(range(60))
            assert all(r.WhichOneof("result") == "frame" for r in res)  # the stateful pass-throughs saw order
            stages = [sp.stage for sp in res[0].frame.header.trace.spans]
            assert stages == ["pose", "ik", "geometry", "render"]
        # nothing extra in the output streams: exactly one result per frame
        assert bus.r.xlen(bus.out_stream("alpha")) == 60
    finally:
        topo.close()


def test_malformed_and_untyped_entries_become_error_results(url):
    topo = Topology(url)
    bus = RedisBus.from_url(url)
    try:
        good = list(frames("s", 3))
        submit(bus, good[0])
        bus.publish("pose", "EgoFrame", "s", 1, b"\xff\xff\xffnot a protobuf")
        submit(bus, good[2])
        res = ResultReader(bus, "s").collect(3, 20)
        kinds = [r.WhichOneof("result") for r in res]
        assert kinds == ["frame", "error", "frame"]
        assert res[1].error.code == "dead_letter" and "malformed" in res[1].error.message
        assert bus.r.xlen(bus.dlq) == 1
    finally:
        topo.close()


def test_redelivery_never_duplicates_output(url):
    bus = RedisBus.from_url(url)
    bus.ensure_groups("render")
    f = pb.DeformedMesh()
    f.header.session_id, f.header.seq = "d", 0
    bus.publish("render", "DeformedMesh", "d", 0, f.SerializeToString())
    out = pb.RenderedFrame()
    out.header.CopyFrom(f.header)
    entry = bus.read("render", "c1", bus.stage_streams("render"), 1, 100)[0]
    for _ in range(3):  # a worker that crashed after committing, and its successors, commit again
        bus.commit("render", entry, bus.out_stream("d"), "FrameResult", "d", 0, b"x", is_out=True)
    assert bus.r.xlen(bus.out_stream("d")) == 1


def test_crashed_stateful_worker_is_taken_over(url):
    cfg = WorkerConfig(block_ms=50, lease_ms=600, claim_idle_ms=600)
    topo = Topology(url, cfg=cfg, work_s=0.002)
    bus = RedisBus.from_url(url)
    try:
        ik = next(w for w in topo.workers if w.stage.name == "ik")
        for f in frames("k", 40):
            submit(bus, f)
        time.sleep(0.15)
        ik.stop.set()  # stop without releasing: simulate a dead process by dropping its leases silently
        ik.shutdown = lambda: None
        topo.add("ik", "ik-replacement", 0.002, cfg)
        res = ResultReader(bus, "k").collect(40, 30)
        assert [result_header(r).seq for r in res] == list(range(40))
        assert all(r.WhichOneof("result") == "frame" for r in res)
    finally:
        topo.close()


def test_live_sessions_drop_stale_frames(url):
    bus = RedisBus.from_url(url)
    for f in frames("live", 10, flow=pb.LIVE):
        f.header.capture_time = time.time() - 5.0  # five seconds old: stale
        submit(bus, f)
    topo = Topology(url)
    try:
        res = ResultReader(bus, "live").collect(10, 20)
        assert len(res) == 10
        assert all(r.WhichOneof("result") == "error" and r.error.code == "dropped" for r in res)
    finally:
        topo.close()


def test_entry_whose_header_disagrees_is_dead_lettered(url):
    topo = Topology(url)
    bus = RedisBus.from_url(url)
    try:
        f0, _f1, f2 = frames("h", 3)
        submit(bus, f0)
        bus.publish("pose", "EgoFrame", "h", 1, f2.SerializeToString())  # entry says seq 1, payload says seq 2
        submit(bus, f2)
        res = ResultReader(bus, "h").collect(3, 20)
        assert [r.WhichOneof("result") for r in res] == ["frame", "error", "frame"]
        assert res[1].error.code == "dead_letter" and "payload's header says h/2" in res[1].error.message
        assert bus.r.xlen(bus.out_stream("h")) == 3
    finally:
        topo.close()


def _turn(w: StageWorker) -> None:
    """One iteration of StageWorker.run, in this thread."""
    if not w.connected:
        w.bus.ensure_groups(w.stage.name)
        w.connected = True
    w.step()


def test_frames_stashed_before_a_redis_outage_are_replayed(url):
    bus = RedisBus.from_url(url)
    w = StageWorker(PassThrough("ik", *STAGE_TYPES["ik"], stateful=True), RedisBus.from_url(url),
                    WorkerConfig(block_ms=20, lease_ms=2000), "ik-0")
    for seq in (1, 2):  # seq 0 is late: 1 and 2 wait in the stash, read but unacknowledged
        d = pb.PoseDetections()
        d.header.session_id, d.header.seq = "o", seq
        bus.publish("ik", "PoseDetections", "o", seq, d.SerializeToString())
    for _ in range(3):
        _turn(w)
    nxt = bus.in_stream("geometry", "o")
    assert bus.r.xlen(nxt) == 0 and sum(len(s) for s in w._stash.values()) == 2
    w._reset("redis")  # what run() does when Redis goes away: the in-memory stash is gone
    d = pb.PoseDetections()
    d.header.session_id, d.header.seq = "o", 0
    bus.publish("ik", "PoseDetections", "o", 0, d.SerializeToString())
    for _ in range(5):
        _turn(w)
    assert [int(f[b"q"]) for _, f in bus.r.xrange(nxt)] == [0, 1, 2]


class _LeakyState(PassThrough):
    """A stateful stage with a bug on frame 2: its new state cannot be serialised."""

    def process(self, msg, state):
        out, _ = super().process(msg, state)
        return out, (threading.Lock() if msg.header.seq == 2 else msg.header.seq)


def test_a_frame_whose_output_cannot_be_committed_fails_alone(url):
    topo = Topology(url)
    bus = RedisBus.from_url(url)
    ik = next(w for w in topo.workers if w.stage.name == "ik")
    ik.stage = _LeakyState("ik", *STAGE_TYPES["ik"], stateful=True)
    try:
        for f in frames("b", 5):
            submit(bus, f)
        res = ResultReader(bus, "b").collect(5, 30)
        assert [r.WhichOneof("result") for r in res] == ["frame", "frame", "error", "frame", "frame"]
        assert (res[2].error.stage, res[2].error.code) == ("ik", "internal")
        assert "cannot commit" in res[2].error.message and "cannot be stored in a session state" in res[2].error.message
    finally:
        topo.close()


def test_workers_survive_their_streams_being_deleted(url):
    topo = Topology(url)
    bus = RedisBus.from_url(url)
    try:
        for f in frames("n", 3):
            submit(bus, f)
        assert len(ResultReader(bus, "n").collect(3, 20)) == 3
        for stage in ("pose", "ik", "render"):  # e.g. an operator's cleanup: the next XREADGROUP says NOGROUP
            bus.r.delete(*bus.stage_streams(stage))
        for f in frames("n", 3, start=3):
            submit(bus, f)
        res = ResultReader(bus, "n", start_seq=3).collect(3, 20)
        assert [result_header(r).seq for r in res] == [3, 4, 5]
        assert all(r.WhichOneof("result") == "frame" for r in res)
        assert all(t.is_alive() for t in topo.threads)
        assert sum(w.resets for w in topo.workers) >= 3
    finally:
        topo.close()


def test_live_frames_are_dropped_before_a_slow_stateful_stage(url):
    cfg = WorkerConfig(block_ms=20, lease_ms=1000, live_max_age_s=30.0)  # only "a newer frame is waiting" drops
    topo = Topology(url, replicas=0)
    for name in ("pose", "ik", "geometry", "render"):
        topo.add(name, f"{name}-0", 0.05 if name == "geometry" else 0.0, cfg)
    bus = RedisBus.from_url(url)
    try:
        t0 = time.monotonic()
        for f in frames("headset", 40, flow=pb.LIVE):  # 200 frames/s into a 20 frames/s stage
            f.header.capture_time = time.time()
            submit(bus, f)
            time.sleep(0.005)
        res = ResultReader(bus, "headset").collect(40, 30)
        elapsed = time.monotonic() - t0
        assert [result_header(r).seq for r in res] == list(range(40))
        dropped = [r.error for r in res if r.WhichOneof("result") == "error"]
        assert all(e.code == "dropped" for e in dropped)
        # superseded frames go before they reach the slow stage (where they pile up depends on the machine's
        # speed: in front of geometry or already in front of ik's batch read), never after it
        assert dropped and {e.stage for e in dropped} <= {"pose", "ik", "geometry"}, [e.stage for e in dropped]
        assert res[-1].WhichOneof("result") == "frame"  # newest first: the latest frame always gets through
        assert elapsed < 40 * 0.05  # geometry did not work through the backlog
    finally:
        topo.close()


def test_live_error_results_are_never_relabelled_dropped(url):
    bus = RedisBus.from_url(url)
    bus.ensure_groups("render")
    err = pb.FrameError(stage="pose", code="invalid_input", message="cannot decode the jpeg image")
    err.header.session_id, err.header.seq, err.header.flow = "late", 0, pb.LIVE
    bus.publish("render", "FrameError", "late", 0, err.SerializeToString())
    newer = pb.DeformedMesh()  # in the same read batch: frame 0 is superseded, but it is an error result
    newer.header.session_id, newer.header.seq, newer.header.flow, newer.header.capture_time = "late", 1, pb.LIVE, time.time()
    bus.publish("render", "DeformedMesh", "late", 1, newer.SerializeToString())
    topo = Topology(url)
    try:
        res = ResultReader(bus, "late").collect(2, 20)
        assert (res[0].error.stage, res[0].error.code) == ("pose", "invalid_input")
        assert res[1].WhichOneof("result") == "frame"
    finally:
        topo.close()


def test_live_frames_past_the_age_budget_after_entry_are_still_delivered(url):
    cfg = WorkerConfig(block_ms=20, lease_ms=1000, live_max_age_s=0.2)
    topo = Topology(url, replicas=0)
    for name in ("pose", "ik", "geometry", "render"):  # geometry alone takes longer than the age budget
        topo.add(name, f"{name}-0", 0.3 if name == "geometry" else 0.0, cfg)
    bus = RedisBus.from_url(url)
    try:
        for f in frames("slow", 5, flow=pb.LIVE):  # slower than geometry: no frame is ever superseded
            f.header.capture_time = time.time()
            submit(bus, f)
            time.sleep(0.4)
        res = ResultReader(bus, "slow").collect(5, 20)
        assert [r.WhichOneof("result") for r in res] == ["frame"] * 5  # not dropped at render for their age
        assert all(r.frame.header.trace.spans[-1].end - r.frame.header.capture_time > 0.2 for r in res)
    finally:
        topo.close()


class _Usurped(PassThrough):
    """While it works on frame 0, another worker takes the partition (the lease expired meanwhile)."""

    def __init__(self, bus: RedisBus):
        super().__init__("ik", *STAGE_TYPES["ik"], stateful=True)
        self.bus, self.stolen = bus, False

    def process(self, msg, state):
        if not self.stolen:
            self.stolen = True
            self.bus.r.set(self.bus.lease_key("ik", self.bus.partition(msg.header.session_id)), "thief", px=60_000)
        return super().process(msg, state)


def test_a_worker_that_lost_its_lease_writes_nothing(url):
    bus = RedisBus.from_url(url)
    w = StageWorker(_Usurped(bus), RedisBus.from_url(url), WorkerConfig(block_ms=20, lease_ms=2000), "ik-0")
    d = pb.PoseDetections()
    d.header.session_id, d.header.seq = "u", 0
    bus.publish("ik", "PoseDetections", "u", 0, d.SerializeToString())
    for _ in range(3):
        _turn(w)
    nxt, p = bus.in_stream("geometry", "u"), bus.partition("u")
    assert bus.r.xlen(nxt) == 0 and bus.r.get(f"{bus.prefix}:next:ik:u") is None  # the commit was refused
    assert p not in w.owned
    bus.r.delete(bus.lease_key("ik", p))  # the thief goes away: the worker takes the partition back, replays
    for _ in range(3):
        _turn(w)
    assert bus.r.xlen(nxt) == 1 and bus.r.get(f"{bus.prefix}:next:ik:u") == b"1"


def test_a_frame_that_outlasts_the_lease_keeps_its_partition(url):
    cfg = WorkerConfig(block_ms=20, lease_ms=300)
    topo = Topology(url, replicas=0)
    for name in ("pose", "ik", "geometry", "render"):
        topo.add(name, f"{name}-0", 0.7 if name == "ik" else 0.0, cfg)  # each ik frame outlasts two leases
    bus = RedisBus.from_url(url)
    try:
        for f in frames("long", 3):
            submit(bus, f)
        res = ResultReader(bus, "long").collect(3, 30)
        assert [r.WhichOneof("result") for r in res] == ["frame"] * 3
        assert bus.r.xlen(bus.dlq) == 0
    finally:
        topo.close()


def test_partition_changing_hands_does_not_dead_letter_a_healthy_frame(url):
    """Rescaling or a slow replacement moves a partition several times: every take-over claims and
    re-reads its pending entries (Redis's delivery count grows each time), but nobody has tried them."""
    bus = RedisBus.from_url(url)
    bus.ensure_groups("ik")
    f = next(frames("moved", 1))
    f2 = pb.PoseDetections()
    f2.header.CopyFrom(f.header)
    bus.publish("ik", "PoseDetections", "moved", 0, f2.SerializeToString())
    stream = bus.in_stream("ik", "moved")
    assert bus.read("ik", "w0", [stream], 10, 100)
    for k in range(1, 6):  # five take-overs by as many workers, none of which processed it
        bus.claim_idle("ik", f"w{k}", stream, 0)
        bus.read_own_pending("ik", f"w{k}", stream)
    entry = bus.read_own_pending("ik", "w5", stream)[0]
    assert bus.deliveries("ik", entry) > WorkerConfig().max_deliveries  # the count the old check used
    topo = Topology(url)
    try:
        res = ResultReader(bus, "moved").collect(1, 20)
        assert res[0].WhichOneof("result") == "frame", res[0].error
        assert bus.r.xlen(bus.dlq) == 0
        assert bus.r.hlen(bus.attempts_key("ik")) == 0  # the ack cleared its attempt count
    finally:
        topo.close()


def test_frame_that_workers_died_on_is_dead_lettered(url):
    """Three workers began this frame and died (their attempts are counted in Redis before processing):
    the fourth dead-letters it with the reason instead of dying too; the session's next frame is served."""
    bus = RedisBus.from_url(url)
    bus.ensure_groups("pose")
    for f in frames("poison", 2):
        submit(bus, f)
    stream = bus.stage_streams("pose")[0]
    first = bus.read("pose", "dead-0", [stream], 1, 100)[0]
    for _ in range(WorkerConfig().max_deliveries):
        assert bus.begin_attempt("pose", first) >= 1
    cfg = WorkerConfig(block_ms=50, lease_ms=600, claim_idle_ms=300)
    time.sleep(0.35)  # the dead consumer's entry is idle: the new worker claims it
    topo = Topology(url, cfg=cfg)
    try:
        res = ResultReader(bus, "poison").collect(2, 20)
        assert [result_header(r).seq for r in res] == [0, 1]
        assert res[0].WhichOneof("result") == "error" and res[0].error.code == "dead_letter"
        assert "processing began 3 times" in res[0].error.message
        assert res[1].WhichOneof("result") == "frame"
        assert bus.r.xlen(bus.dlq) == 1
    finally:
        topo.close()


@pytest.mark.parametrize("slow", ["geometry", "render"])
def test_live_frames_overtake_a_batch_backlog(url, slow):
    """Two uploads' backlogs (LOSSLESS, 40 frames each) queued before a live session's frames, one stage the
    slowest (a stateful or a stateless one, so that the backlog waits there): the live frames come out first, each
    after a few stage times, while the uploads still complete in order with every frame once."""
    work = {"pose": 0.002, "ik": 0.002, "geometry": 0.002, "render": 0.002, slow: 0.04}
    bus = RedisBus.from_url(url)
    for name in work:
        bus.ensure_groups(name)
    for s in ("upload-a", "upload-b"):
        for f in frames(s, 40):
            submit(bus, f)
    topo = Topology(url, replicas=0)
    for name, w in work.items():
        topo.add(name, f"{name}-0", w)
    try:
        time.sleep(0.5)  # the backlog reaches the render stage
        t0 = time.time()
        for f in frames("headset", 5, flow=pb.LIVE):
            f.header.capture_time = time.time()
            submit(bus, f)
            time.sleep(0.02)
        live = ResultReader(bus, "headset").collect(5, 20)
        live_done = time.time() - t0
        assert [result_header(r).seq for r in live] == list(range(5))
        assert live[-1].WhichOneof("result") == "frame"  # older ones may be dropped as superseded (newest first)
        assert all(r.WhichOneof("result") == "frame" or r.error.code == "dropped" for r in live)
        # alone ~0.1 s; behind the slow stage's backlog (80 frames x 0.04 s) it would take ~3 s
        assert live_done < 1.0, live_done
        assert bus.r.xlen(bus.out_stream("upload-a")) < 40  # the uploads were still running
        for s in ("upload-a", "upload-b"):
            res = ResultReader(bus, s).collect(40, 60)
            assert [result_header(r).seq for r in res] == list(range(40))
            assert all(r.WhichOneof("result") == "frame" for r in res)
            assert bus.r.xlen(bus.out_stream(s)) == 40
    finally:
        topo.close()


class _ReadsAhead(PassThrough):
    """An ik stage that reads 3 frames ahead of each upload frame (as the windowed MotionPrior does) and records
    which frames it was shown; live frames and frames of unknown streams get no look-ahead."""

    AHEAD = 3

    def __init__(self):
        super().__init__("ik", *STAGE_TYPES["ik"], stateful=True)
        self.seen: dict[tuple[str, int], list | None] = {}

    def lookahead(self, msg):
        h = msg.header
        return None if h.flow == pb.LIVE or not h.stream_frames else min(self.AHEAD, h.stream_frames - 1 - h.seq)

    def process(self, msg, state):
        self.seen[(msg.header.session_id, msg.header.seq)] = None
        return super().process(msg, state)

    def process_ahead(self, msg, state, future):
        out = super().process(msg, state)
        self.seen[(msg.header.session_id, msg.header.seq)] = [None if m is None else m.header.seq for m in future]
        return out


def _with_reads_ahead(url: str, cfg: WorkerConfig) -> tuple[Topology, _ReadsAhead]:
    """Pass-through pose, geometry and render workers around a ``_ReadsAhead`` ik worker."""
    stage = _ReadsAhead()
    topo = Topology(url, replicas=0)
    for name in ("pose", "geometry", "render"):
        topo.add(name, f"{name}-0")
    w = StageWorker(stage, RedisBus.from_url(url), cfg, "ik-0")
    t = threading.Thread(target=w.run, daemon=True)
    t.start()
    topo.workers.append(w)
    topo.threads.append(t)
    return topo, stage


def test_a_stage_that_reads_ahead_is_shown_each_upload_frames_successors(url):
    """Frames arrive one by one and out of order: the stage waits for the successors it asks for (never for
    frames past the stream's end), a frame that failed upstream is shown as None, live frames are not held."""
    bus = RedisBus.from_url(url)
    topo, stage = _with_reads_ahead(url, WorkerConfig(block_ms=20, lease_ms=2000))
    try:
        up = list(frames("up", 8))
        for f in up:
            f.header.stream_frames = 8
        for i in (0, 2, 1, 3, 5, 4, 6, 7):  # out of order, slowly: frame 0 must wait for 1..3
            if i == 5:
                bus.publish("pose", "EgoFrame", "up", 5, b"\xff\xffnot a protobuf")  # fails in pose
            else:
                submit(bus, up[i])
            time.sleep(0.05)
        for f in frames("live", 3, flow=pb.LIVE):
            f.header.capture_time, f.header.stream_frames = time.time(), 3
            submit(bus, f)
        res = ResultReader(bus, "up").collect(8, 20)
        assert [result_header(r).seq for r in res] == list(range(8))
        assert stage.seen[("up", 0)] == [1, 2, 3] and stage.seen[("up", 2)] == [3, 4, None]
        assert stage.seen[("up", 6)] == [7] and stage.seen[("up", 7)] == []  # the stream's end: nothing waited for
        assert ("up", 5) not in stage.seen  # its error travelled on
        ResultReader(bus, "live").collect(3, 20)
        live = [v for (s, _), v in stage.seen.items() if s == "live"]  # (a superseded live frame is dropped)
        assert live and all(v is None for v in live)
    finally:
        topo.close()


def test_a_stage_reading_ahead_goes_on_without_frames_that_never_come(url):
    """An upload whose last frames never arrive (the gateway died, the job was cancelled): after gap_timeout_s
    without progress the frames that are there are processed, the missing successors shown as None."""
    bus = RedisBus.from_url(url)
    topo, stage = _with_reads_ahead(url, WorkerConfig(block_ms=20, lease_ms=2000, gap_timeout_s=0.5))
    try:
        for f in frames("cut", 3):
            f.header.stream_frames = 10
            submit(bus, f)
        res = ResultReader(bus, "cut").collect(3, 20)
        assert [result_header(r).seq for r in res] == [0, 1, 2]
        assert stage.seen[("cut", 0)] == [1, 2, None] and stage.seen[("cut", 2)] == [None, None, None]
    finally:
        topo.close()


def test_stream_lag_counts_unread_and_pending_entries_over_every_partition_in_one_round_trip(url):
    bus = RedisBus.from_url(url)
    assert bus.lag("ik") == 0  # no stream exists yet
    bus.ensure_groups("pose")
    for f in [*frames("lag-a", 3), *frames("lag-b", 2, flow=pb.LIVE)]:
        submit(bus, f)
    assert bus.lag("pose") == 5  # nothing read yet: every entry counts, live and lossless
    read = bus.read("pose", "pose-0", bus.all_streams("pose"), 16, 10)
    assert len(read) == 5 and bus.lag("pose") == 5  # read, not acknowledged: pending still counts
    for e in read[:2]:
        bus.ack(e, "pose")
    assert bus.lag("pose") == 3
    pipelines, real = [], bus.r.pipeline
    bus.r.pipeline = lambda *a, **k: pipelines.append(1) or real(*a, **k)
    bus.ensure_groups("ik")
    assert bus.lag("ik") == 0 and len(pipelines) == 1  # a stateful stage's 16 partition streams, one round trip


def test_a_worker_refreshes_its_stream_lag_gauge_at_most_once_per_interval(url):
    bus = RedisBus.from_url(url)
    bus.ensure_groups("pose")
    w = StageWorker(PassThrough("pose", *STAGE_TYPES["pose"]), bus, WorkerConfig(block_ms=10, lag_every_s=3600), "p0")
    calls, real = [], bus.lag
    bus.lag = lambda stage: calls.append(stage) or real(stage)
    for _ in range(3):
        w.step()
    assert calls == ["pose"]  # the first step, then not again within the hour
    w.cfg = WorkerConfig(block_ms=10, lag_every_s=0.0)
    w.step()
    assert calls == ["pose", "pose"]
