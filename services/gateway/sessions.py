"""Live headset sessions' records in Redis (visible to every gateway replica, scoped by tenant) and their viewers'
orbit cameras; the Headset service (headset.py) writes them, the REST and WebSocket routes read them."""

from __future__ import annotations

import time
from typing import Any

import redis

from egoavatar.errors import NotFoundError
from services.gateway.views import Orbit


class SessionRegistry:
    """Live sessions in Redis (``ea:gw:session:<id>``, per-tenant index), and each session's viewer camera."""

    def __init__(self, r: redis.Redis, prefix: str = "ea:gw", ttl_s: int = 3600):
        self.r, self.prefix, self.ttl = r, prefix, ttl_s

    def _key(self, sid: str) -> str:
        return f"{self.prefix}:session:{sid}"

    def _index(self, tenant: str) -> str:
        return f"{self.prefix}:sessions:{tenant}"

    def open(self, sid: str, tenant: str, avatar: str, views: list[str], flow: str) -> None:
        now = time.time()
        pipe = self.r.pipeline()
        pipe.hset(self._key(sid), mapping={"id": sid, "tenant": tenant, "avatar": avatar, "views": ",".join(views),
                                           "flow": flow, "state": "live", "started": now, "frames_in": 0,
                                           "frames_out": 0, "dropped": 0, "latency_p50_ms": 0})
        pipe.expire(self._key(sid), self.ttl)
        pipe.zadd(self._index(tenant), {sid: now})
        pipe.expire(self._index(tenant), self.ttl)
        pipe.execute()

    def update(self, sid: str, **values: Any) -> None:
        pipe = self.r.pipeline()
        pipe.hset(self._key(sid), mapping={k: str(v) for k, v in values.items()})
        pipe.expire(self._key(sid), self.ttl)
        pipe.execute()

    def close(self, sid: str, tenant: str, **values: Any) -> None:
        pipe = self.r.pipeline()
        pipe.hset(self._key(sid), mapping={"state": "closed", "ended": time.time(), **values})
        pipe.expire(self._key(sid), 300)
        pipe.zrem(self._index(tenant), sid)
        pipe.delete(f"{self.prefix}:viewer:{sid}")
        pipe.execute()

    def get(self, tenant: str, sid: str) -> dict[str, str]:
        raw = self.r.hgetall(self._key(sid)) if len(sid) <= 64 else {}
        d = {k.decode(): v.decode() for k, v in raw.items()}
        if not d or d.get("tenant") != tenant:
            raise NotFoundError(f"session {sid!r} not found")
        return d

    def list(self, tenant: str) -> list[dict[str, str]]:
        ids = [i.decode() for i in self.r.zrevrange(self._index(tenant), 0, 99)]
        out = []
        for sid in ids:
            try:
                out.append(self.get(tenant, sid))
            except NotFoundError:
                self.r.zrem(self._index(tenant), sid)
        return out

    def set_viewer(self, sid: str, orbit: Orbit) -> None:
        self.r.set(f"{self.prefix}:viewer:{sid}", f"{orbit.azimuth},{orbit.elevation},{orbit.distance}", ex=120)

    def viewer(self, sid: str) -> Orbit | None:
        raw = self.r.get(f"{self.prefix}:viewer:{sid}")
        if not raw:
            return None
        az, el, dist = (float(x) for x in raw.decode().split(","))
        return Orbit(az, el, dist)
