#!/usr/bin/env python3
"""Container health check: exits 0 when the server's grpc.health.v1 service reports SERVING.

Docker's HEALTHCHECK runs a command inside the container, and the server has no health
subcommand, so this asks its standard gRPC health service, like Kubernetes' grpc probes do. It
needs only grpcio and grpcio-health-checking (installed in the runtime image).

    reward-healthcheck [TARGET] [--service NAME] [--timeout SECONDS]
"""

from __future__ import annotations

import argparse
import sys

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def status(target: str, service: str = "", timeout: float = 2.0) -> str:
    """The serving status name of `service` ("" is the whole server), or the gRPC error code's."""
    with grpc.insecure_channel(target) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        try:
            response = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout)
        except grpc.RpcError as e:
            return e.code().name
    return health_pb2.HealthCheckResponse.ServingStatus.Name(response.status)


def main(argv: list[str] | None = None) -> int:
    """Prints the status; exit code 0 when SERVING, 1 otherwise."""
    parser = argparse.ArgumentParser(description="gRPC health check of reward-server")
    parser.add_argument("target", nargs="?", default="127.0.0.1:50051")
    parser.add_argument("--service", default="", help='service name ("" = the whole server)')
    parser.add_argument("--timeout", type=float, default=2.0)
    args = parser.parse_args(argv)
    result = status(args.target, args.service, args.timeout)
    print(result)
    return 0 if result == "SERVING" else 1


if __name__ == "__main__":
    sys.exit(main())
