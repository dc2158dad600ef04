"""The gateway's one Settings object, from EGOAVATAR_* environment variables.

Outside ``environment=development`` it refuses unsafe defaults: no API tokens, placeholder or
short tokens, and a Redis URL without a (non-placeholder) password.
"""

from __future__ import annotations

import re
import tempfile
from functools import cached_property
from pathlib import Path
from typing import Literal
from urllib.parse import urlsplit

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

PLACEHOLDERS = {"changethis", "change-me", "changeme", "secret", "password", "token"}
DEV_TOKENS = "dev:changethis"
# tokens travel in a WebSocket subprotocol from browsers, so they must be RFC 7230 tokens
_TOKEN = re.compile(r"^[A-Za-z0-9._~-]{4,256}$")
_TENANT = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def parse_tokens(spec: str) -> dict[str, str]:
    """"tenantA:tokA,tenantB:tokB" -> {token: tenant}; raises ValueError with the offending entry."""
    out: dict[str, str] = {}
    for item in (s.strip() for s in spec.split(",")):
        if not item:
            continue
        tenant, sep, token = item.partition(":")
        if not sep or not _TENANT.match(tenant) or not _TOKEN.match(token):
            raise ValueError(f"EGOAVATAR_TOKENS entry {tenant or item!r}... must be tenant:token with tenant [A-Za-z0-9_-] "
                             "and a token of 4-256 characters [A-Za-z0-9._~-]")
        if token in out:
            raise ValueError(f"EGOAVATAR_TOKENS: tenants {out[token]!r} and {tenant!r} share a token")
        out[token] = tenant
    return out


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="EGOAVATAR_", extra="ignore")

    environment: Literal["development", "production"] = "production"
    tokens: str = ""  # "tenantA:tokA,tenantB:tokB": one API token per tenant
    redis_url: str = "redis://127.0.0.1:6379/0"
    partitions: int = 8  # must match the stage services
    http_host: str = "127.0.0.1"
    http_port: int = 8000
    grpc_host: str = "127.0.0.1"
    headset_port: int = 50051  # the Headset gRPC API (and its gRPC health service)
    data_dir: Path = Path(tempfile.gettempdir()) / "egoavatar-jobs"
    log_level: str = "INFO"
    warmup: str = "s1"  # avatars whose characters are loaded before the gateway says ready ("": none)

    # uploads
    max_upload_mb: float = 512.0
    upload_read_timeout_s: float = 30.0  # an upload that sends nothing for this long is answered 408
    max_duration_s: float = 600.0
    max_width: int = 2048
    max_height: int = 2048
    max_fps: float = 60.0
    codecs: str = "h264,hevc,mpeg4,vp8,vp9,av1,mjpeg"
    max_views: int = 6
    max_view_pixels: int = 1920 * 1080

    # jobs
    job_workers: int = 2  # jobs run at once per gateway; the rest wait queued
    # frames submitted and not yet returned, per job (backpressure); well above what the ik stage's windowed
    # MotionPrior reads ahead of a frame (23), or that stage would wait for frames the gateway holds back
    job_inflight: int = Field(48, ge=32)
    job_result_timeout_s: float = 60.0  # no result for this long fails the job
    job_ttl_s: int = 86400
    job_lease_ms: int = 10_000  # a job whose gateway died is adopted by another runner this long after
    job_max_attempts: int = 3  # adoptions of one job (its runners kept dying) before it fails
    jpeg_quality: int = 90

    # live sessions
    live_max_sessions: int = 32
    live_max_inflight: int = Field(2, ge=1)  # frames in the pipeline per session; newer frames are dropped beyond it
    live_inflight_total: int = Field(3, ge=1)  # ... and all LIVE sessions of this gateway together, shared equally
    lossless_max_inflight: int = Field(4, ge=1)  # LOSSLESS sessions: frames in the pipeline before the gateway stops reading
    live_target_latency_s: float = 0.5  # LIVE: results later than this shrink the session's in-flight window
    live_drain_s: float = 3.0  # after the client half-closes, wait this long for in-flight results
    live_result_timeout_s: float = 3.0  # LIVE: a frame without a result this long is answered as dropped (lost)
    live_max_frame_mb: float = 8.0
    clock_skew_s: float = 2.0  # client capture times further off than this are replaced by the arrival time

    # rate limit, per token (token bucket)
    rate_per_s: float = 20.0
    rate_burst: int = 100
    # failed authentications per client address (token bucket): after auth_fail_burst failures the address gets 429
    auth_fail_burst: int = 20
    auth_fail_per_s: float = 0.2

    shutdown_grace_s: float = 5.0

    @model_validator(mode="after")
    def _refuse_unsafe_defaults(self) -> Settings:
        parse_tokens(self.tokens)  # format errors in every environment
        if self.environment == "development":
            return self
        problems = []
        tokens = parse_tokens(self.tokens)
        if not tokens:
            problems.append("EGOAVATAR_TOKENS is empty: configure one API token per tenant (tenant:token,...)")
        for token, tenant in tokens.items():
            if token.lower() in PLACEHOLDERS or len(token) < 16:
                problems.append(f"the token of tenant {tenant!r} is a placeholder or shorter than 16 characters")
        password = urlsplit(self.redis_url).password
        if not password or password.lower() in PLACEHOLDERS:
            problems.append("EGOAVATAR_REDIS_URL has no password or a placeholder one (set REDIS_PASSWORD)")
        if problems:
            raise ValueError(f"unsafe configuration for environment={self.environment}: " + "; ".join(problems)
                             + " (EGOAVATAR_ENVIRONMENT=development allows them)")
        return self

    @property
    def warmup_avatars(self) -> list[str]:
        return [a.strip() for a in self.warmup.split(",") if a.strip()]

    @cached_property
    def token_tenants(self) -> dict[str, str]:
        """{token: tenant}; development without tokens gets the single placeholder tenant ``dev``."""
        tokens = parse_tokens(self.tokens)
        if not tokens and self.environment == "development":
            tokens = parse_tokens(DEV_TOKENS)
        return tokens

    @property
    def codec_set(self) -> set[str]:
        return {c.strip() for c in self.codecs.split(",") if c.strip()}

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * 1024 * 1024)
