"""Gateways for tests and benchmarks (kept under tests/: no production module imports it).

``local_gateway``: the gateway in-process over model-free (pass-through) stage workers: real ports
(uvicorn and the gRPC server in threads), a private password-protected redis-server, and the four
stages as worker threads. ``stack_process`` (egoavatar.pipeline.topology, re-exported): ``egoavatar stack up``
itself as a child process (every service a process, the real stages unless ``passthrough``).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx

from egoavatar.paths import REPO_ROOT
from egoavatar.pipeline.local_redis import redis_server
from egoavatar.pipeline.messages import STAGE_ORDER, STAGE_TYPES
from egoavatar.pipeline.stage import PassThrough
from egoavatar.pipeline.topology import StackProcess, free_port, stack_process
from egoavatar.pipeline.transport import STATEFUL, RedisBus
from egoavatar.pipeline.worker import StageWorker, WorkerConfig
from services.gateway.context import Gateway
from services.gateway.core.config import Settings
from services.gateway.server import serve

__all__ = ["GatewayProcess", "LocalGateway", "StackProcess", "local_gateway", "pass_through_workers", "stack_process",
           "start_gateway", "wait_ready"]
TOKENS = {"tenantA": "tokA-test-0001", "tenantB": "tokB-test-0002"}


@dataclass
class LocalGateway:
    url: str  # http://127.0.0.1:P
    grpc_target: str  # 127.0.0.1:G
    redis_url: str
    gateway: Gateway
    tokens: dict[str, str]


@contextlib.contextmanager
def pass_through_workers(redis_url: str, work_s: float = 0.0) -> Iterator[list[StageWorker]]:
    cfg = WorkerConfig(block_ms=20, lease_ms=1000, claim_idle_ms=1000)
    workers = [StageWorker(PassThrough(n, *STAGE_TYPES[n], stateful=n in STATEFUL, work_s=work_s),
                           RedisBus.from_url(redis_url), cfg) for n in STAGE_ORDER]
    threads = [threading.Thread(target=w.run, daemon=True, name=f"stage-{w.stage.name}") for w in workers]
    for t in threads:
        t.start()
    try:
        yield workers
    finally:
        for w in workers:
            w.stop.set()
        for t in threads:
            t.join(5)


@contextlib.contextmanager
def local_gateway(data_dir: Path, tokens: dict[str, str] | None = None, stages: bool = True, work_s: float = 0.0,
                  **settings) -> Iterator[LocalGateway]:
    tokens = tokens or TOKENS
    with contextlib.ExitStack() as stack:
        redis_url = stack.enter_context(redis_server(secrets.token_hex(12)))
        if stages:
            stack.enter_context(pass_through_workers(redis_url, work_s))
        http_port = free_port()
        s = Settings(environment="development", tokens=",".join(f"{k}:{v}" for k, v in tokens.items()),
                     redis_url=redis_url, data_dir=data_dir, http_port=http_port, headset_port=free_port({http_port}),
                     **settings)
        gw = Gateway(s)
        stop = threading.Event()
        thread = threading.Thread(target=serve, args=(s, stop, gw), daemon=True, name="gateway")
        thread.start()
        url = f"http://127.0.0.1:{s.http_port}"
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or not thread.is_alive():
                raise RuntimeError("the in-process gateway did not become ready")
            time.sleep(0.1)
        try:
            yield LocalGateway(url, f"127.0.0.1:{s.headset_port}", redis_url, gw, tokens)
        finally:
            stop.set()
            thread.join(30)


@dataclass
class GatewayProcess:
    proc: subprocess.Popen  # `python -m services.gateway.server`
    url: str
    grpc_target: str
    log: Path


def start_gateway(redis_url: str, data_dir: Path, tokens: dict[str, str], log: Path, env: dict[str, str] | None = None,
                  http_port: int | None = None, headset_port: int | None = None) -> GatewayProcess:
    """One gateway process (a replica: the same Redis and job folder as its peers), not waited for."""
    http_port = http_port or free_port({headset_port} if headset_port else frozenset())
    headset_port = headset_port or free_port({http_port})
    genv = {**os.environ, "EGOAVATAR_ENVIRONMENT": "development", "EGOAVATAR_REDIS_URL": redis_url,
            "EGOAVATAR_TOKENS": ",".join(f"{k}:{v}" for k, v in tokens.items()), "EGOAVATAR_DATA_DIR": str(data_dir),
            "EGOAVATAR_HTTP_PORT": str(http_port), "EGOAVATAR_HEADSET_PORT": str(headset_port),
            "PYTHONUNBUFFERED": "1", **(env or {})}
    out = log.open("ab")
    proc = subprocess.Popen([sys.executable, "-m", "services.gateway.server"], cwd=REPO_ROOT, env=genv, stdout=out,
                            stderr=subprocess.STDOUT)
    out.close()
    return GatewayProcess(proc, f"http://127.0.0.1:{http_port}", f"127.0.0.1:{headset_port}", log)


def wait_ready(gw: GatewayProcess, timeout_s: float = 120.0) -> float:
    """Wait for /readyz 200; -> the seconds it took."""
    t0 = time.monotonic()
    while True:
        try:
            if httpx.get(f"{gw.url}/readyz", timeout=2).status_code == 200:
                return time.monotonic() - t0
        except httpx.HTTPError:
            pass
        if gw.proc.poll() is not None:
            raise RuntimeError(f"the gateway exited with {gw.proc.returncode}: {gw.log.read_text()[-3000:]}")
        if time.monotonic() - t0 > timeout_s:
            raise RuntimeError(f"the gateway was not ready after {timeout_s:.0f} s: {gw.log.read_text()[-3000:]}")
        time.sleep(0.1)
