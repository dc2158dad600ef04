"""The gateway's Prometheus metrics (served on /metrics with the process defaults)."""

from __future__ import annotations

from prometheus_client import Counter, Gauge, Histogram

REQUESTS = Counter("egoavatar_gateway_requests_total", "HTTP requests", ["method", "route", "status"])
REQUEST_SECONDS = Histogram("egoavatar_gateway_request_seconds", "HTTP request time", ["route"],
                            buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30))
UPLOAD_BYTES = Counter("egoavatar_gateway_upload_bytes_total", "bytes received in uploads")
JOBS = Counter("egoavatar_gateway_jobs_total", "jobs by final state", ["state"])
JOBS_RUNNING = Gauge("egoavatar_gateway_jobs_running", "jobs being processed by this gateway")
JOB_SECONDS = Histogram("egoavatar_gateway_job_seconds", "upload accepted to job done", buckets=(1, 2, 5, 10, 20, 30, 60, 120, 300, 600))
LIVE_SESSIONS = Gauge("egoavatar_gateway_live_sessions", "open Headset streams")
LIVE_FRAMES = Counter("egoavatar_gateway_live_frames_total", "live frames by outcome", ["outcome"])
LIVE_LATENCY = Histogram("egoavatar_gateway_live_latency_seconds", "capture to result sent, live frames",
                         buckets=(0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1, 2))
RATE_LIMITED = Counter("egoavatar_gateway_rate_limited_total", "requests refused by the rate limit, by tenant "
                       "(a hash of its name: /metrics is public)", ["tenant_hash"])
AUTH_FAILURES = Counter("egoavatar_gateway_auth_failures_total", "failed authentications: missing or invalid token, "
                        "or refused for too many failures from the client's address", ["reason"])
REDIS_UNAVAILABLE = Counter("egoavatar_gateway_redis_unavailable_total", "REST requests answered 503 because Redis was away")
