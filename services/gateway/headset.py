"""The gRPC Headset service: one bidirectional stream per headset session.

The first request configures the session (avatar, views, preset, flow); then frames go in and results
come out as they are ready, exactly one response per frame. The gateway numbers the frames it passes
to the pipeline contiguously (so the stateful stages never wait for a frame it dropped) and maps the
results back to the client's sequence numbers and capture times. LIVE flow: a session has an in-flight
window (``LiveWindow``, at most ``live_max_inflight`` frames in the pipeline), within the gateway's budget of
``live_inflight_total`` frames over all its LIVE sessions, shared equally (``LiveShare``); a newer frame arriving
beyond either is dropped at once (a ``dropped`` FrameError), and the stages drop stale ones too. The
window adapts (AIMD) so that sessions sharing a slow pipeline queue few frames instead of many that
would all go stale. LOSSLESS flow instead stops reading the stream (gRPC flow control pushes back on
the client).
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
import uuid
from concurrent import futures
from typing import TYPE_CHECKING, Any

import grpc
import numpy as np
import redis
from grpc_health.v1 import health, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from egoavatar.errors import EgoAvatarError, InvalidInputError
from egoavatar.pipeline.client import result_header, submit
from egoavatar.pipeline.messages import add_span, ego_frame
from egoavatar.v1 import egoavatar_pb2 as pb
from egoavatar.v1 import egoavatar_pb2_grpc as pbg
from services.gateway.core.auth import bearer, peer_host, retry_after
from services.gateway.core.errors import PayloadTooLargeError, RateLimitedError, UnavailableError, status_of
from services.gateway.core.metrics import LIVE_FRAMES, LIVE_LATENCY, LIVE_SESSIONS
from services.gateway.sessions import SessionRegistry
from services.gateway.views import Orbit, root_hint_from_head, root_hint_from_theta, views_from_config

if TYPE_CHECKING:
    from services.gateway.context import Gateway

log = logging.getLogger("egoavatar.gateway.headset")
SERVICE_NAME = "egoavatar.v1.Headset"
ENCODINGS = ("jpeg", "png", "raw_rgb8")
__all__ = ["SERVICE_NAME", "HeadsetServicer", "LiveSession", "LiveShare", "LiveWindow", "SessionRegistry", "build_server"]


class LiveWindow:
    """A LIVE session's in-flight limit, additive increase / multiplicative decrease: it halves (at most once
    per ``target_s``) when a result comes back later than ``target_s`` after the gateway submitted it or a
    stage dropped the frame as stale, and grows by one frame per window of timely results, up to ``maximum``."""

    def __init__(self, maximum: int, target_s: float):
        self.maximum, self.target_s = max(1, maximum), target_s
        self.size = float(self.maximum)
        self._cut_at = float("-inf")

    @property
    def limit(self) -> int:
        return max(1, int(self.size))

    def on_result(self, latency_s: float | None, stale: bool, now: float) -> None:
        """One result: ``latency_s`` submit-to-result on the gateway's clock (None for an error), ``stale`` when
        a stage dropped it; ``now`` a monotonic time."""
        if stale or (latency_s is not None and latency_s > self.target_s):
            if now - self._cut_at > self.target_s:
                self.size, self._cut_at = max(1.0, self.size / 2), now
        elif latency_s is not None:
            self.size = min(float(self.maximum), self.size + 1.0 / self.size)


class LiveShare:
    """The frames in flight of a gateway's LIVE sessions: together at most ``total``, each session at most its
    equal part, ``ceil(total / sessions)`` (and its own ``LiveWindow``), and taken in turns. What waits in the
    pipeline is latency: N headsets with a window each kept N windows' worth of frames queued in the stages (issue
    #25). A frame that comes when the budget is spent, or whose session has had more frames admitted than the
    least-served active session (one that offered a frame in the last ``active_s``) plus ``slack``, is dropped at
    once, so that headsets streaming at the same rate get the same part of the rendered frames. A session that
    joins, or comes back after a pause, starts level with the others instead of owing them its absence."""

    def __init__(self, total: int, slack: int = 1, active_s: float = 0.25):
        self.total, self.slack, self.active_s = max(1, total), slack, active_s
        self._sessions: dict = {}  # session -> [frames admitted, monotonic time of its last offered frame]
        self._lock = threading.Lock()

    def join(self, session) -> None:
        with self._lock:
            self._sessions.setdefault(session, [0, float("-inf")])

    def leave(self, session) -> None:
        with self._lock:
            self._sessions.pop(session, None)

    @property
    def per_session(self) -> int:
        return max(1, -(-self.total // max(1, len(self._sessions))))

    def in_flight(self) -> int:
        """Frames in the pipeline over every session (``session.in_flight``; a racy sum is fine: a limit, not a
        count anyone keeps)."""
        with self._lock:
            return self._in_flight()

    def _in_flight(self) -> int:  # under the lock
        return sum(s.in_flight for s in self._sessions)

    def admits(self, session, window: int, now: float | None = None) -> bool:
        """One offered frame of ``session`` (``window``: its own limit): whether it may go into the pipeline now
        (then it counts as admitted)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            mine = self._sessions.get(session)
            if mine is None:  # closed (its feeder's last frame)
                return False
            others = [c for s, (c, t) in self._sessions.items() if s is not session and now - t <= self.active_s]
            if now - mine[1] > self.active_s and others:  # new or back from a pause: level with the others
                mine[0] = max(mine[0], min(others))
            mine[1] = now
            ok = (session.in_flight < min(window, self.per_session) and self._in_flight() < self.total
                  and (not others or mine[0] <= min(others) + self.slack))
            if ok:
                mine[0] += 1
            return ok


def frame_error(session: str, seq: int, capture_time: float, code: str, message: str) -> pb.HeadsetResponse:
    res = pb.FrameResult()
    res.error.header.session_id, res.error.header.seq, res.error.header.capture_time = session, seq, capture_time
    res.error.stage, res.error.code, res.error.message = "gateway", code, message
    return pb.HeadsetResponse(result=res)


class LiveSession:
    def __init__(self, gw: Gateway, tenant: str, config: pb.SessionConfig, share: LiveShare | None = None):
        s = gw.settings
        self.gw, self.tenant, self.s = gw, tenant, s
        self.avatar = config.avatar or "s1"
        gw.check_avatar(self.avatar)
        named = list(config.named_views) or ([] if config.views else ["front"])
        self.spec = views_from_config(list(config.views), named, s.max_views, s.max_view_pixels)
        self.preset = config.preset or "realtime"
        if self.preset not in ("realtime", "quality"):
            raise InvalidInputError(f"preset must be realtime or quality, got {self.preset!r}")
        self.flow = config.flow if config.flow == pb.LOSSLESS else pb.LIVE
        self.static_pose = gw.characters.static_head_pose(self.avatar)
        self.root = root_hint_from_theta(np.zeros(3))  # from the latest result's θ, for frames without a pose
        self.id = uuid.uuid4().hex
        self.started = time.time()
        self.pending: dict[int, tuple[int, float, float]] = {}  # pipeline seq -> (client seq, capture, submit time)
        self.window = LiveWindow(s.live_max_inflight, s.live_target_latency_s)
        self.share = share or LiveShare(s.live_inflight_total)
        self.outbox: queue.SimpleQueue[pb.HeadsetResponse] = queue.SimpleQueue()
        self.submitted = self.answered = self.frames_in = self.dropped = self.delivered = 0
        self.latencies: list[float] = []
        self.cond = threading.Condition()
        self.feed_done = threading.Event()
        self.stop = threading.Event()
        self._viewer: tuple[float, Orbit | None] = (0.0, None)
        gw.sessions.open(self.id, tenant, self.avatar, self.spec.names(), pb.FlowMode.Name(self.flow))
        if self.flow == pb.LIVE:
            self.share.join(self)

    # ------------------------------------------------------------------ frames in
    def _feed(self, requests) -> None:
        try:
            for req in requests:
                if self.stop.is_set():
                    break
                if req.WhichOneof("msg") == "frame":
                    try:
                        self._frame(req.frame)
                    except redis.RedisError as exc:  # Redis away: this frame is dropped, the session goes on
                        f = req.frame
                        self.outbox.put(frame_error(self.id, int(f.header.seq), float(f.header.capture_time or 0),
                                                    "dropped", f"pipeline unavailable ({type(exc).__name__})"))
        except Exception as exc:  # the client went away mid-stream
            if not isinstance(exc, grpc.RpcError):
                log.exception("session %s: reading frames failed", self.id)
        finally:
            self.feed_done.set()

    def _viewer_orbit(self) -> Orbit | None:
        t, orbit = self._viewer
        if time.monotonic() - t > 0.1:
            with contextlib.suppress(redis.RedisError):  # Redis away: the last orbit holds
                orbit = self.gw.sessions.viewer(self.id)
            self._viewer = (time.monotonic(), orbit)
        return orbit

    def _check(self, f: pb.EgoFrame) -> np.ndarray | None:
        """Validate an incoming frame; -> its camera_to_world [4, 4] (None: not tracked)."""
        if not f.image:
            raise InvalidInputError("frame has no image")
        if len(f.image) > self.s.live_max_frame_mb * 2**20:
            raise PayloadTooLargeError(f"frame of {len(f.image) / 2**20:.1f} MiB is over {self.s.live_max_frame_mb:g} MiB")
        if (f.encoding or "jpeg") not in ENCODINGS:
            raise InvalidInputError(f"encoding must be one of {', '.join(ENCODINGS)}, got {f.encoding!r}")
        w, h = f.header.image_width, f.header.image_height
        if not (0 < w <= self.s.max_width and 0 < h <= self.s.max_height):
            raise InvalidInputError(f"frame size {w}x{h} (header.image_width x image_height) is outside "
                                    f"1..{self.s.max_width}x{self.s.max_height}")
        if f.encoding == "raw_rgb8" and len(f.image) != w * h * 3:
            raise InvalidInputError("raw_rgb8 image size does not match width x height x 3")
        if not f.header.camera_to_world:
            return None
        c2w = np.asarray(f.header.camera_to_world, np.float64)
        if c2w.size != 16 or not np.isfinite(c2w).all():
            raise InvalidInputError("camera_to_world must be 16 finite numbers (4x4 row-major)")
        c2w = c2w.reshape(4, 4)
        R = c2w[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.abs(c2w[3] - [0, 0, 0, 1]).max() > 1e-6:
            raise InvalidInputError("camera_to_world must be a rigid transform")
        return c2w

    def _frame(self, f: pb.EgoFrame) -> None:
        arrival = time.time()
        self.frames_in += 1
        cseq, cct = int(f.header.seq), float(f.header.capture_time or arrival)
        try:
            tracked = self._check(f)
            c2w = self.static_pose if tracked is None else tracked
            root = self.root if tracked is None else root_hint_from_head(tracked)
            size = (f.header.image_width, f.header.image_height)
            views = self.spec.cameras_for(self.submitted, root, c2w, size, self._viewer_orbit())
        except EgoAvatarError as exc:
            LIVE_FRAMES.labels("invalid").inc()
            self.outbox.put(frame_error(self.id, cseq, cct, "invalid_input", str(exc)))
            return
        with self.cond:
            if self.flow == pb.LIVE and not self.share.admits(self, self.window.limit):
                self.dropped += 1
                LIVE_FRAMES.labels("dropped_gateway").inc()
                self.outbox.put(frame_error(self.id, cseq, cct, "dropped", f"pipeline busy: frames in flight "
                                            f"{self.in_flight} of this session's {self.limit}, {self.share.in_flight()} "
                                            f"of the gateway's {self.share.total}"))
                return
            while self.in_flight >= self.s.lossless_max_inflight and not self.stop.is_set():
                self.cond.wait(0.5)
            pseq = self.submitted
            self.pending[pseq] = (cseq, cct, time.monotonic())
            self.submitted += 1
        out = ego_frame(f.image, f.encoding or "jpeg", *size, c2w, session_id=self.id, seq=pseq, avatar=self.avatar,
                        preset=self.preset, flow=self.flow, tenant=self.tenant, views=views,
                        capture_time=cct if abs(cct - arrival) < self.s.clock_skew_s else arrival)
        add_span(out.header, "gateway", arrival)
        try:
            submit(self.gw.bus, out)
        except redis.RedisError as exc:  # Redis away (restarting): the frame is dropped, its number given back
            with self.cond:
                self.pending.pop(pseq, None)
                self.submitted -= 1  # the pipeline's numbers stay contiguous (only this thread submits)
                self.dropped += 1
            LIVE_FRAMES.labels("dropped_gateway").inc()
            self.outbox.put(frame_error(self.id, cseq, cct, "dropped", f"pipeline unavailable ({type(exc).__name__}); "
                                        "the session goes on when it is back"))

    @property
    def limit(self) -> int:
        """LIVE: the frames this session may have in the pipeline (its window, within its share of the gateway's)."""
        return min(self.window.limit, self.share.per_session)

    @property
    def in_flight(self) -> int:
        return self.submitted - self.answered

    # ------------------------------------------------------------------ results out
    def run(self, requests, context: grpc.ServicerContext):
        feeder = threading.Thread(target=self._feed, args=(requests,), daemon=True, name=f"feed-{self.id[:8]}")
        feeder.start()
        stream, last_id = self.gw.bus.out_stream(self.id), "0-0"
        drain_until, last_update = None, 0.0
        try:
            while context.is_active():
                while True:
                    try:
                        yield self.outbox.get_nowait()
                    except queue.Empty:
                        break
                if self.feed_done.is_set():
                    with self.cond:
                        idle = self.answered >= self.submitted
                    if idle and self.outbox.empty():
                        break
                    drain_until = drain_until or time.monotonic() + self.s.live_drain_s
                    if time.monotonic() > drain_until:
                        break
                try:
                    resp = self.gw.bus.r.xread({stream: last_id}, count=64, block=20)
                    if time.monotonic() - last_update > 1.0:
                        last_update = time.monotonic()
                        self.gw.sessions.update(self.id, **self.counters())
                except redis.RedisError:  # Redis away: ride it out (frames meanwhile are answered as dropped)
                    resp = None
                    time.sleep(0.1)
                for _, items in resp or []:
                    for entry_id, fields in items:
                        last_id = entry_id
                        msg = self._result(fields[b"p"])
                        if msg is not None:
                            yield msg
                yield from self._expire_lost()
        finally:
            self.stop.set()
            with self.cond:
                self.cond.notify_all()

    def _result(self, payload: bytes) -> pb.HeadsetResponse | None:
        t = time.time()
        res = pb.FrameResult()
        res.ParseFromString(payload)
        header = result_header(res)
        with self.cond:
            meta = self.pending.pop(int(header.seq), None)
            if meta is None:
                return None
            self.answered += 1
            is_frame = res.WhichOneof("result") == "frame"
            now = time.monotonic()
            self.window.on_result(now - meta[2] if is_frame else None,
                                  not is_frame and res.error.code == "dropped", now)
            self.cond.notify_all()
        header.seq, header.capture_time = meta[0], meta[1]
        add_span(header, "gateway", t)
        if is_frame:
            self.delivered += 1
            if len(res.frame.theta) == 54:
                self.root = root_hint_from_theta(res.frame.theta)
            LIVE_FRAMES.labels("delivered").inc()
            if abs(t - meta[1]) < self.s.clock_skew_s:
                LIVE_LATENCY.observe(t - meta[1])
                self.latencies.append(t - meta[1])
        else:
            self.dropped += res.error.code == "dropped"
            LIVE_FRAMES.labels("dropped_pipeline" if res.error.code == "dropped" else "failed").inc()
        return pb.HeadsetResponse(result=res)

    def _expire_lost(self):
        """LIVE frames without a result for ``live_result_timeout_s`` (lost in a Redis restart's last second) are
        answered as dropped, so that the in-flight window does not stay full for good."""
        if self.flow != pb.LIVE:
            return
        cutoff = time.monotonic() - self.s.live_result_timeout_s
        with self.cond:
            lost = [(q, m) for q, m in self.pending.items() if m[2] < cutoff]
            for q, _ in lost:
                del self.pending[q]
                self.answered += 1
                self.dropped += 1
                self.window.on_result(None, True, time.monotonic())
            if lost:
                self.cond.notify_all()
        for _, (cseq, cct, _) in lost:
            LIVE_FRAMES.labels("lost").inc()
            yield frame_error(self.id, cseq, cct, "dropped",
                              f"no result within {self.s.live_result_timeout_s:g} s (the pipeline restarted?)")

    def counters(self) -> dict[str, Any]:
        lat = self.latencies[-500:]
        return {"frames_in": self.frames_in, "frames_out": self.delivered, "dropped": self.dropped,
                "inflight_limit": self.limit, "latency_p50_ms": round(1000 * float(np.median(lat)), 1) if lat else 0}

    def close(self) -> None:
        if self.flow == pb.LIVE:
            self.share.leave(self)
        try:
            self.gw.sessions.close(self.id, self.tenant, **self.counters())
            self.gw.bus.r.delete(self.gw.bus.out_stream(self.id))
        except redis.RedisError as exc:  # the record and the stream expire on their own
            log.warning("session %s: closing its record failed (%s)", self.id, exc)


class HeadsetServicer(pbg.HeadsetServicer):
    def __init__(self, gw: Gateway):
        self.gw = gw
        self._lock = threading.Lock()
        self.open = 0
        self.share = LiveShare(gw.settings.live_inflight_total)

    def Stream(self, request_iterator, context):
        session = None
        try:
            metadata = {k.lower(): v for k, v in context.invocation_metadata()}
            tenant = self.gw.auth.authenticate(bearer(metadata.get("authorization")), peer_host(context.peer()))
            self.gw.check_available()
            first = next(request_iterator, None)
            if first is None:
                return
            if first.WhichOneof("msg") != "config":
                raise InvalidInputError("the first message of a Headset stream must be a SessionConfig")
            with self._lock:
                if self.open >= self.gw.settings.live_max_sessions:
                    raise UnavailableError(f"this gateway serves {self.gw.settings.live_max_sessions} live sessions at most")
                self.open += 1
                LIVE_SESSIONS.set(self.open)
            try:
                session = LiveSession(self.gw, tenant, first.config, self.share)
            except BaseException:
                self._release()
                raise
        except EgoAvatarError as exc:
            _, code, _ = status_of(exc)
            if isinstance(exc, RateLimitedError):
                context.set_trailing_metadata((("retry-after", str(retry_after(exc.retry_after_s))),))
            context.abort(code, str(exc))
        except redis.RedisError as exc:
            context.abort(grpc.StatusCode.UNAVAILABLE, f"the session store (Redis) is unavailable "
                                                       f"({type(exc).__name__}); retry in a few seconds")
        log.info("session %s opened (tenant %s)", session.id, session.tenant)
        try:
            yield pb.HeadsetResponse(session_id=session.id)
            yield from session.run(request_iterator, context)
        finally:
            session.close()
            self._release()
            log.info("session %s closed: %s", session.id, session.counters())

    def _release(self) -> None:
        with self._lock:
            self.open -= 1
            LIVE_SESSIONS.set(self.open)


def build_server(gw: Gateway, port: int | None = None) -> tuple[grpc.Server, health.HealthServicer, int]:
    """The gateway's gRPC server (Headset + health + reflection), not started; -> (server, health, bound port)."""
    s = gw.settings
    frame_bytes = int(s.live_max_frame_mb * 2**20) + 2**20
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=s.live_max_sessions + 8, thread_name_prefix="grpc"),
                         options=[("grpc.max_receive_message_length", frame_bytes),
                                  ("grpc.max_send_message_length", 64 * 2**20)],
                         maximum_concurrent_rpcs=s.live_max_sessions + 16)
    pbg.add_HeadsetServicer_to_server(HeadsetServicer(gw), server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection((SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
    bound = server.add_insecure_port(f"{s.grpc_host}:{s.headset_port if port is None else port}")
    if not bound:
        raise UnavailableError(f"cannot listen on {s.grpc_host}:{s.headset_port}")
    return server, health_servicer, bound
