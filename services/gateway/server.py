"""`egoavatar-service gateway` (or `python -m services.gateway.server`): the gateway process — uvicorn (REST, WebSocket, web page) and the
gRPC Headset server side by side, configured from EGOAVATAR_* (core/config.py).

SIGTERM / SIGINT: stop being ready (/readyz 503, gRPC health NOT_SERVING), give live streams
``shutdown_grace_s`` to finish, stop uvicorn (open requests finish), hand the jobs it runs back to the
queue (another replica, or this gateway when it returns, continues them), exit 0.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading

import uvicorn
from grpc_health.v1 import health_pb2
from pydantic import ValidationError

from services.gateway.context import Gateway
from services.gateway.core.config import Settings
from services.gateway.headset import SERVICE_NAME, build_server
from services.gateway.main import create_app
from services.logs import setup_logging

log = logging.getLogger("egoavatar.gateway")


def serve(settings: Settings, stop: threading.Event | None = None, gateway: Gateway | None = None) -> int:
    """Run until SIGTERM / SIGINT (main thread) or ``stop``; -> the exit status."""
    gw = gateway or Gateway(settings)
    gw.start()
    grpc_server, health_servicer, grpc_port = build_server(gw)
    config = uvicorn.Config(create_app(gw), host=settings.http_host, port=settings.http_port, log_config=None,
                            timeout_graceful_shutdown=max(1, int(settings.shutdown_grace_s)), access_log=False)
    http = uvicorn.Server(config)
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda signum, _frame: stop.set())
    # uvicorn off the main thread does not install its own signal handlers: shutdown is ours
    web = threading.Thread(target=http.run, name="uvicorn", daemon=True)
    web.start()
    grpc_server.start()

    def mirror_readiness() -> None:
        serving = None
        while not stop.wait(0.5):
            ok = gw.ready()[0] and http.started
            if ok != serving:
                serving = ok
                status = health_pb2.HealthCheckResponse.SERVING if ok else health_pb2.HealthCheckResponse.NOT_SERVING
                for name in ("", SERVICE_NAME):
                    health_servicer.set(name, status)

    threading.Thread(target=mirror_readiness, daemon=True, name="readiness").start()
    log.info("gateway on http://%s:%d, Headset gRPC on %s:%d", settings.http_host, settings.http_port,
             settings.grpc_host, grpc_port)
    while not stop.wait(0.5):
        if not web.is_alive():
            log.error("the HTTP server stopped (port %d in use?)", settings.http_port)
            stop.set()
            break
    log.info("stopping: draining live sessions for up to %.0f s", settings.shutdown_grace_s)
    gw.draining.set()
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
    done = grpc_server.stop(grace=settings.shutdown_grace_s)
    http.should_exit = True
    web.join(settings.shutdown_grace_s + 5)
    done.wait(settings.shutdown_grace_s + 1)
    gw.stop()
    log.info("gateway stopped")
    return 0 if http.started else 1


def main() -> None:
    try:
        settings = Settings()
    except ValidationError as exc:
        print(f"egoavatar gateway: invalid configuration: {exc.errors()[0]['msg']}", file=sys.stderr)
        sys.exit(2)
    setup_logging(settings.log_level)
    sys.exit(serve(settings))


if __name__ == "__main__":
    main()
