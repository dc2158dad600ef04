"""Readiness is true only after a warm-up that worked (issue #20), and replicas sharing a network namespace
take ports that do not collide."""

from __future__ import annotations

import logging
import socket
import threading
import time
import urllib.request

import pytest
import redis
from fastapi.testclient import TestClient
from redis_server import redis_server
from test_pipeline_real import _Records

from egoavatar.cli.stack import _port_free
from egoavatar.errors import InternalError
from egoavatar.pipeline.healthcheck import check, check_target
from egoavatar.pipeline.topology import free_port
from services.gateway.context import Gateway
from services.gateway.core.config import Settings
from services.gateway.main import create_app
from services.stage import ServiceSettings, bind_first_free, candidate_ports, serve


def _wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def test_a_stage_whose_warm_up_failed_never_serves_nor_consumes(tmp_path):
    log, rec = logging.getLogger("egoavatar.service"), _Records()
    log.addHandler(rec)
    sock = tmp_path / "health.sock"
    try:
        with redis_server() as url:
            port, stop = free_port(), threading.Event()
            s = ServiceSettings(stage="pose", redis_url=url, grpc_port=port, health_socket=str(sock),
                                warmup="no-such-avatar", block_ms=50)
            t = threading.Thread(target=serve, args=(s, stop), daemon=True)
            t.start()
            try:
                _wait(lambda: any("warm-up failed" in r.getMessage() for r in rec.records), 120, "the warm-up failure")
                failure = next(r for r in rec.records if "warm-up failed" in r.getMessage())
                assert failure.levelno == logging.ERROR and "no-such-avatar" in failure.getMessage()
                for _ in range(8):  # the readiness loop ticks every 0.5 s: it never turns SERVING
                    assert not check("127.0.0.1", port, timeout=1.0) and not check_target(f"unix:{sock}", timeout=1.0)
                    time.sleep(0.25)
                groups = redis.Redis.from_url(url).keys("ea:in:pose*")
                assert not groups, f"the failed replica joined its stream: {groups}"  # frames go to the healthy ones
                assert t.is_alive()  # up (for its logs and probes), not a crash loop
            finally:
                stop.set()
                t.join(30)
    finally:
        log.removeHandler(rec)


def test_the_gateway_is_not_ready_after_a_failed_warm_up(tmp_path):
    with redis_server() as url:
        for warmup, ready in (("no-such-avatar", False), ("s1", True)):
            s = Settings(environment="development", redis_url=url, data_dir=tmp_path / warmup, warmup=warmup)
            gw = Gateway(s)
            with TestClient(create_app(gw)) as c:
                _wait(lambda gw=gw: gw.warm.is_set() or gw.warm_error, 120, "the gateway's warm-up")
                r = c.get("/readyz")
                assert (r.status_code == 200) is ready, r.json()
                if not ready:
                    assert r.json()["checks"]["warm"].startswith("failed: ") and "no-such-avatar" in r.json()["checks"]["warm"]
                    assert gw.ready()[0] is False
            gw.stop()


def _free_run(n: int) -> int:
    """A first port of ``n`` consecutive free ports on 127.0.0.1."""
    for _ in range(50):
        first = free_port()
        if first + n < 65536 and all(_port_free(p) for p in range(first, first + n)):
            return first
    raise RuntimeError("no run of free ports")


def test_port_settings():
    assert candidate_ports(50064) == [50064] and candidate_ports("50064-50066") == [50064, 50065, 50066]
    for bad in ("x", "5-1", "0-3", "70000"):
        with pytest.raises(ValueError):
            candidate_ports(bad)
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    p = taken.getsockname()[1]

    def bind(port):
        with socket.socket() as s:
            s.bind(("127.0.0.1", port))
        return True

    with pytest.raises(InternalError, match="no free port"):
        bind_first_free(p, bind)
    taken.close()


def test_replicas_in_one_network_namespace_take_distinct_ports(tmp_path):
    """Two replicas with the same settings (as `--scale` makes them on the host's network): each binds the first
    free gRPC and metrics port of its range, and each container's healthcheck socket answers for that replica."""
    grpc0, metrics0 = _free_run(4), _free_run(4)
    with redis_server() as url:
        stops, threads = [], []
        for i in range(2):
            stop = threading.Event()
            s = ServiceSettings(stage="render", redis_url=url, passthrough=True, warmup="", block_ms=50,
                                grpc_port=f"{grpc0}-{grpc0 + 3}", metrics_port=f"{metrics0}-{metrics0 + 3}",
                                health_socket=str(tmp_path / f"r{i}.sock"))
            t = threading.Thread(target=serve, args=(s, stop), daemon=True)
            t.start()
            stops.append(stop)
            threads.append(t)
            _wait(lambda i=i: check_target(f"unix:{tmp_path}/r{i}.sock", timeout=0.5), 60, f"replica {i}")
        try:
            assert check("127.0.0.1", grpc0) and check("127.0.0.1", grpc0 + 1)
            for p in (metrics0, metrics0 + 1):
                with urllib.request.urlopen(f"http://127.0.0.1:{p}/metrics", timeout=5) as r:
                    assert b"egoavatar_" in r.read()
            stops[0].set()
            threads[0].join(30)
            assert not check("127.0.0.1", grpc0) and check("127.0.0.1", grpc0 + 1)  # its port was its own
            assert check_target(f"unix:{tmp_path}/r1.sock")
        finally:
            for s in stops:
                s.set()
            for t in threads:
                t.join(30)


def test_stack_up_shows_why_the_gateway_exited(tmp_path):
    """A gateway that exits during `egoavatar stack up` (here: a token too short for its settings) makes stack up
    fail with the end of the gateway's log, so a failure on a machine one cannot log in to (CI) says why."""
    import subprocess
    import sys

    from egoavatar.paths import REPO_ROOT
    from egoavatar.pipeline.topology import distinct_ports

    port, grpc_port = distinct_ports(2)
    proc = subprocess.run([sys.executable, "-m", "egoavatar.cli.stack", "up", "--passthrough", "--token", "tenantA:ab",
                           "--port", str(port), "--grpc-port", str(grpc_port), "--log-dir", str(tmp_path),
                           "--timeout", "120"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "the gateway exited with 2; its log ends" in proc.stderr and "invalid configuration" in proc.stderr
    assert (tmp_path / "gateway-0.log").exists()
