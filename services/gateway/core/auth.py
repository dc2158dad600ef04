"""API tokens (one per tenant), a token-bucket rate limit per token, and a limit on failed authentications per
client address (per gateway process)."""

from __future__ import annotations

import hashlib
import hmac
import math
import threading
import time

from services.gateway.core.errors import RateLimitedError, UnauthenticatedError
from services.gateway.core.metrics import AUTH_FAILURES, RATE_LIMITED


def tenant_label(tenant: str) -> str:
    """A tenant as a metric label on the public /metrics: a short hash, not the name."""
    return hashlib.sha256(tenant.encode()).hexdigest()[:10]


class _Buckets:
    """Token buckets by key: ``burst`` at most, refilled at ``rate`` per second; bounded in number."""

    def __init__(self, rate: float, burst: float, max_keys: int = 50_000):
        self.rate, self.burst, self.max_keys = rate, float(burst), max_keys
        self._levels: dict[str, tuple[float, float]] = {}  # key -> (level, last refill)
        self._lock = threading.Lock()

    def _level(self, key: str, now: float) -> float:
        level, last = self._levels.get(key, (self.burst, now))
        return min(self.burst, level + (now - last) * self.rate)

    def wait(self, key: str, cost: float = 1.0) -> float:
        """Seconds until ``cost`` is available (0: now), without spending it."""
        with self._lock:
            level = self._level(key, time.monotonic())
        return 0.0 if level >= cost else ((cost - level) / self.rate if self.rate > 0 else 60.0)

    def spend(self, key: str, cost: float = 1.0) -> float:
        """Spend ``cost`` if available -> 0, else -> the seconds to wait (nothing spent)."""
        now = time.monotonic()
        with self._lock:
            level = self._level(key, now)
            if level < cost:
                self._levels[key] = (level, now)
                return (cost - level) / self.rate if self.rate > 0 else 60.0
            if len(self._levels) >= self.max_keys:  # forget the full buckets (they start full anyway)
                self._levels = {k: v for k, v in self._levels.items() if self._level(k, now) < self.burst}
            self._levels[key] = (level - cost, now)
            return 0.0


def retry_after(wait_s: float) -> int:
    """Whole seconds for Retry-After (and the message that goes with it): at least 1."""
    return max(1, math.ceil(wait_s))


class Auth:
    def __init__(self, token_tenants: dict[str, str], rate_per_s: float, burst: int, fail_burst: int = 20,
                 fail_per_s: float = 0.2):
        self._tokens = dict(token_tenants)
        self.rate, self.burst = rate_per_s, burst
        self.fail_burst = fail_burst
        self._requests = _Buckets(rate_per_s, burst)
        self._failures = _Buckets(fail_per_s, fail_burst)

    def tenant(self, token: str | None) -> str:
        """The tenant of a token (constant-time comparison against every configured token)."""
        if not token:
            raise UnauthenticatedError("missing API token: send 'Authorization: Bearer <token>'")
        found = None
        for known, tenant in self._tokens.items():
            if hmac.compare_digest(known.encode(), token.encode()):
                found = tenant
        if found is None:
            raise UnauthenticatedError("invalid API token")
        return found

    def limit(self, token: str, tenant: str, cost: float = 1.0) -> None:
        """Spend ``cost`` from the token's bucket or raise RateLimitedError with the wait."""
        wait = self._requests.spend(token, cost)
        if wait:
            RATE_LIMITED.labels(tenant_label(tenant)).inc()
            raise RateLimitedError(f"rate limit of {self.rate:g} requests/s (burst {self.burst}) exceeded; "
                                   f"retry in {retry_after(wait)} s", wait)

    def authenticate(self, token: str | None, client: str = "") -> str:
        """The token's tenant; a client address with ``fail_burst`` failed authentications is refused (429) until its
        failure budget refills, whatever token it sends, so that tokens cannot be guessed at speed."""
        wait = self._failures.wait(client)
        if wait:
            AUTH_FAILURES.labels("blocked").inc()
            raise RateLimitedError(f"too many failed authentications from this address ({self.fail_burst}); "
                                   f"retry in {retry_after(wait)} s", wait)
        try:
            tenant = self.tenant(token)
        except UnauthenticatedError:
            AUTH_FAILURES.labels("missing" if not token else "invalid").inc()
            self._failures.spend(client)
            raise
        self.limit(token or "", tenant)
        return tenant


def bearer(value: str | None) -> str | None:
    """The token of an 'Authorization: Bearer <token>' header value."""
    if not value:
        return None
    scheme, _, token = value.strip().partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


def peer_host(peer: str) -> str:
    """The host of a gRPC peer string ('ipv4:127.0.0.1:5000', 'ipv6:[::1]:5000') -> '127.0.0.1', '::1'."""
    kind, _, rest = peer.partition(":")
    if kind == "ipv6":
        return rest.rsplit(":", 1)[0].strip("[]")
    return rest.rsplit(":", 1)[0] if kind == "ipv4" else peer
