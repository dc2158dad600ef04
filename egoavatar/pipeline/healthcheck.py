"""`python -m egoavatar.pipeline.healthcheck --port P`: exit 0 if the gRPC health service says SERVING."""

from __future__ import annotations

import argparse
import sys

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def check(host: str, port: int, service: str = "", timeout: float = 3.0) -> bool:
    with grpc.insecure_channel(f"{host}:{port}") as ch:
        try:
            resp = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout)
        except grpc.RpcError:
            return False
    return resp.status == health_pb2.HealthCheckResponse.SERVING


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--service", default="")
    a = ap.parse_args()
    sys.exit(0 if check(a.host, a.port, a.service) else 1)


if __name__ == "__main__":
    main()
