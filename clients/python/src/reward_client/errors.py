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


class TlsError(Unavailable):
    """The TLS connection failed (code UNAVAILABLE, as gRPC reports it), and the message says why:
    the server's certificate is not signed by `root_certificates` or does not name the host, the
    server wants a client certificate or refuses this one, or the server does not speak TLS.
    Retrying cannot mend a configuration, so the client raises it at once."""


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


def _tls_hint(details: str, target: str, mutual: bool) -> str | None:
    """What a TLS client's UNAVAILABLE means when gRPC's details show a TLS failure, else None."""
    if "CERTIFICATE_VERIFY_FAILED" in details:
        reason = details.split("CERTIFICATE_VERIFY_FAILED", 1)[1].lstrip(": ").split(":", 1)[0]
        reason = f" ({reason.strip()})" if reason.strip() else ""
        return (
            f"TLS: the certificate of the server at {target} was not accepted{reason}: pass "
            "root_certificates= with the CA that signed it (gRPC's public roots are used without)"
        )
    if "Hostname Verification" in details or "Peer name" in details:
        return (
            f"TLS: the certificate of the server at {target} does not name that host: connect by "
            "a name or address it lists, or set the option grpc.ssl_target_name_override"
        )
    if "WRONG_VERSION_NUMBER" in details:
        return (
            f"TLS: the server at {target} does not speak TLS: connect in plaintext "
            "(host:port or http://, without tls=True)"
        )
    if "TSI_DATA_CORRUPTED" in details or "CERTIFICATE_REQUIRED" in details or "ALERT" in details:
        if mutual:
            return (
                f"TLS: the server at {target} refused this client certificate: it must be "
                "signed by the CA the server trusts (--tls-client-ca) and be valid now"
            )
        return (
            f"TLS: the server at {target} closed the connection after the handshake: it "
            "requires a client certificate (mutual TLS): pass client_certificate= and client_key="
        )
    if "handshake failed" in details.lower():
        return f"TLS: the handshake with the server at {target} failed"
    return None


def from_rpc_error(
    error: grpc.RpcError, rpc: str = "", tls: bool = False, mutual: bool = False, target: str = ""
) -> RewardError:
    """The typed error for a grpc.RpcError (sync or asyncio); unknown codes give a RewardError.

    `tls`, `mutual` (a client certificate is presented) and `target` describe the channel: a
    TLS channel's UNAVAILABLE that gRPC blames on TLS becomes a TlsError saying what to change,
    and a plaintext channel's closed socket says that the server may want TLS.
    """
    code = error.code() if callable(getattr(error, "code", None)) else grpc.StatusCode.UNKNOWN
    details = error.details() if callable(getattr(error, "details", None)) else str(error)
    details = details or ""
    if code == grpc.StatusCode.UNAVAILABLE:
        where = target or "the target"
        if tls:
            hint = _tls_hint(details, where, mutual)
            if hint is not None:
                return TlsError(f"{hint} (gRPC: {details})", code=code, rpc=rpc)
        elif "Socket closed" in details:
            details += (
                f" (if the server at {where} serves TLS, connect with tls=True or an https:// target)"
            )
    cls = _BY_CODE.get(code, RewardError)
    return cls(details, code=code, rpc=rpc)
