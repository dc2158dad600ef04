"""A private redis-server on a free port for tests and benchmarks (egoavatar.pipeline.local_redis, kept importable here)."""

from __future__ import annotations

from egoavatar.pipeline.local_redis import RedisServer, redis_server
from egoavatar.pipeline.topology import free_port

__all__ = ["RedisServer", "free_port", "redis_server"]
