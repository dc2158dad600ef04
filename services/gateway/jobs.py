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
import threading
import time
import uuid
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import redis

from egoavatar.errors import NotFoundError
from egoavatar.pipeline.client import ResultReader, submit
from egoavatar.pipeline.messages import STAGE_ORDER, add_span
from egoavatar.pipeline.transport import RedisBus
from egoavatar.v1 import egoavatar_pb2 as pb
from services.gateway.core.errors import ConflictError
from services.gateway.core.metrics import JOB_SECONDS, JOBS, JOBS_RUNNING
from services.gateway.media import Mp4Writer, decode_frames, remove_tree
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

    def public(self) -> dict[str, Any]:
        video = json.loads(self.video or "{}")
        return {"id": self.id, "state": self.state, "frames_done": self.frames_done, "frames_total": self.frames_total,
                "created": self.created, "started": self.started or None, "finished": self.finished or None,
                "avatar": self.avatar, "views": ViewSpec.from_json(self.views).names() if self.views else [],
                "preset": self.preset, "fps": video.get("fps"), "video": video, "head_pose": self.head_pose,
                "outputs": [o for o in self.outputs.split(",") if o],
                "timings": json.loads(self.timings or "{}"), "motion": self.motion or None, "error": self.error or None}


class JobStore:
    """Job records as Redis hashes ``ea:gw:job:<id>`` plus a per-tenant index ``ea:gw:jobs:<tenant>``."""

    def __init__(self, r: redis.Redis, ttl_s: int, prefix: str = "ea:gw"):
        self.r, self.ttl, self.prefix = r, ttl_s, prefix

    def _key(self, job_id: str) -> str:
        return f"{self.prefix}:job:{job_id}"

    def _index(self, tenant: str) -> str:
        return f"{self.prefix}:jobs:{tenant}"

    @staticmethod
    def new_id() -> str:
        return uuid.uuid4().hex

    def create(self, job: Job) -> None:
        pipe = self.r.pipeline()
        pipe.hset(self._key(job.id), mapping={k: str(v) for k, v in asdict(job).items()})
        pipe.expire(self._key(job.id), self.ttl)
        pipe.zadd(self._index(job.tenant), {job.id: job.created})
        pipe.expire(self._index(job.tenant), self.ttl)
        pipe.execute()

    def load(self, job_id: str) -> Job | None:
        raw = self.r.hgetall(self._key(job_id))
        if not raw:
            return None
        d = {k.decode(): v.decode() for k, v in raw.items()}
        types = {f: type(v) for f, v in asdict(Job("", "")).items()}
        return Job(**{k: types[k](v) for k, v in d.items() if k in types})

    def get(self, tenant: str, job_id: str) -> Job:
        """The tenant's job; another tenant's (or an unknown) id is NotFound, never Forbidden."""
        job = self.load(job_id) if len(job_id) <= 64 else None
        if job is None or job.tenant != tenant:
            raise NotFoundError(f"job {job_id!r} not found")
        return job

    def update(self, job_id: str, **values: Any) -> None:
        if self.r.exists(self._key(job_id)):  # a deleted job stays deleted
            self.r.hset(self._key(job_id), mapping={k: str(v) for k, v in values.items()})

    def list(self, tenant: str, limit: int = 100) -> list[Job]:
        ids = [i.decode() for i in self.r.zrevrange(self._index(tenant), 0, limit - 1)]
        jobs = [self.load(i) for i in ids]
        gone = [i for i, j in zip(ids, jobs, strict=True) if j is None]
        if gone:
            self.r.zrem(self._index(tenant), *gone)
        return [j for j in jobs if j is not None and j.tenant == tenant]

    def delete(self, job: Job) -> None:
        pipe = self.r.pipeline()
        pipe.delete(self._key(job.id))
        pipe.zrem(self._index(job.tenant), job.id)
        pipe.execute()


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
    pass


class JobFailedError(Exception):
    pass


class JobRunner:
    """Runs queued jobs (``workers`` at a time) through the pipeline: LOSSLESS flow, bounded in-flight frames."""

    def __init__(self, store: JobStore, bus: RedisBus, data_dir: Path, workers: int, inflight: int,
                 result_timeout_s: float, jpeg_quality: int):
        self.store, self.bus, self.data_dir = store, bus, data_dir
        self.inflight, self.result_timeout_s, self.jpeg_quality = max(1, inflight), result_timeout_s, jpeg_quality
        self.pool = ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="job")
        self.cancelled: set[str] = set()
        self.queued: set[str] = set()
        self.active: set[str] = set()
        self.stopping = threading.Event()
        self._lock = threading.Lock()

    def job_dir(self, job_id: str) -> Path:
        return self.data_dir / job_id

    def enqueue(self, job_id: str) -> None:
        with self._lock:
            self.queued.add(job_id)
        self.pool.submit(self._guarded, job_id)

    def cancel(self, job_id: str) -> None:
        with self._lock:
            self.cancelled.add(job_id)

    def stop(self) -> None:
        """Stop taking jobs; running and queued ones fail as interrupted (their clients resubmit)."""
        self.stopping.set()
        self.pool.shutdown(wait=True, cancel_futures=True)
        for job_id in list(self.queued):
            self.store.update(job_id, state="failed", finished=time.time(),
                              error="interrupted: the gateway was stopped before the job ran; submit it again")

    # ------------------------------------------------------------------ one job
    def _guarded(self, job_id: str) -> None:
        t0 = time.time()
        with self._lock:
            self.queued.discard(job_id)
            if job_id in self.cancelled:
                self.cancelled.discard(job_id)
                remove_tree(self.job_dir(job_id))
                return
            self.active.add(job_id)
        JOBS_RUNNING.inc()
        try:
            job = self.store.load(job_id)
            if job is None:
                return
            if self.stopping.is_set():
                raise JobFailedError("interrupted: the gateway was stopped before the job ran; submit it again")
            self._run(job)
            JOBS.labels("done").inc()
            JOB_SECONDS.observe(time.time() - job.created)
        except JobCancelledError:
            log.info("job %s cancelled", job_id)
        except JobFailedError as exc:
            JOBS.labels("failed").inc()
            self.store.update(job_id, state="failed", error=str(exc), finished=time.time())
        except Exception as exc:
            log.exception("job %s failed", job_id)
            JOBS.labels("failed").inc()
            self.store.update(job_id, state="failed", error=f"internal error: {type(exc).__name__}: {exc}",
                              finished=time.time())
        finally:
            JOBS_RUNNING.dec()
            with self._lock:
                self.active.discard(job_id)
                cancelled = job_id in self.cancelled
                self.cancelled.discard(job_id)
            self.bus.r.delete(self.bus.out_stream(job_id))
            if cancelled:
                remove_tree(self.job_dir(job_id))
            log.info("job %s finished in %.2f s", job_id, time.time() - t0)

    def _check(self, job_id: str) -> None:
        if job_id in self.cancelled:
            raise JobCancelledError()
        if self.stopping.is_set():
            raise JobFailedError("interrupted: the gateway was stopped while the job ran; submit it again")

    def _run(self, job: Job) -> None:
        d = self.job_dir(job.id)
        for sub in ("frames", "vertices", "gaussians"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        video = json.loads(job.video)
        fps = Fraction(video["fps_fraction"])
        spec = ViewSpec.from_json(job.views)
        outputs = [o for o in job.outputs.split(",") if o]
        poses = np.load(d / "head_pose.npy")
        self.store.update(job.id, state="running", started=time.time())
        reader = ResultReader(self.bus, job.id)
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
                self.store.update(job.id, frames_done=state["done"], timings=json.dumps(timings.summary()))
            if now - state["last_result"] > self.result_timeout_s:
                raise JobFailedError(f"no result from the pipeline for {self.result_timeout_s:g} s after frame "
                                     f"{state['done']} (are the stage services running?)")
            self._check(job.id)

        submitted = 0
        for seq, bgr in enumerate(decode_frames(d / "upload_video")):
            if seq >= job.frames_total:
                break
            while submitted - state["done"] >= self.inflight:
                collect(100)
            t0 = time.time()
            ok, jpg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise JobFailedError(f"frame {seq} could not be encoded")
            c2w = poses[seq]
            f = pb.EgoFrame(image=jpg.tobytes(), encoding="jpeg", width=bgr.shape[1], height=bgr.shape[0],
                            camera_to_world=c2w.ravel().tolist())
            h = f.header
            h.session_id, h.seq, h.capture_time, h.avatar = job.id, seq, t0, job.avatar
            h.flow, h.preset, h.tenant = pb.LOSSLESS, job.preset, job.tenant
            h.outputs[:] = outputs
            root = root_hint_from_head(c2w) if job.head_pose == "track" else state["root"]
            h.views.extend(spec.cameras_for(seq, root, c2w, (bgr.shape[1], bgr.shape[0])))
            add_span(h, "gateway", t0)
            submit(self.bus, f)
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
        self.store.update(job.id, state="done", frames_done=submitted, finished=time.time(), motion=motion,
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
