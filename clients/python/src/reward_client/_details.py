"""What a refusal says a program can act on: the google.rpc details of a failed call.

The server puts a serialized `google.rpc.Status` in every error's `grpc-status-details-bin`
trailer (the standard gRPC rich error model). Its details say, in fields rather than prose:
- `google.rpc.ErrorInfo`: `reason`, a stable UPPER_SNAKE string (QUEUE_FULL, TOO_MANY_TEXTS,
  UNKNOWN_HEAD, ...), its `domain` ("reward-server") and `metadata` (e.g. "limit", "flag",
  "tenant", "tower", "field");
- `google.rpc.RetryInfo`: how long to wait before retrying (RESOURCE_EXHAUSTED);
- `google.rpc.BadRequest`: which request fields are wrong, e.g. "images[3]" (INVALID_ARGUMENT);
- `google.rpc.QuotaFailure`: whose quota ran out, e.g. "tenant:team-a".

The reason is an opaque string: a new reason from a newer server is passed on as it is, never
refused. A status without details (an older server, a proxy, gRPC's own failures) gives
`ErrorDetails()`: reason None and empty fields.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from google.protobuf.message import DecodeError
from google.rpc import error_details_pb2, status_pb2
from grpc_status import rpc_status

DETAILS_TRAILER = "grpc-status-details-bin"
"""The trailing metadata key of the serialized google.rpc.Status."""


@dataclass(frozen=True)
class ErrorDetails:
    """The google.rpc details of one failed call, as plain values (empty when it had none)."""

    reason: str | None = None
    """ErrorInfo.reason: why, as a stable UPPER_SNAKE string; None without an ErrorInfo."""
    domain: str | None = None
    """ErrorInfo.domain: who gave the reason ("reward-server"); None without an ErrorInfo."""
    metadata: dict[str, str] = field(default_factory=dict)
    """ErrorInfo.metadata: the facts behind the reason, e.g. {"limit": "16", "flag": "..."}."""
    retry_delay: float | None = None
    """RetryInfo.retry_delay in seconds: wait at least this long before retrying."""
    field_violations: list[tuple[str, str]] = field(default_factory=list)
    """BadRequest.field_violations as (field, description), e.g. ("images[3]", "...")."""
    quota_violations: list[tuple[str, str]] = field(default_factory=list)
    """QuotaFailure.violations as (subject, description), e.g. ("tenant:team-a", "...")."""

    @classmethod
    def from_status(cls, status: Any) -> ErrorDetails:
        """The details of a google.rpc.Status message; details of unknown types are skipped,
        and of each known type the first counts."""
        info = _unpack(status, error_details_pb2.ErrorInfo)
        retry = _unpack(status, error_details_pb2.RetryInfo)
        bad = _unpack(status, error_details_pb2.BadRequest)
        quota = _unpack(status, error_details_pb2.QuotaFailure)
        delay = None
        if retry is not None and retry.HasField("retry_delay"):
            duration = retry.retry_delay
            delay = max(duration.seconds + duration.nanos / 1e9, 0.0)
        return cls(
            reason=(info.reason or None) if info is not None else None,
            domain=(info.domain or None) if info is not None else None,
            metadata=dict(info.metadata) if info is not None else {},
            retry_delay=delay,
            field_violations=[(v.field, v.description) for v in bad.field_violations]
            if bad is not None
            else [],
            quota_violations=[(v.subject, v.description) for v in quota.violations]
            if quota is not None
            else [],
        )

    @classmethod
    def from_bytes(cls, data: bytes) -> ErrorDetails:
        """The details of a serialized google.rpc.Status (the trailer's value); bytes that are
        no Status give no details."""
        try:
            status = status_pb2.Status.FromString(bytes(data))
        except DecodeError:
            return cls()
        return cls.from_status(status)

    @classmethod
    def from_call(cls, call: Any) -> ErrorDetails:
        """The details of a failed call: a grpc.RpcError of the blocking API (a grpc.Call) or a
        grpc.aio.AioRpcError, whose code, message and trailing metadata are all at hand.

        grpcio-status's `rpc_status.from_call` reads the trailer; it refuses a Status whose code
        or message differ from the call's (a proxy that rewrote the message), whose details
        still describe this failure, so those are read from the trailer as they are. A call
        without the trailer, or with one that is no Status, gives no details.
        """
        if not callable(getattr(call, "trailing_metadata", None)):
            return cls()
        try:
            status = rpc_status.from_call(call)
        except ValueError:
            return cls.from_bytes(_trailer(call.trailing_metadata()))
        except DecodeError:
            return cls()
        return cls() if status is None else cls.from_status(status)


def _trailer(metadata: Any) -> bytes:
    """The value of the details trailer in trailing metadata (b"" when absent)."""
    for key, value in metadata or ():
        if key == DETAILS_TRAILER and isinstance(value, (bytes, bytearray)):
            return bytes(value)
    return b""


def _unpack(status: Any, message_type: Any) -> Any:
    """The first detail of `message_type` in `status.details`, unpacked, or None."""
    for detail in status.details:
        if detail.Is(message_type.DESCRIPTOR):
            message = message_type()
            try:
                if detail.Unpack(message):
                    return message
            except DecodeError:
                continue
    return None
