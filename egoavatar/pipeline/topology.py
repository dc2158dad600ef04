"""The compose topology as local processes: same services, commands and environment as
docker-compose.yml, with the container-only settings (hostnames, fixed ports) replaced by local ones.
Used by `egoavatar stack up`, the end-to-end tests and the benchmarks; ``stack_process`` runs `egoavatar stack up`
itself as a child process (the tests' and the benchmarks' whole stack)."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from egoavatar.errors import InvalidInputError
from egoavatar.paths import REPO_ROOT
from egoavatar.pipeline.healthcheck import check

INFRA = {"redis", "prometheus", "grafana"}
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}")


def interpolate(value: str, env: dict[str, str]) -> str:
    """Compose-style ${VAR}, ${VAR:-default} and $$ interpolation."""
    value = value.replace("$$", "\0")
    value = _VAR.sub(lambda m: env.get(m.group(1)) or (m.group(2) or ""), value)
    return value.replace("\0", "$")


def load_compose(path: Path | None = None) -> dict:
    path = path or REPO_ROOT / "docker-compose.yml"
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise InvalidInputError(f"cannot read {path}: {exc}") from None
    if not isinstance(data, dict) or "services" not in data:
        raise InvalidInputError(f"{path} has no services")
    return data


def free_port(taken: set[int] | frozenset[int] = frozenset()) -> int:
    """A loopback port nothing listens on now and not in ``taken`` (ports handed out but not yet bound: the
    kernel may offer a port again as soon as the probe closes it, before its new owner has bound it)."""
    for _ in range(100):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in taken:
            return port
    raise RuntimeError("no free loopback port")


def distinct_ports(n: int) -> list[int]:
    """``n`` different free loopback ports (for services that will bind them later)."""
    taken: set[int] = set()
    for _ in range(n):
        taken.add(free_port(taken))
    return sorted(taken)


@dataclass
class Proc:
    service: str
    index: int
    popen: subprocess.Popen
    grpc_port: int
    env: dict[str, str]
    started: float = field(default_factory=time.time)


class LocalStack:
    """Run the compose services (all but infrastructure) as child processes."""

    def __init__(self, redis_url: str, replicas: dict[str, int] | None = None, env: dict[str, str] | None = None,
                 compose: Path | None = None, log_dir: Path | None = None, services: list[str] | None = None):
        self.compose = load_compose(compose)
        self.redis_url, self.replicas = redis_url, replicas or {}
        self.extra_env = env or {}
        self.log_dir = log_dir
        self.procs: list[Proc] = []
        self.names = [n for n in self.compose["services"] if n not in INFRA and (services is None or n in services)]
        # the gateway's own ports come in through the environment: no stage may be handed one of them
        self.taken = {int(v) for k, v in self.extra_env.items()
                      if k in ("EGOAVATAR_HTTP_PORT", "EGOAVATAR_HEADSET_PORT") and str(v).isdigit()}

    def _service_env(self, name: str) -> dict[str, str]:
        spec = self.compose["services"][name]
        base = dict(os.environ)
        env = {k: interpolate(str(v), base) for k, v in (spec.get("environment") or {}).items()}
        env.update({"EGOAVATAR_REDIS_URL": self.redis_url, "EGOAVATAR_GRPC_HOST": "127.0.0.1",
                    "EGOAVATAR_METRICS_PORT": "0", "EGOAVATAR_HEALTH_SOCKET": "", "PYTHONUNBUFFERED": "1"})
        env.update(self.extra_env)
        return {**base, **env}

    def start(self, name: str, index: int | None = None) -> Proc:
        spec = self.compose["services"][name]
        cmd = [interpolate(str(c), os.environ) for c in spec["command"]]
        if cmd[0] == "python":
            cmd[0] = sys.executable
        elif cmd[0] == "egoavatar-service":  # the console script, run by this interpreter
            cmd[:1] = [sys.executable, "-m", "services"]
        env = self._service_env(name)
        port = free_port(self.taken)
        self.taken.add(port)
        if "EGOAVATAR_GRPC_PORT" in env or name != "gateway":
            env["EGOAVATAR_GRPC_PORT"] = str(port)
        index = index if index is not None else sum(p.service == name for p in self.procs)
        out = subprocess.DEVNULL
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            out = open(self.log_dir / f"{name}-{index}.log", "ab")  # noqa: SIM115 - lives as long as the process
        p = subprocess.Popen(cmd, cwd=REPO_ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        proc = Proc(name, index, p, port, env)
        self.procs.append(proc)
        return proc

    def up(self, timeout_s: float = 120.0) -> None:
        for name in self.names:
            for i in range(self.replicas.get(name, 1)):
                self.start(name, i)
        self.wait_ready(timeout_s)

    def wait_ready(self, timeout_s: float = 120.0, procs: list[Proc] | None = None) -> None:
        deadline = time.monotonic() + timeout_s
        for p in procs or self.procs:
            if p.service == "gateway":
                continue
            while not check("127.0.0.1", p.grpc_port, timeout=1.0):
                if p.popen.poll() is not None:
                    raise RuntimeError(f"{p.service}-{p.index} exited with {p.popen.returncode}; its log ends:\n"
                                       f"{self.log_tail(p)}")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{p.service}-{p.index} not ready after {timeout_s:.0f} s")
                time.sleep(0.2)

    def log_tail(self, proc: Proc, lines: int = 15) -> str:
        """The last lines of a service's log (what to show when it exited), or '' without a log folder."""
        if self.log_dir is None:
            return ""
        try:
            text = (self.log_dir / f"{proc.service}-{proc.index}.log").read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def kill(self, proc: Proc, sig: int = signal.SIGKILL) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.popen.pid, sig)
        proc.popen.wait(10)
        self.procs.remove(proc)

    def down(self, grace_s: float = 10.0) -> None:
        for p in self.procs:
            if p.popen.poll() is None:
                os.killpg(p.popen.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in self.procs:
            try:
                p.popen.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.popen.pid, signal.SIGKILL)
                p.popen.wait(5)
        self.procs.clear()

    def __enter__(self) -> LocalStack:
        return self

    def __exit__(self, *exc) -> None:
        self.down()


@dataclass
class StackProcess:
    proc: subprocess.Popen  # `egoavatar stack up`
    url: str  # http://127.0.0.1:P
    grpc_target: str  # 127.0.0.1:G
    redis_url: str  # with the password when the caller gave the Redis; else host and port only
    logs: Path  # the services' logs, stack.err (the command's stderr)


@contextlib.contextmanager
def stack_process(logs: Path, tokens: dict[str, str], passthrough: bool = False, redis_url: str | None = None,
                  replicas: str = "", env: dict[str, str] | None = None, timeout_s: float = 300.0) -> Iterator[StackProcess]:
    """Run ``egoavatar stack up`` (its own redis-server unless ``redis_url``) until it prints the gateway line;
    SIGTERM on exit (and SIGKILL if it has not stopped after a minute)."""
    logs.mkdir(parents=True, exist_ok=True)
    port = free_port()
    grpc_port = free_port({port})
    cmd = [sys.executable, "-m", "egoavatar.cli.stack", "up", "--port", str(port), "--grpc-port", str(grpc_port),
           "--log-dir", str(logs), "--timeout", str(timeout_s)]
    cmd += [a for tenant, token in tokens.items() for a in ("--token", f"{tenant}:{token}")]
    cmd += ["--passthrough"] * passthrough + ["--redis-url", redis_url] * bool(redis_url) + ["--replicas", replicas] * bool(replicas)
    err = (logs / "stack.err").open("w+")
    proc = subprocess.Popen(cmd, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=err, text=True,
                            env={**os.environ, **(env or {})})
    try:
        line = proc.stdout.readline()  # blocks until every service is ready, or the command gives up
        if line != f"gateway: http://127.0.0.1:{port}\n":
            proc.wait(30)
            err.seek(0)
            raise RuntimeError(f"egoavatar stack up did not start ({line!r}, exit {proc.returncode}): {err.read()[-3000:]}")
        err.seek(0)
        found = re.search(r"redis: (127\.0\.0\.1:\d+)", err.read())
        yield StackProcess(proc, f"http://127.0.0.1:{port}", f"127.0.0.1:{grpc_port}",
                           redis_url or f"redis://{found.group(1) if found else '?'}/0", logs)
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        err.close()
