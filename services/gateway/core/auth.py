"""API tokens (one per tenant) and a token-bucket rate limit per token (per gateway process)."""

from __future__ import annotations

import hmac
import threading
import time

from services.gateway.core.errors import RateLimitedError, UnauthenticatedError
from services.gateway.core.metrics import RATE_LIMITED


class Auth:
    def __init__(self, token_tenants: dict[str, str], rate_per_s: float, burst: int):
        self._tokens = dict(token_tenants)
        self.rate, self.burst = rate_per_s, burst
        self._buckets: dict[str, tuple[float, float]] = {}  # token -> (tokens left, last refill)
        self._lock = threading.Lock()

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
        now = time.monotonic()
        with self._lock:
            level, last = self._buckets.get(token, (float(self.burst), now))
            level = min(float(self.burst), level + (now - last) * self.rate)
            if level < cost:
                self._buckets[token] = (level, now)
                wait = (cost - level) / self.rate if self.rate > 0 else 60.0
                RATE_LIMITED.labels(tenant).inc()
                raise RateLimitedError(f"rate limit of {self.rate:g} requests/s (burst {self.burst}) exceeded; "
                                       f"retry in {wait:.1f} s", wait)
            self._buckets[token] = (level - cost, now)

    def authenticate(self, token: str | None) -> str:
        tenant = self.tenant(token)
        self.limit(token or "", tenant)
        return tenant


def bearer(value: str | None) -> str | None:
    """The token of an 'Authorization: Bearer <token>' header value."""
    if not value:
        return None
    scheme, _, token = value.strip().partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None
