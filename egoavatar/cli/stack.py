"""`egoavatar stack up`: the docker-compose topology as local child processes (no Docker needed).

Its own password-protected redis-server on a free port (unless --redis-url), the stage services and
the gateway with the compose file's commands and environment (egoavatar.pipeline.topology), crashed
services restarted; prints exactly ``gateway: http://127.0.0.1:P`` on stdout once everything is ready
(details on stderr) and stops it all on SIGINT / SIGTERM.
"""

from __future__ import annotations

import contextlib
import secrets
import shutil
import signal
import socket
import subprocess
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
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@contextlib.contextmanager
def redis_process(password: str) -> Iterator[str]:
    """A private redis-server on a free loopback port with ``requirepass``; yields its URL."""
    import redis

    from egoavatar.pipeline.topology import free_port

    exe = shutil.which("redis-server")
    if exe is None:
        raise InvalidInputError("redis-server is not installed (apt-get install redis-server) and no --redis-url given")
    port = free_port()
    with tempfile.TemporaryDirectory(prefix="egoavatar-redis-") as tmp:
        proc = subprocess.Popen([exe, "--port", str(port), "--bind", "127.0.0.1", "--requirepass", password, "--save", "",
                                 "--appendonly", "no", "--dir", tmp], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        url = f"redis://:{password}@127.0.0.1:{port}/0"
        client = redis.Redis.from_url(url)
        try:
            for _ in range(200):
                try:
                    client.ping()
                    break
                except redis.ConnectionError:
                    if proc.poll() is not None:
                        raise InvalidInputError(f"redis-server exited with {proc.returncode}") from None
                    time.sleep(0.05)
            yield url
        finally:
            proc.terminate()
            proc.wait(10)


def wait_gateway(url: str, proc, timeout_s: float) -> None:
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.popen.poll() is not None:
            raise InvalidInputError(f"the gateway exited with {proc.popen.returncode} (see its log)")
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
    from egoavatar.pipeline.topology import LocalStack, load_compose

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
        url = redis_url or resources.enter_context(redis_process(secrets.token_urlsafe(18)))
        stack = resources.enter_context(LocalStack(url, replicas=reps, env=env, log_dir=log_dir))
        console.print(f"logs: {log_dir}; jobs: {data_dir}; redis: {url.split('@')[-1]}")
        base = f"http://127.0.0.1:{port}"
        try:
            stack.up(timeout_s=timeout)
            wait_gateway(base, next(p for p in stack.procs if p.service == "gateway"), timeout)
        except (RuntimeError, TimeoutError, InvalidInputError) as exc:
            raise InvalidInputError(f"{exc}; logs in {log_dir}") from None
        console.print(f"headset gRPC: 127.0.0.1:{grpc_port}; tokens: {spec}" + ("; stages in pass-through" if passthrough else ""))
        print(f"gateway: {base}", flush=True)
        while not stop.wait(1.0):
            for p in list(stack.procs):
                if p.popen.poll() is not None:
                    console.print(f"{p.service}-{p.index} exited with {p.popen.returncode}; restarting")
                    stack.procs.remove(p)
                    stack.start(p.service, p.index)
        console.print("stopping")
    sys.exit(0)


if __name__ == "__main__":  # pragma: no cover
    app()
