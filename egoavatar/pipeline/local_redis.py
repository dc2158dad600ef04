"""A private redis-server child process on a loopback port: what `egoavatar stack up`, the tests and the benchmarks run.

Durable like compose's Redis (``--appendonly yes --appendfsync everysec``, in a folder of its own) unless asked
not to be; restartable on the same port, password and folder, so that a Redis killed and restarted comes back
with what its append-only file kept (all but the last second of writes).
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import redis

from egoavatar.errors import InvalidInputError
from egoavatar.pipeline.topology import free_port


class RedisServer:
    """One redis-server process: ``start``, ``kill``, ``restart`` (same port and data), ``stop``; ``url`` for clients."""

    def __init__(self, password: str | None = None, durable: bool = True, port: int | None = None,
                 data_dir: Path | None = None):
        exe = shutil.which("redis-server")
        if exe is None:
            raise InvalidInputError("redis-server is not installed (apt-get install redis-server; `make system`)")
        self.exe, self.password, self.durable = exe, password, durable
        self.port = port or free_port()
        self._tmp = None if data_dir else tempfile.TemporaryDirectory(prefix="egoavatar-redis-")
        self.data_dir = Path(data_dir or self._tmp.name)
        self.proc: subprocess.Popen | None = None
        self.restarts = 0

    @property
    def url(self) -> str:
        auth = f":{self.password}@" if self.password else ""
        return f"redis://{auth}127.0.0.1:{self.port}/0"

    def args(self) -> list[str]:
        args = [self.exe, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.data_dir), "--save", ""]
        args += ["--appendonly", "yes", "--appendfsync", "everysec"] if self.durable else ["--appendonly", "no"]
        return args + (["--requirepass", self.password] if self.password else [])

    def start(self, timeout_s: float = 10.0) -> None:
        """Start the process and wait until it answers (and has loaded its append-only file)."""
        self.proc = subprocess.Popen(self.args(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        client = redis.Redis.from_url(self.url, socket_connect_timeout=1)
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                client.ping()  # LOADING (BusyLoadingError) until the AOF is read
                return
            except redis.ConnectionError:
                if self.proc.poll() is not None:
                    raise InvalidInputError(f"redis-server exited with {self.proc.returncode} "
                                            f"(port {self.port} in use?)") from None
                if time.monotonic() > deadline:
                    raise InvalidInputError(f"redis-server did not answer within {timeout_s:.0f} s") from None
                time.sleep(0.05)
            finally:
                client.close()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.alive():
            self.proc.send_signal(sig)
            self.proc.wait(10)

    def restart(self, timeout_s: float = 30.0) -> None:
        """Start again on the same port and folder (after a crash, or ``kill``)."""
        self.kill()
        self.restarts += 1
        deadline = time.monotonic() + timeout_s
        while True:  # the port can stay busy for a moment after a kill
            try:
                self.start(timeout_s=max(1.0, deadline - time.monotonic()))
                return
            except InvalidInputError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)

    def stop(self) -> None:
        if self.alive():
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self._tmp is not None:
            self._tmp.cleanup()


@contextlib.contextmanager
def redis_server(password: str | None = None, durable: bool = False) -> Iterator[str]:
    """A private redis-server for the duration of the block; yields its URL."""
    server = RedisServer(password, durable=durable)
    server.start()
    try:
        yield server.url
    finally:
        server.stop()
