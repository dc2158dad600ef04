"""The gateway's FastAPI app: /v1 routers, probes, metrics, the web page, and the domain-error mapping."""

from __future__ import annotations

import re
import time
from contextlib import asynccontextmanager
from pathlib import Path

import redis
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from fastapi.staticfiles import StaticFiles

from egoavatar.errors import EgoAvatarError
from services.gateway.api.main import api_router
from services.gateway.api.routes import health
from services.gateway.context import Gateway
from services.gateway.core.auth import retry_after
from services.gateway.core.config import Settings
from services.gateway.core.errors import RateLimitedError, status_of
from services.gateway.core.metrics import REDIS_UNAVAILABLE, REQUEST_SECONDS, REQUESTS

STATIC = Path(__file__).parent / "static"
REDIS_RETRY_S = 2


def _path_regex(template: str) -> re.Pattern:
    """An OpenAPI path template ('/v1/jobs/{job_id}') as a regex that matches its concrete paths."""
    return re.compile(re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(template)) + "$")


def create_app(gateway: Gateway | None = None, settings: Settings | None = None) -> FastAPI:
    """The app; without ``gateway`` it makes one from ``settings`` and owns its start and stop."""
    owned = gateway is None
    gw = gateway or Gateway(settings or Settings())

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        gw.start()
        yield
        if owned:
            gw.stop()

    app = FastAPI(title="egoavatar gateway", version="1", lifespan=lifespan,
                  description="Egocentric fisheye video → free-viewpoint full-body avatar. Every /v1 call needs "
                              "`Authorization: Bearer <token>`; the live Headset API is gRPC (egoavatar.v1.Headset).")
    app.state.gateway = gw
    app.include_router(health.router)
    app.include_router(api_router)
    app.mount("/", StaticFiles(directory=STATIC, html=True), name="web")

    @app.exception_handler(EgoAvatarError)
    async def domain_error(_request: Request, exc: EgoAvatarError) -> JSONResponse:
        http, _, code = status_of(exc)
        headers = {"WWW-Authenticate": "Bearer"} if http == 401 else {}
        if isinstance(exc, RateLimitedError):
            headers["Retry-After"] = str(retry_after(exc.retry_after_s))
        return JSONResponse({"detail": str(exc), "code": code}, status_code=http, headers=headers)

    @app.exception_handler(redis.ConnectionError)
    @app.exception_handler(redis.TimeoutError)
    async def redis_unavailable(_request: Request, exc: redis.RedisError) -> JSONResponse:
        """Redis away (restarting, loading its append-only file): 503 with a message, never a plain 500."""
        REDIS_UNAVAILABLE.inc()
        return JSONResponse({"detail": f"the job and session store (Redis) is unavailable ({type(exc).__name__}); "
                                       f"retry in {REDIS_RETRY_S} s", "code": "unavailable"},
                            status_code=503, headers={"Retry-After": str(REDIS_RETRY_S)})

    api_methods: list[tuple[re.Pattern, set[str]]] = []

    @app.middleware("http")
    async def options(request: Request, call_next):
        """OPTIONS on an API path: 204 with the methods its routes take (not the web page mount's GET, HEAD)."""
        if request.method == "OPTIONS" and request.url.path.startswith("/v1/"):
            if not api_methods:  # the API's paths and methods, as the OpenAPI schema states them
                api_methods.extend((_path_regex(path), {m.upper() for m in ops})
                                   for path, ops in app.openapi()["paths"].items())
            allowed = {m for regex, methods in api_methods if regex.match(request.url.path) for m in methods}
            if allowed:
                allowed |= {"OPTIONS"} | ({"HEAD"} if "GET" in allowed else set())
                return Response(status_code=204, headers={"Allow": ", ".join(sorted(allowed))})
        return await call_next(request)

    @app.middleware("http")
    async def count(request: Request, call_next):
        t = time.perf_counter()
        response = await call_next(request)
        route = getattr(request.scope.get("route"), "path", "other")
        REQUESTS.labels(request.method, route, str(response.status_code)).inc()
        REQUEST_SECONDS.labels(route).observe(time.perf_counter() - t)
        return response

    return app
