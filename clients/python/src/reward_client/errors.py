"""Typed errors: every failed call raises a RewardError carrying the gRPC code and the message.

A training loop needs to tell "my input is wrong" (fix the code) from "the server is busy" (back
off) and "the server is gone" (retry or fail over) without matching strings, so each status code
the server uses has its own class. Bad input caught on the client side (a float frame, a wrong
shape) raises InvalidArgument too, so callers handle one type whichever side noticed.
"""

from __future__ import annotations

import grpc


class RewardError(Exception):
    """A failed reward-server call; `code` is the grpc.StatusCode and `message` the server's text."""

    default_code: grpc.StatusCode = grpc.StatusCode.UNKNOWN

    def __init__(self, message: str, code: grpc.StatusCode | None = None, rpc: str = "") -> None:
        self.code: grpc.StatusCode = code if code is not None else self.default_code
        self.message = message
        self.rpc = rpc
        super().__init__(message)

    def __str__(self) -> str:
        where = f" ({self.rpc})" if self.rpc else ""
        return f"{self.code.name}{where}: {self.message}"


class InvalidArgument(RewardError, ValueError):
    """The request is wrong (INVALID_ARGUMENT); the message names the item and the problem."""

    default_code = grpc.StatusCode.INVALID_ARGUMENT


class NotFound(RewardError, LookupError):
    """Something the request names does not exist on the server (NOT_FOUND), e.g. a reward head."""

    default_code = grpc.StatusCode.NOT_FOUND


class ResourceExhausted(RewardError):
    """A tower's queue is full (RESOURCE_EXHAUSTED); back off before sending more."""

    default_code = grpc.StatusCode.RESOURCE_EXHAUSTED


class Unavailable(RewardError, ConnectionError):
    """No server could take the call (UNAVAILABLE), after the client's retries."""

    default_code = grpc.StatusCode.UNAVAILABLE


class DeadlineExceeded(RewardError, TimeoutError):
    """The call did not finish within the client's timeout (DEADLINE_EXCEEDED)."""

    default_code = grpc.StatusCode.DEADLINE_EXCEEDED


class Unimplemented(RewardError):
    """The server does not implement something the call needs (UNIMPLEMENTED)."""

    default_code = grpc.StatusCode.UNIMPLEMENTED


class NotSupportedByServer(Unimplemented):
    """The server is older than the RPC (it answers UNIMPLEMENTED, e.g. ScoreTrajectory on a
    server from before reward heads), or these stubs lack it."""


class Internal(RewardError):
    """The model failed on valid input (INTERNAL)."""

    default_code = grpc.StatusCode.INTERNAL


class Cancelled(RewardError):
    """The call was cancelled (CANCELLED)."""

    default_code = grpc.StatusCode.CANCELLED


class Unauthenticated(RewardError, PermissionError):
    """The server requires an API key and got none or a wrong one (UNAUTHENTICATED)."""

    default_code = grpc.StatusCode.UNAUTHENTICATED


_BY_CODE: dict[grpc.StatusCode, type[RewardError]] = {
    cls.default_code: cls
    for cls in (
        InvalidArgument,
        NotFound,
        ResourceExhausted,
        Unavailable,
        DeadlineExceeded,
        Unimplemented,
        Internal,
        Cancelled,
        Unauthenticated,
    )
}


def from_rpc_error(error: grpc.RpcError, rpc: str = "") -> RewardError:
    """The typed error for a grpc.RpcError (sync or asyncio); unknown codes give a RewardError."""
    code = error.code() if callable(getattr(error, "code", None)) else grpc.StatusCode.UNKNOWN
    details = error.details() if callable(getattr(error, "details", None)) else str(error)
    cls = _BY_CODE.get(code, RewardError)
    return cls(details or "", code=code, rpc=rpc)
