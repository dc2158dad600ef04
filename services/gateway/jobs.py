"""Jobs: the store (Redis hashes, visible to every gateway replica, scoped by tenant) and the runner that
pushes an uploaded video through the distributed pipeline and assembles the outputs.

A job's files live under ``data_dir/<id>/``: the upload, ``head_pose.npy``, and as results arrive
``frames/<seq>_<view>.jpg``, ``vertices/<seq>.npy`` (the deformed template, when the render stage
returns it) and ``gaussians/<seq>.ply`` (when the job asked for Gaussians); at the end ``theta.npy``
and ``result.mp4``; the BVH / GLB / PLY downloads are derived from those on first request.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
import uuid
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import redis

from egoavatar.errors import NotFoundError
from egoavatar.pipeline.client import ResultReader
from egoavatar.pipeline.messages import STAGE_ORDER, add_span, ego_frame
from egoavatar.pipeline.transport import LEASE_RELEASE, LEASE_RENEW, RedisBus
from egoavatar.v1 import egoavatar_pb2 as pb
from egoavatar.video import Mp4Writer
from services.gateway.core.errors import ConflictError
from services.gateway.core.metrics import JOB_SECONDS, JOBS, JOBS_RUNNING
from services.gateway.media import decode_frames, remove_tree
from services.gateway.views import ViewSpec, root_hint_from_head, root_hint_from_theta

log = logging.getLogger("egoavatar.gateway.jobs")
STATES = ("queued", "running", "done", "failed")
NUM_DOF = 54


@dataclass
class Job:
    id: str
    tenant: str
    state: str = "queued"
    created: float = field(default_factory=time.time)
    started: float = 0.0
    finished: float = 0.0
    frames_total: int = 0
    frames_done: int = 0
    avatar: str = "s1"
    views: str = ""  # ViewSpec JSON
    preset: str = "realtime"
    video: str = "{}"  # VideoInfo JSON
    head_pose: str = "static"  # "track" | "static"
    timings: str = "{}"  # per-stage timing summary JSON
    outputs: str = ""  # extra per-frame outputs asked of the pipeline, comma-separated ("gaussians")
    motion: str = ""  # where θ came from: "pipeline" | "partial" | "rest-pose" (the results carried none)
    error: str = ""
    submitted: int = 0  # frames put into the pipeline so far (an adopting runner submits the rest)
    runner: str = ""  # the gateway runner that last ran the job
    attempts: int = 0  # times the job was adopted after its runner died

    def public(self) -> dict[str, Any]:
        video = json.loads(self.video or "{}")
        return {"id": self.id, "state": self.state, "frames_done": self.frames_done, "frames_total": self.frames_total,
                "created": self.created, "started": self.started or None, "finished": self.finished or None,
                "avatar": self.avatar, "views": ViewSpec.from_json(self.views).names() if self.views else [],
                "preset": self.preset, "fps": video.get("fps"), "video": video, "head_pose": self.head_pose,
                "outputs": [o for o in self.outputs.split(",") if o],
                "timings": json.loads(self.timings or "{}"), "motion": self.motion or None, "error": self.error or None}


_UPDATE = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
if ARGV[1] ~= '' and redis.call('GET', KEYS[2]) ~= ARGV[1] then return -1 end
for i = 2, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
return 1
"""


class JobStore:
    """Job records as Redis hashes ``ea:gw:job:<id>`` plus a per-tenant index ``ea:gw:jobs:<tenant>``; the jobs not
    finished yet in ``ea:gw:pending`` (id -> created), each run under a lease ``ea:gw:lease:<id>`` held by the gateway
    running it (renewed while it runs, expiring when that gateway dies, so that another one adopts the job)."""

    def __init__(self, r: redis.Redis, ttl_s: int, prefix: str = "ea:gw"):
        self.r, self.ttl, self.prefix = r, ttl_s, prefix
        self._update = r.register_script(_UPDATE)
        self._renew = r.register_script(LEASE_RENEW)
        self._release = r.register_script(LEASE_RELEASE)

    def key(self, job_id: str) -> str:
        return f"{self.prefix}:job:{job_id}"

    def lease_key(self, job_id: str) -> str:
        return f"{self.prefix}:lease:{job_id}"

    @property
    def pending_key(self) -> str:
        return f"{self.prefix}:pending"

    def _index(self, tenant: str) -> str:
        return f"{self.prefix}:jobs:{tenant}"

    @staticmethod
    def new_id() -> str:
        return uuid.uuid4().hex

    def create(self, job: Job) -> None:
        """Store a new job and queue it (one transaction)."""
        pipe = self.r.pipeline(transaction=True)
        pipe.hset(self.key(job.id), mapping={k: str(v) for k, v in asdict(job).items()})
        pipe.expire(self.key(job.id), self.ttl)
        pipe.zadd(self._index(job.tenant), {job.id: job.created})
        pipe.expire(self._index(job.tenant), self.ttl)
        pipe.zadd(self.pending_key, {job.id: job.created})
        pipe.execute()

    def load(self, job_id: str) -> Job | None:
        raw = self.r.hgetall(self.key(job_id))
        d = {k.decode(): v.decode() for k, v in raw.items()}
        if "id" not in d or "tenant" not in d:
            return None
        types = {f: type(v) for f, v in asdict(Job("", "")).items()}
        return Job(**{k: types[k](v) for k, v in d.items() if k in types})

    def get(self, tenant: str, job_id: str) -> Job:
        """The tenant's job; another tenant's (or an unknown) id is NotFound, never Forbidden."""
        job = self.load(job_id) if len(job_id) <= 64 else None
        if job is None or job.tenant != tenant:
            raise NotFoundError(f"job {job_id!r} not found")
        return job

    def update(self, job_id: str, owner: str = "", **values: Any) -> int:
        """Set fields of an existing record (a deleted job stays deleted); with ``owner`` only while that runner holds
        the job's lease. -> 1 written, 0 no such job, -1 the lease is not ``owner``'s."""
        args = [owner] + [x for k, v in values.items() for x in (k, str(v))]
        return int(self._update(keys=[self.key(job_id), self.lease_key(job_id)], args=args))

    def list(self, tenant: str, limit: int = 100) -> list[Job]:
        ids = [i.decode() for i in self.r.zrevrange(self._index(tenant), 0, limit - 1)]
        jobs = [self.load(i) for i in ids]
        gone = [i for i, j in zip(ids, jobs, strict=True) if j is None]
        if gone:
            self.r.zrem(self._index(tenant), *gone)
        return [j for j in jobs if j is not None and j.tenant == tenant]

    def delete(self, job: Job) -> bool:
        """Remove the record; -> whether a runner holds the job now (it removes the files when it notices)."""
        pipe = self.r.pipeline(transaction=True)
        pipe.delete(self.key(job.id))
        pipe.zrem(self._index(job.tenant), job.id)
        pipe.zrem(self.pending_key, job.id)
        pipe.exists(self.lease_key(job.id))
        return bool(pipe.execute()[-1])

    # ------------------------------------------------------------------ the queue and the runners' leases
    def pending(self, limit: int = 1000) -> list[str]:
        return [i.decode() for i in self.r.zrange(self.pending_key, 0, limit - 1)]

    def leased(self, job_ids: list[str]) -> list[bool]:
        pipe = self.r.pipeline(transaction=False)
        for i in job_ids:
            pipe.exists(self.lease_key(i))
        return [bool(x) for x in pipe.execute()]

    def tenants(self, job_ids: list[str]) -> list[str | None]:
        pipe = self.r.pipeline(transaction=False)
        for i in job_ids:
            pipe.hget(self.key(i), "tenant")
        return [t.decode() if t else None for t in pipe.execute()]

    def try_lease(self, job_id: str, owner: str, ttl_ms: int) -> bool:
        return bool(self.r.set(self.lease_key(job_id), owner, nx=True, px=ttl_ms))

    def renew_lease(self, job_id: str, owner: str, ttl_ms: int) -> bool:
        return bool(self._renew(keys=[self.lease_key(job_id)], args=[owner, ttl_ms]))

    def finish(self, job_id: str, owner: str) -> None:
        """The job left the queue for good (done, failed or deleted): unqueue it and release its lease."""
        self.r.zrem(self.pending_key, job_id)
        self._release(keys=[self.lease_key(job_id)], args=[owner])

    def release(self, job_id: str, owner: str) -> None:
        self._release(keys=[self.lease_key(job_id)], args=[owner])


class StageTimings:
    """Per-stage span durations and end-to-end latency over a job's frames (milliseconds)."""

    def __init__(self) -> None:
        self.spans: dict[str, list[float]] = defaultdict(list)
        self.total: list[float] = []
        self.transport: list[float] = []

    def add(self, header: pb.FrameHeader) -> None:
        spans = list(header.trace.spans)
        if not spans:
            return
        busy = 0.0
        for s in spans:
            d = max(0.0, s.end - s.start)
            self.spans[s.stage].append(1000 * d)
            busy += d
        total = max(s.end for s in spans) - min(header.capture_time or spans[0].start, spans[0].start)
        self.total.append(1000 * total)
        self.transport.append(1000 * max(0.0, total - busy))

    @staticmethod
    def _summary(v: list[float]) -> dict[str, float]:
        a = np.asarray(v)
        return {"mean_ms": round(float(a.mean()), 2), "p50_ms": round(float(np.percentile(a, 50)), 2),
                "p95_ms": round(float(np.percentile(a, 95)), 2), "max_ms": round(float(a.max()), 2), "frames": len(v)}

    def summary(self) -> dict[str, Any]:
        order = ["gateway", *STAGE_ORDER]
        names = [s for s in order if s in self.spans] + sorted(s for s in self.spans if s not in order)
        stages = {s: self._summary(self.spans[s]) for s in names}
        out: dict[str, Any] = {"stages": stages}
        if self.total:
            out["end_to_end"] = self._summary(self.total)
            out["queue_and_transport"] = self._summary(self.transport)
        return out


class JobCancelledError(Exception):
    """The job's record was deleted (DELETE /v1/jobs/<id>, on any replica)."""


class JobFailedError(Exception):
    pass


class JobLeftError(Exception):
    """This runner no longer runs the job: it is stopping (hand-over) or another runner took the lease."""


class JobRunner:
    """Runs the queued jobs of every gateway replica (``workers`` at a time in this one) through the pipeline:
    LOSSLESS flow, bounded in-flight frames.

    The queue, the records and the progress are in Redis; a job runs under a lease renewed every ``lease_ms`` / 3.
    When its gateway dies the lease expires and a live runner (any replica, or the same gateway restarted) adopts the
    job: the frames the dead runner submitted (the record's ``submitted``, written atomically with each frame) are
    still in the pipeline, their results in the job's result stream, so the adopter reads the results from the start
    and submits the rest; the stages' exactly-once commits make every frame's result appear once. A job adopted more
    than ``max_attempts`` times (its runners keep dying) fails. On SIGTERM the running jobs are handed back to the
    queue at once. Fair share: the next job is the oldest one of the tenant with the fewest jobs running."""

    def __init__(self, store: JobStore, bus: RedisBus, data_dir: Path, workers: int, inflight: int,
                 result_timeout_s: float, jpeg_quality: int, lease_ms: int = 10_000, max_attempts: int = 3,
                 poll_s: float = 0.5):
        self.store, self.bus, self.data_dir = store, bus, data_dir
        self.inflight, self.result_timeout_s, self.jpeg_quality = max(1, inflight), result_timeout_s, jpeg_quality
        self.workers, self.lease_ms, self.max_attempts, self.poll_s = max(1, workers), lease_ms, max_attempts, poll_s
        self.owner = f"gw-{os.getpid()}-{uuid.uuid4().hex[:8]}"  # the pid: which process ran a job (logs, tests)
        self.active: set[str] = set()
        self.lost: set[str] = set()
        self.stopping = threading.Event()
        self.wake = threading.Event()
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []

    def job_dir(self, job_id: str) -> Path:
        return self.data_dir / job_id

    def start(self) -> None:
        if self._threads:
            return
        self._threads = [threading.Thread(target=self._loop, daemon=True, name=f"job-{i}") for i in range(self.workers)]
        self._threads.append(threading.Thread(target=self._keep_leases, daemon=True, name="job-leases"))
        for t in self._threads:
            t.start()

    def enqueue(self, job_id: str) -> None:
        """A job was created (it is queued in Redis already): wake a local runner."""
        self.wake.set()

    def stop(self) -> None:
        """Stop taking jobs; the running ones go back to the queue for another runner (or this gateway's return)."""
        self.stopping.set()
        self.wake.set()
        for t in self._threads:
            t.join(30)

    # ------------------------------------------------------------------ taking jobs
    def _loop(self) -> None:
        backoff = self.poll_s
        while not self.stopping.is_set():
            try:
                job_id = self._claim()
                backoff = self.poll_s
            except redis.RedisError as exc:
                log.warning("job queue unavailable (%s); retrying in %.1f s", exc, backoff)
                self.stopping.wait(backoff)
                backoff = min(2 * backoff, 5.0)
                continue
            if job_id is None:
                self.wake.wait(self.poll_s)
                self.wake.clear()
                continue
            self._guarded(job_id)

    def _claim(self) -> str | None:
        """Lease the next job: queued ones and those whose runner's lease expired; fair between tenants."""
        ids = self.store.pending()
        if not ids:
            return None
        held = self.store.leased(ids)
        tenants = self.store.tenants(ids)
        running: dict[str, int] = defaultdict(int)
        for t, h in zip(tenants, held, strict=True):
            if h and t:
                running[t] += 1
        free = [(running[t], k, i) for k, (i, t, h) in enumerate(zip(ids, tenants, held, strict=True)) if not h]
        for _, _, job_id in sorted(free):
            if self.stopping.is_set():
                return None
            if self.store.try_lease(job_id, self.owner, self.lease_ms):
                with self._lock:
                    self.active.add(job_id)
                    self.lost.discard(job_id)
                return job_id
        return None

    def _keep_leases(self) -> None:
        while not self.stopping.wait(self.lease_ms / 3000):
            for job_id in list(self.active):
                try:
                    if not self.store.renew_lease(job_id, self.owner, self.lease_ms):
                        with self._lock:
                            self.lost.add(job_id)
                except redis.RedisError:
                    pass  # the runner sees the outage too

    # ------------------------------------------------------------------ one job
    def _guarded(self, job_id: str) -> None:
        t0 = time.time()
        JOBS_RUNNING.inc()
        outcome = "left"
        try:
            outcome = self._attempts(job_id)
        finally:
            JOBS_RUNNING.dec()
            with self._lock:
                self.active.discard(job_id)
                self.lost.discard(job_id)
            log.info("job %s: %s after %.2f s on %s", job_id, outcome, time.time() - t0, self.owner)

    def _attempts(self, job_id: str) -> str:
        """Run the leased job, riding out Redis outages (then it resumes from Redis); -> what became of it."""
        backoff = 0.5
        while True:
            try:
                return self._once(job_id)
            except redis.RedisError as exc:
                log.warning("job %s: Redis unavailable (%s); resuming when it is back", job_id, exc)
            while True:  # wait for Redis; keep the job if the lease is still (or again) ours
                if self.stopping.wait(backoff):
                    return "left (stopping during a Redis outage)"
                backoff = min(2 * backoff, 5.0)
                try:
                    if not (self.store.renew_lease(job_id, self.owner, self.lease_ms)
                            or self.store.try_lease(job_id, self.owner, self.lease_ms)):
                        return "left (another runner took it during a Redis outage)"
                    with self._lock:
                        self.lost.discard(job_id)
                    break
                except redis.RedisError:
                    continue

    def _once(self, job_id: str) -> str:
        job = self.store.load(job_id)
        if job is None:  # deleted while queued
            self._forget(job_id)
            return "deleted"
        if job.state in ("done", "failed"):
            self.store.finish(job_id, self.owner)
            return job.state
        try:
            if job.state == "running" and job.runner != self.owner:  # its runner died: adopt it
                attempts = job.attempts + 1
                if attempts > self.max_attempts:
                    raise JobFailedError(f"the gateways running this job stopped {job.attempts} times while it ran "
                                         f"(max {self.max_attempts}); submit it again")
                self._set(job_id, attempts=attempts)
                log.warning("job %s: adopted from %s at %d/%d frames submitted (attempt %d)", job_id,
                            job.runner or "?", job.submitted, job.frames_total, attempts + 1)
            self._run(job)
            JOBS.labels("done").inc()
            JOB_SECONDS.observe(time.time() - job.created)
            outcome = "done"
        except JobCancelledError:
            self._forget(job_id)
            return "deleted"
        except JobLeftError as exc:
            if self.stopping.is_set():  # hand-over: queued again, for another runner now or this gateway's return
                self.store.update(job_id, self.owner, state="queued", runner="")
            self.store.release(job_id, self.owner)
            return f"left ({exc})"
        except JobFailedError as exc:
            JOBS.labels("failed").inc()
            self.store.update(job_id, state="failed", error=str(exc), finished=time.time())
            outcome = "failed"
        except redis.RedisError:
            raise
        except Exception as exc:
            log.exception("job %s failed", job_id)
            JOBS.labels("failed").inc()
            self.store.update(job_id, state="failed", error=f"internal error: {type(exc).__name__}: {exc}",
                              finished=time.time())
            outcome = "failed"
        self.bus.r.delete(self.bus.out_stream(job_id))
        self.store.finish(job_id, self.owner)
        return outcome

    def _forget(self, job_id: str) -> None:
        self.bus.r.delete(self.bus.out_stream(job_id))
        self.store.finish(job_id, self.owner)
        remove_tree(self.job_dir(job_id))

    def _set(self, job_id: str, **values: Any) -> None:
        """Update the record as the job's runner: a deleted job cancels, a lost lease leaves."""
        done = self.store.update(job_id, self.owner, **values)
        if done == 0:
            raise JobCancelledError()
        if done < 0:
            raise JobLeftError("another runner holds the job's lease")

    def _check(self, job_id: str) -> None:
        if self.stopping.is_set():
            raise JobLeftError("the gateway is stopping")
        if job_id in self.lost:
            raise JobLeftError("the job's lease expired")

    def _run(self, job: Job) -> None:
        d = self.job_dir(job.id)
        if not (d / "upload_video").is_file() or not (d / "head_pose.npy").is_file():
            raise JobFailedError("the job's upload is not on this gateway's storage (every gateway replica must share "
                                 "EGOAVATAR_DATA_DIR); submit the video again")
        for sub in ("frames", "vertices", "gaussians"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        video = json.loads(job.video)
        fps = Fraction(video["fps_fraction"])
        spec = ViewSpec.from_json(job.views)
        outputs = [o for o in job.outputs.split(",") if o]
        poses = np.load(d / "head_pose.npy")
        resume = min(job.submitted, job.frames_total)  # frames a previous runner put into the pipeline
        self._set(job.id, state="running", started=job.started or time.time(), runner=self.owner)
        reader = ResultReader(self.bus, job.id)  # from the start: the results a previous runner collected too
        timings = StageTimings()
        theta: dict[int, np.ndarray] = {}
        state = {"done": 0, "last_result": time.monotonic(), "last_update": 0.0, "root": root_hint_from_theta(np.zeros(3))}

        def collect(block_ms: int) -> None:
            for res in reader.poll(block_ms=block_ms or None):  # XREAD BLOCK 0 would wait forever
                if res.WhichOneof("result") == "error":
                    e = res.error
                    raise JobFailedError(f"frame {e.header.seq} failed in stage {e.stage or '?'} ({e.code}): {e.message}")
                self._keep(d, res.frame, theta)
                if len(res.frame.theta) == NUM_DOF:
                    state["root"] = root_hint_from_theta(res.frame.theta)
                timings.add(res.frame.header)
                state["done"] += 1
                state["last_result"] = time.monotonic()
            now = time.monotonic()
            if now - state["last_update"] > 0.25:
                state["last_update"] = now
                self._set(job.id, frames_done=state["done"], timings=json.dumps(timings.summary()))
            if now - state["last_result"] > self.result_timeout_s:
                raise JobFailedError(f"no result from the pipeline for {self.result_timeout_s:g} s after frame "
                                     f"{state['done']} (are the stage services running?)")
            self._check(job.id)

        submitted = 0
        for seq, bgr in enumerate(decode_frames(d / "upload_video")):
            if seq >= job.frames_total:
                break
            if seq < resume:  # in the pipeline already
                submitted += 1
                continue
            while submitted - state["done"] >= self.inflight:
                collect(100)
            t0 = time.time()
            ok, jpg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise JobFailedError(f"frame {seq} could not be encoded")
            c2w = poses[seq]
            root = root_hint_from_head(c2w) if job.head_pose == "track" else state["root"]
            f = ego_frame(jpg.tobytes(), "jpeg", bgr.shape[1], bgr.shape[0], c2w, session_id=job.id, seq=seq,
                          avatar=job.avatar, preset=job.preset, flow=pb.LOSSLESS, capture_time=t0, tenant=job.tenant,
                          outputs=outputs, views=spec.cameras_for(seq, root, c2w, (bgr.shape[1], bgr.shape[0])),
                          stream_frames=job.frames_total)
            add_span(f.header, "gateway", t0)
            published = self.bus.publish_fenced(STAGE_ORDER[0], "EgoFrame", job.id, seq, f.SerializeToString(),
                                                self.store.lease_key(job.id), self.owner, self.store.key(job.id),
                                                "submitted", str(seq + 1))
            if published == 0:
                raise JobCancelledError()
            if published < 0:
                raise JobLeftError("another runner holds the job's lease")
            submitted += 1
            if submitted % 8 == 0:
                collect(0)
        if submitted != job.frames_total:
            raise JobFailedError(f"decoded {submitted} frames, expected {job.frames_total}")
        while state["done"] < submitted:
            collect(200)
        all_theta = np.zeros((submitted, NUM_DOF), np.float32)
        for seq, th in theta.items():
            all_theta[seq] = th
        np.save(d / "theta.npy", all_theta)
        motion = "pipeline" if len(theta) == submitted else ("partial" if theta else "rest-pose")
        self._assemble(d, spec.names(), submitted, fps)
        self._set(job.id, state="done", frames_done=submitted, finished=time.time(), motion=motion,
                  timings=json.dumps(timings.summary()))

    def _keep(self, d: Path, frame: pb.RenderedFrame, theta: dict[int, np.ndarray]) -> None:
        """Store one result's views, θ, deformed vertices and Gaussians."""
        seq = int(frame.header.seq)
        for v in frame.views:
            (d / "frames" / f"{seq:06d}_{v.name}.jpg").write_bytes(_as_jpeg(v, self.jpeg_quality))
        if len(frame.theta) == NUM_DOF:
            theta[seq] = np.asarray(frame.theta, np.float32)
        if frame.num_vertices and len(frame.vertices) == 12 * frame.num_vertices:
            np.save(d / "vertices" / f"{seq:06d}.npy", np.frombuffer(frame.vertices, "<f4").reshape(-1, 3))
        if frame.gaussians_ply:
            (d / "gaussians" / f"{seq:06d}.ply").write_bytes(frame.gaussians_ply)

    def _assemble(self, d: Path, names: list[str], frames: int, fps: Fraction) -> None:
        """result.mp4: every frame's views side by side, one video frame per input frame."""
        writer = None
        try:
            for seq in range(frames):
                tiles = []
                for name in names:
                    img = cv2.imread(str(d / "frames" / f"{seq:06d}_{name}.jpg"), cv2.IMREAD_COLOR)
                    if img is None:
                        raise JobFailedError(f"frame {seq} has no {name!r} view in its result")
                    tiles.append(img)
                height = max(t.shape[0] for t in tiles)
                row = np.concatenate([np.pad(t, ((0, height - t.shape[0]), (0, 0), (0, 0))) for t in tiles], axis=1)
                if writer is None:
                    writer = Mp4Writer(d / "result.mp4.part", fps, row.shape[1], row.shape[0])
                writer.write(row[:, :, ::-1])
        finally:
            if writer is not None:
                writer.close()
        (d / "result.mp4.part").rename(d / "result.mp4")


def _as_jpeg(view: pb.RenderedView, quality: int) -> bytes:
    if view.encoding == "jpeg":
        return view.image
    if view.encoding == "png":
        img = cv2.imdecode(np.frombuffer(view.image, np.uint8), cv2.IMREAD_COLOR)
    elif view.encoding == "raw_rgb8":
        img = np.frombuffer(view.image, np.uint8).reshape(view.height, view.width, 3)[:, :, ::-1]
    else:
        raise JobFailedError(f"view {view.name!r} has an unknown encoding {view.encoding!r}")
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def require_done(job: Job) -> None:
    if job.state != "done":
        detail = f" ({job.frames_done}/{job.frames_total} frames)" if job.state == "running" else ""
        raise ConflictError(f"job {job.id} is {job.state}{detail}" + (f": {job.error}" if job.error else ""))
