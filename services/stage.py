"""What every stage service owns: its settings (``EGOAVATAR_*``), the Redis worker loop around the pipeline's stage,
a gRPC server (unary + streaming RPCs for direct calls, standard health and reflection), Prometheus metrics and JSON
logs. ``services/<stage>/server.py`` (run by ``egoavatar-service <stage>``) calls ``main`` with its stage's name.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from concurrent import futures
from dataclasses import fields

import grpc
import torch
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from prometheus_client import start_http_server
from pydantic_settings import BaseSettings, SettingsConfigDict

from egoavatar.errors import InternalError, InvalidInputError, NotFoundError
from egoavatar.lru import LRU
from egoavatar.pipeline.messages import add_span
from egoavatar.pipeline.registry import stage_spec
from egoavatar.pipeline.stage import PassThrough, Stage
from egoavatar.pipeline.stages import make_stage
from egoavatar.pipeline.transport import RedisBus
from egoavatar.pipeline.warmup import warm_stage
from egoavatar.pipeline.worker import StageWorker, WorkerConfig
from egoavatar.v1 import egoavatar_pb2_grpc as pbg
from services.logs import setup_logging


class ServiceSettings(BaseSettings):
    """A stage service's configuration (``EGOAVATAR_<FIELD>``): the service's own fields, then its worker's
    (``worker_config()``; every WorkerConfig field is one here, a service reading fewer entries per step)."""

    model_config = SettingsConfigDict(env_prefix="EGOAVATAR_", extra="ignore")

    stage: str = "pose"
    redis_url: str = "redis://127.0.0.1:6379/0"
    # ports: N, or "A-B" for the first free port in A..B (replicas sharing a network namespace)
    grpc_port: int | str = -1  # -1: the stage's default port, 0: no TCP port
    grpc_host: str = "127.0.0.1"
    health_socket: str = ""  # also serve gRPC (health) on this unix socket: the container's own healthcheck
    metrics_port: int | str = 0  # 0: no metrics endpoint
    partitions: int = 8
    max_avatars: int = 4  # avatars kept loaded per process (LRU)
    ort_threads: int = 1  # onnxruntime intra-op threads
    # the pose detector also runs the mirrored crop and averages (≈ 2× its network time); None: as the model was
    # made to run (a detector distilled from its flip test runs in one pass)
    pose_flip_test: bool | None = None
    torch_threads: int = 1
    passthrough: bool = False  # forward frames unchanged (transport overhead runs)
    passthrough_work_s: float = 0.0
    warmup: str = "s1"  # avatars run through the stage on the sample clip before SERVING ("": none)
    log_level: str = "INFO"
    # the worker (WorkerConfig's fields and defaults, but the batch)
    batch: int = 8
    stateful_batch: int = WorkerConfig.stateful_batch
    block_ms: int = WorkerConfig.block_ms
    claim_idle_ms: int = WorkerConfig.claim_idle_ms
    max_deliveries: int = WorkerConfig.max_deliveries
    lease_ms: int = WorkerConfig.lease_ms
    live_max_age_s: float = WorkerConfig.live_max_age_s
    gap_timeout_s: float = WorkerConfig.gap_timeout_s
    batch_yield: float = WorkerConfig.batch_yield
    live_gap_timeout_s: float = WorkerConfig.live_gap_timeout_s
    lag_every_s: float = WorkerConfig.lag_every_s

    def worker_config(self) -> WorkerConfig:
        return WorkerConfig(**{f.name: getattr(self, f.name) for f in fields(WorkerConfig)})


def build_stage(settings: ServiceSettings) -> Stage:
    name = stage_spec(settings.stage).name
    if settings.passthrough:
        return PassThrough.of(name, work_s=settings.passthrough_work_s)
    extra = {"flip_test": settings.pose_flip_test} if name == "pose" else {}
    return make_stage(name, max_avatars=settings.max_avatars, ort_threads=settings.ort_threads, **extra)


class StageServicer:
    """The stage's gRPC face: direct calls run the same stage object (session state kept in-process, for
    the ``max_sessions`` most recently seen sessions)."""

    def __init__(self, stage: Stage, max_sessions: int = 1024):
        self.stage, self.max_sessions = stage, max_sessions
        self.states = LRU(max_sessions)
        self.lock = threading.Lock()

    def _one(self, msg, context):
        t0 = time.time()
        try:
            with self.lock:
                state = self.states.get(msg.header.session_id) if self.stage.stateful else None
                out, new_state = self.stage.process(msg, state)
                if self.stage.stateful:
                    self.states.put(msg.header.session_id, new_state)
        except NotFoundError as exc:
            context.abort(grpc.StatusCode.NOT_FOUND, str(exc))
        except InvalidInputError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        except Exception as exc:
            logging.getLogger("egoavatar.service").exception("direct call failed")
            context.abort(grpc.StatusCode.INTERNAL, f"{type(exc).__name__}: {exc}")
        add_span(out.header, self.stage.name, t0)
        return out

    def _many(self, requests, context):
        for msg in requests:
            yield self._one(msg, context)


class PoseDetectionServicer(pbg.PoseDetectionServicer):
    def __init__(self, core: StageServicer):
        self.Detect, self.DetectStream = core._one, core._many


class IKSolvingServicer(pbg.IKSolvingServicer):
    def __init__(self, core: StageServicer):
        self.Solve, self.SolveStream = core._one, core._many


class GeometryServicer(pbg.GeometryServicer):
    def __init__(self, core: StageServicer):
        self.Deform, self.DeformStream = core._one, core._many


class RenderingServicer(pbg.RenderingServicer):
    def __init__(self, core: StageServicer):
        self.Render, self.RenderStream = core._one, core._many


SERVICERS = {c.__name__.removesuffix("Servicer"): c for c in
             (PoseDetectionServicer, IKSolvingServicer, GeometryServicer, RenderingServicer)}


def add_servicer(server: grpc.Server, stage: Stage) -> None:
    """Serve ``stage`` as its gRPC service (the registry's ``service``: unary and streaming RPCs)."""
    spec = stage_spec(stage.name)
    servicer = SERVICERS[spec.service](StageServicer(stage))
    getattr(pbg, f"add_{spec.service}Servicer_to_server")(servicer, server)


def warm_up(stage: Stage, settings: ServiceSettings, log: logging.Logger) -> bool:
    """Load the warm-up avatars and run the sample through the stage (egoavatar.pipeline.warmup) -> whether it worked;
    a failure is logged with its reason (the service then never says SERVING)."""
    avatars = [a.strip() for a in settings.warmup.split(",") if a.strip()]
    if settings.passthrough or not avatars:
        return True
    try:
        log.info("stage %s warming up (%s)", settings.stage, ", ".join(avatars))
        log.info("stage %s warm in %.1f s", settings.stage, warm_stage(stage, avatars))
    except Exception as exc:
        log.exception("stage %s warm-up failed (%s: %s): not serving; health stays NOT_SERVING",
                      settings.stage, type(exc).__name__, exc)
        return False
    return True


def candidate_ports(spec: int | str) -> list[int]:
    """A port setting (N or "A-B") -> the ports to try, in order."""
    first, _, last = str(spec).strip().partition("-")
    try:
        lo, hi = int(first), int(last or first)
    except ValueError:
        raise InvalidInputError(f"port {spec!r} is not N or A-B") from None
    if not 0 < lo <= hi < 65536:
        raise InvalidInputError(f"port range {spec!r} is outside 1..65535 or empty")
    return list(range(lo, hi + 1))


def bind_first_free(spec: int | str, bind) -> int:
    """Call ``bind(port)`` on each candidate of ``spec`` until one succeeds -> that port."""
    for port in candidate_ports(spec):
        try:
            if bind(port):
                return port
        except (OSError, RuntimeError):
            continue
    raise InternalError(f"no free port in {spec}: every candidate is in use")


def serve(settings: ServiceSettings, stop: threading.Event | None = None) -> None:
    setup_logging(settings.log_level)
    torch.set_num_threads(max(1, settings.torch_threads))
    log = logging.getLogger("egoavatar.service")
    stage = build_stage(settings)
    bus = RedisBus.from_url(settings.redis_url, partitions=settings.partitions)
    worker = StageWorker(stage, bus, settings.worker_config())
    if stop is not None:
        worker.stop = stop
    server = None
    health_servicer = health.HealthServicer()

    def set_health(status) -> None:
        for name in ("", stage_spec(settings.stage).service_name):
            health_servicer.set(name, status)

    set_health(health_pb2.HealthCheckResponse.NOT_SERVING)  # the servicer starts SERVING; not before the warm-up
    spec = str(settings.grpc_port).strip()
    spec = str(stage_spec(settings.stage).grpc_port) if spec == "-1" else spec
    port = metrics = 0
    if spec != "0" or settings.health_socket:
        # no SO_REUSEPORT: a second replica must not share a port (and its health answers) with the first
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=4), options=[("grpc.so_reuseport", 0)])
        add_servicer(server, stage)
        health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
        names = (stage_spec(settings.stage).service_name, health.SERVICE_NAME, reflection.SERVICE_NAME)
        reflection.enable_server_reflection(names, server)
        if spec != "0":
            port = bind_first_free(spec, lambda p: server.add_insecure_port(f"{settings.grpc_host}:{p}"))
        if settings.health_socket:
            server.add_insecure_port(f"unix:{settings.health_socket}")
        server.start()
    if str(settings.metrics_port).strip() != "0":
        metrics = bind_first_free(settings.metrics_port, lambda p: start_http_server(p, addr=settings.grpc_host) or True)

    def on_signal(signum, _frame):
        log.info("signal %d: finishing in-flight work and stopping", signum)
        worker.stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)

    def readiness():
        while not worker.stop.wait(0.5):
            ok = worker.connected and stage.ready()
            status = health_pb2.HealthCheckResponse.SERVING if ok else health_pb2.HealthCheckResponse.NOT_SERVING
            set_health(status)

    if warm_up(stage, settings, log):
        threading.Thread(target=readiness, daemon=True).start()
        log.info("stage %s serving (gRPC %s, metrics %s, redis %s)", settings.stage, port or "off", metrics or "off",
                 settings.redis_url.split("@")[-1])
        worker.run()
    else:  # not ready and not consuming: the other replicas take the frames; the orchestrator sees it unhealthy
        worker.stop.wait()
    set_health(health_pb2.HealthCheckResponse.NOT_SERVING)
    if server is not None:
        server.stop(grace=2).wait()
    log.info("stage %s stopped", settings.stage)


def main(stage: str | None = None) -> None:
    settings = ServiceSettings(**({"stage": stage} if stage else {}))
    serve(settings)

