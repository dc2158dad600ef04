"""The gateway's state, shared by the REST app and the gRPC Headset service of one process."""

from __future__ import annotations

import logging
import threading
import time

import redis

from egoavatar.errors import InvalidInputError
from egoavatar.paths import avatars_dir
from egoavatar.pipeline.transport import RedisBus
from services.gateway.artifacts import Characters
from services.gateway.core.auth import Auth
from services.gateway.core.config import Settings
from services.gateway.core.errors import UnavailableError
from services.gateway.jobs import JobRunner, JobStore
from services.gateway.media import remove_tree
from services.gateway.sessions import SessionRegistry

log = logging.getLogger("egoavatar.gateway")


class Gateway:
    def __init__(self, settings: Settings):
        s = self.settings = settings
        self.redis = redis.Redis.from_url(s.redis_url, socket_timeout=10, socket_connect_timeout=5, health_check_interval=10)
        self.bus = RedisBus(self.redis, partitions=s.partitions)
        self.auth = Auth(s.token_tenants, s.rate_per_s, s.rate_burst, s.auth_fail_burst, s.auth_fail_per_s)
        self.store = JobStore(self.redis, s.job_ttl_s)
        self.sessions = SessionRegistry(self.redis)
        self.runner = JobRunner(self.store, self.bus, s.data_dir, s.job_workers, s.job_inflight, s.job_result_timeout_s,
                                s.jpeg_quality, lease_ms=s.job_lease_ms, max_attempts=s.job_max_attempts)
        self.characters = Characters()
        self.draining = threading.Event()
        self.warm = threading.Event()
        self.warm_error = ""  # why the warm-up failed
        self._stopped = threading.Event()
        self._started = False

    def start(self) -> None:
        if self._started:
            return
        self._started = True
        self.settings.data_dir.mkdir(parents=True, exist_ok=True)
        if not self.settings.tokens:
            log.warning("EGOAVATAR_TOKENS is empty: development placeholder token %r is accepted", "changethis")
        threading.Thread(target=self._warm_up, daemon=True, name="warm-up").start()
        threading.Thread(target=self._sweep, daemon=True, name="sweeper").start()
        self.runner.start()

    def _warm_up(self) -> None:
        """Load the warm-up avatars' characters before the first request. A failure keeps the gateway not ready
        (/readyz 503, gRPC health NOT_SERVING) with the reason."""
        t = time.monotonic()
        try:
            for avatar in self.settings.warmup_avatars:
                self.characters.get(avatar)
        except Exception as exc:
            self.warm_error = f"{type(exc).__name__}: {exc}"
            log.exception("warm-up failed: not ready (%s)", self.warm_error)
            return
        self.warm.set()
        log.info("warm-up done in %.1f s", time.monotonic() - t)

    def _sweep(self) -> None:
        """Remove the files of jobs whose records expired."""
        while not self._stopped.wait(600):
            try:
                for d in self.settings.data_dir.iterdir():
                    if d.is_dir() and time.time() - d.stat().st_mtime > 3600 and self.store.load(d.name) is None:
                        remove_tree(d)
            except (OSError, redis.RedisError):
                log.exception("sweeping job files failed")

    def stop(self) -> None:
        self.draining.set()
        self._stopped.set()
        self.runner.stop()

    # ------------------------------------------------------------------ checks
    def ready(self) -> tuple[bool, dict[str, str]]:
        warm = "ok" if self.warm.is_set() else (f"failed: {self.warm_error}" if self.warm_error else "starting")
        checks = {"redis": "ok", "warm": warm,
                  "accepting": "no (shutting down)" if self.draining.is_set() else "ok"}
        try:
            self.redis.ping()
        except redis.RedisError as exc:
            checks["redis"] = f"unreachable: {type(exc).__name__}"
        return all(v == "ok" for v in checks.values()), checks

    def check_available(self) -> None:
        if self.draining.is_set():
            raise UnavailableError("the gateway is shutting down; retry on another replica")

    def avatars(self) -> list[str]:
        root = avatars_dir()
        return sorted(d.name for d in root.iterdir() if (d / "manifest.json").is_file()) if root.is_dir() else []

    def check_avatar(self, name: str) -> None:
        known = self.avatars()
        if name not in known:
            raise InvalidInputError(f"unknown avatar {name!r}; known: {', '.join(known) or 'none'}")
