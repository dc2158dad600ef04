"""`egoavatar stack up`: the docker-compose topology as local child processes (no Docker needed).

Its own password-protected, durable redis-server on a free port (unless --redis-url; AOF everysec like
compose's), the stage services and the gateway with the compose file's commands and environment
(egoavatar.pipeline.topology), crashed services and a crashed Redis restarted (the same port, password and
append-only file); prints exactly ``gateway: http://127.0.0.1:P`` on stdout once everything is ready
(details on stderr) and stops it all on SIGINT / SIGTERM.
"""

from __future__ import annotations

import contextlib
import secrets
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import typer

from egoavatar.cli.common import console, handle_errors
from egoavatar.errors import InvalidInputError
from egoavatar.pipeline.local_redis import RedisServer, redis_server
from egoavatar.pipeline.topology import LocalStack, load_compose

REDIS_RESTART_S = 1.0  # before restarting a crashed Redis (the first time)
app = typer.Typer(help="Run the service topology as local processes.", no_args_is_help=True)


def parse_replicas(spec: str, services: list[str]) -> dict[str, int]:
    """"render=2,pose=1" -> {"render": 2, "pose": 1}."""
    out: dict[str, int] = {}
    for item in (s.strip() for s in spec.split(",")):
        if not item:
            continue
        name, sep, n = item.partition("=")
        if not sep or name not in services or not n.isdigit() or not 1 <= int(n) <= 32:
            raise InvalidInputError(f"--replicas entry {item!r}: use SERVICE=N (1..32) with SERVICE in {', '.join(services)}")
        if name == "gateway" and int(n) != 1:
            raise InvalidInputError("the gateway listens on fixed ports: --replicas gateway=1 only")
        out[name] = int(n)
    return out


def _port_free(port: int) -> bool:
    """Whether a server can listen on the port; SO_REUSEADDR as uvicorn and gRPC do, so that the TIME_WAIT
    connections a stack that just stopped leaves behind do not count as "in use"."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@contextlib.contextmanager
def redis_process(password: str) -> Iterator[str]:
    """A private, durable redis-server on a free loopback port with ``requirepass``; yields its URL."""
    with redis_server(password, durable=True) as url:
        yield url


def wait_gateway(url: str, stack: LocalStack, timeout_s: float) -> None:
    import httpx

    proc = next(p for p in stack.procs if p.service == "gateway")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.popen.poll() is not None:
            raise InvalidInputError(f"the gateway exited with {proc.popen.returncode}; its log ends:\n{stack.log_tail(proc)}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise InvalidInputError(f"the gateway was not ready after {timeout_s:.0f} s")


@app.callback()
def _stack() -> None:
    """Local process topology (the docker-compose.yml services, without Docker)."""


@app.command()
@handle_errors
def up(
    port: Annotated[int, typer.Option(help="Gateway HTTP port (REST, WebSocket, web page).")] = 8000,
    grpc_port: Annotated[int, typer.Option(help="Gateway Headset gRPC port.")] = 50051,
    redis_url: Annotated[str | None, typer.Option(help="Use this Redis instead of starting one.")] = None,
    token: Annotated[list[str] | None, typer.Option(help="API token, tenant:token (repeatable); one is generated if none.")] = None,
    replicas: Annotated[str, typer.Option(help="Replicas per service, e.g. render=2,pose=1.")] = "",
    passthrough: Annotated[bool, typer.Option(help="Model-free stages (forward frames; grey renders).")] = False,
    log_dir: Annotated[Path | None, typer.Option(help="Service logs (default: a new temporary folder).")] = None,
    data_dir: Annotated[Path | None, typer.Option(help="Job files (default: a new temporary folder).")] = None,
    timeout: Annotated[float, typer.Option(help="Seconds to wait for every service to be ready.")] = 180.0,
) -> None:
    """Start redis, the stage services and the gateway; print the gateway URL; stop on SIGINT/SIGTERM."""
    compose = load_compose()
    names = [n for n in compose["services"] if n not in ("redis", "prometheus", "grafana")]
    reps = parse_replicas(replicas, names)
    for p, what in ((port, "--port"), (grpc_port, "--grpc-port")):
        if not _port_free(p):
            raise InvalidInputError(f"{what} {p} is in use")
    tokens = token or [f"default:{secrets.token_urlsafe(18)}"]
    spec = ",".join(t if ":" in t else f"default:{t}" for t in tokens)  # the gateway validates them
    log_dir = log_dir or Path(tempfile.mkdtemp(prefix="egoavatar-stack-logs-"))
    data_dir = data_dir or Path(tempfile.mkdtemp(prefix="egoavatar-stack-jobs-"))
    env = {"EGOAVATAR_ENVIRONMENT": "development", "EGOAVATAR_TOKENS": spec, "EGOAVATAR_HTTP_HOST": "127.0.0.1",
           "EGOAVATAR_HTTP_PORT": str(port), "EGOAVATAR_HEADSET_PORT": str(grpc_port), "EGOAVATAR_DATA_DIR": str(data_dir)}
    if passthrough:
        env["EGOAVATAR_PASSTHROUGH"] = "1"
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with contextlib.ExitStack() as resources:
        own_redis = None
        if redis_url is None:
            own_redis = RedisServer(secrets.token_urlsafe(18), durable=True)
            own_redis.start()
            resources.callback(own_redis.stop)
        url = redis_url or own_redis.url
        stack = resources.enter_context(LocalStack(url, replicas=reps, env=env, log_dir=log_dir))
        console.print(f"logs: {log_dir}; jobs: {data_dir}; redis: {url.split('@')[-1]}")
        base = f"http://127.0.0.1:{port}"
        try:
            stack.up(timeout_s=timeout)
            wait_gateway(base, stack, timeout)
        except (RuntimeError, TimeoutError, InvalidInputError) as exc:
            raise InvalidInputError(f"{exc}; logs in {log_dir}") from None
        console.print(f"headset gRPC: 127.0.0.1:{grpc_port}; tokens: {spec}" + ("; stages in pass-through" if passthrough else ""))
        print(f"gateway: {base}", flush=True)
        redis_delay, redis_died = REDIS_RESTART_S, 0.0
        while not stop.wait(0.5):
            if own_redis is not None and not own_redis.alive():
                now = time.monotonic()
                # a crash loop backs off (1 s, 2 s, ... 10 s); a crash after a quiet minute restarts after 1 s
                redis_delay = REDIS_RESTART_S if now - redis_died > 60 else min(2 * redis_delay, 10.0)
                redis_died = now
                console.print(f"redis exited with {own_redis.proc.returncode}; restarting it from its append-only "
                              f"file in {redis_delay:g} s")
                if stop.wait(redis_delay):
                    break
                try:
                    own_redis.restart()
                except InvalidInputError as exc:
                    console.print(f"redis did not restart ({exc}); retrying")
            for p in list(stack.procs):
                if p.popen.poll() is not None:
                    console.print(f"{p.service}-{p.index} exited with {p.popen.returncode}; restarting")
                    stack.procs.remove(p)
                    stack.start(p.service, p.index)
        console.print("stopping")
    sys.exit(0)


if __name__ == "__main__":  # pragma: no cover
    app()
