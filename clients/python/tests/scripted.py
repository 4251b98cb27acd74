"""A scripted reward.v1.RewardService on loopback, for what the real server cannot be made to do
on demand: refuse the first N calls with a given google.rpc.Status, or refuse with details that
an older server (none) or a proxy (a rewritten message) would send.

It is a real gRPC server (grpcio, the shipped stubs) and its refusals are real serialized
google.rpc.Status trailers built with the googleapis protos, so the client's parsing, retries
and headers are tested over the wire, not against a mock of the client's internals. Every call's
arrival time and request metadata are recorded.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent import futures
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import grpc
from google.protobuf import duration_pb2
from google.rpc import code_pb2, error_details_pb2, status_pb2
from grpc_status import rpc_status

from reward_client._proto import reward_pb2 as pb
from reward_client._proto import reward_pb2_grpc as pb_grpc


def rich_status(
    code: int,
    message: str,
    reason: str | None = None,
    metadata: dict[str, str] | None = None,
    retry_delay: float | None = None,
    field_violations: Sequence[tuple[str, str]] = (),
    quota_violations: Sequence[tuple[str, str]] = (),
    extra: Sequence[Any] = (),
) -> Any:
    """A google.rpc.Status (code from google.rpc.Code) with the details the server's contract
    names: ErrorInfo (domain "reward-server"), RetryInfo, BadRequest, QuotaFailure, and any
    `extra` messages packed after them."""
    status = status_pb2.Status(code=code, message=message)
    if reason is not None:
        info = error_details_pb2.ErrorInfo(
            reason=reason, domain="reward-server", metadata=metadata or {}
        )
        status.details.add().Pack(info)
    if retry_delay is not None:
        delay = duration_pb2.Duration()
        delay.FromNanoseconds(round(retry_delay * 1e9))
        status.details.add().Pack(error_details_pb2.RetryInfo(retry_delay=delay))
    if field_violations:
        bad = error_details_pb2.BadRequest()
        for name, description in field_violations:
            bad.field_violations.add(field=name, description=description)
        status.details.add().Pack(bad)
    if quota_violations:
        quota = error_details_pb2.QuotaFailure()
        for subject, description in quota_violations:
            quota.violations.add(subject=subject, description=description)
        status.details.add().Pack(quota)
    for message_ in extra:
        status.details.add().Pack(message_)
    return status


RESOURCE_EXHAUSTED = code_pb2.RESOURCE_EXHAUSTED
INVALID_ARGUMENT = code_pb2.INVALID_ARGUMENT
UNAVAILABLE = code_pb2.UNAVAILABLE
NOT_FOUND = code_pb2.NOT_FOUND


Refusal = Callable[[grpc.ServicerContext], None]
"""What the server does instead of answering: aborts the call's context."""


def with_status(status: Any) -> Refusal:
    """Aborts with `status` (a google.rpc.Status) in the grpc-status-details-bin trailer."""

    def refuse(context: grpc.ServicerContext) -> None:
        context.abort_with_status(rpc_status.to_status(status))

    return refuse


def with_rewritten_message(status: Any, message: str) -> Refusal:
    """Aborts with `status`'s code and details but another grpc-message, as a proxy that
    rewrites messages would (grpcio-status refuses such a pair; the details still count)."""

    def refuse(context: grpc.ServicerContext) -> None:
        context.abort_with_status(rpc_status.to_status(status)._replace(details=message))

    return refuse


def without_details(code: grpc.StatusCode, message: str) -> Refusal:
    """Aborts with a plain status, no details: what a server older than the contract sends."""

    def refuse(context: grpc.ServicerContext) -> None:
        context.abort(code, message)

    return refuse


@dataclass
class Seen:
    """One call that reached the server."""

    rpc: str
    at: float
    """time.monotonic() on arrival."""
    metadata: dict[str, str]
    """The request's metadata (the client's headers)."""


@dataclass
class Script:
    """The refusals to give, in order, before answering; and every call seen."""

    refusals: list[Refusal] = field(default_factory=list)
    seen: list[Seen] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def arrive(self, rpc: str, context: grpc.ServicerContext) -> Refusal | None:
        """Records a call; the refusal it gets, if any is left."""
        metadata = {key: str(value) for key, value in context.invocation_metadata()}
        with self.lock:
            self.seen.append(Seen(rpc, time.monotonic(), metadata))
            return self.refusals.pop(0) if self.refusals else None

    def gaps(self) -> list[float]:
        """Seconds between consecutive arrivals."""
        times = [s.at for s in self.seen]
        return [b - a for a, b in itertools.pairwise(times)]


class _Servicer(pb_grpc.RewardServiceServicer):
    def __init__(self, script: Script) -> None:
        self.script = script

    def Info(self, request: Any, context: grpc.ServicerContext) -> Any:
        refusal = self.script.arrive("Info", context)
        if refusal is not None:
            refusal(context)
        return pb.InfoResponse(embedding_dim=32, server_version="scripted")

    def Similarity(self, request: Any, context: grpc.ServicerContext) -> Any:
        refusal = self.script.arrive("Similarity", context)
        if refusal is not None:
            refusal(context)
        n = len(request.images)
        return pb.SimilarityResponse(similarities=[0.25] * n, rewards=[-0.75] * n)


@contextmanager
def scripted_server(*refusals: Refusal) -> Iterator[tuple[str, Script]]:
    """A RewardService on 127.0.0.1 that gives `refusals` to the first calls, then answers
    Info (embedding_dim 32) and Similarity (0.25 for every image); yields its address and the
    script (with what it saw)."""
    script = Script(list(refusals))
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    pb_grpc.add_RewardServiceServicer_to_server(_Servicer(script), server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        yield f"127.0.0.1:{port}", script
    finally:
        server.stop(None)
