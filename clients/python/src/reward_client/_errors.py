"""Typed errors: every failed call raises a RewardError carrying the gRPC code, the message and
what the server's google.rpc details say.

A training loop needs to tell "my input is wrong" (fix the code) from "the server is busy" (back
off) and "the server is gone" (retry or fail over) without matching strings, so each status code
the server uses has its own class, and each error carries the refusal's details as fields:
`reason` (a stable UPPER_SNAKE string such as QUEUE_FULL or TOO_MANY_TEXTS), `metadata`,
`retry_delay` and `field_violations` (see `_details`). Bad input caught on the client side (a
float frame, a wrong shape) raises InvalidArgument too, so callers handle one type whichever
side noticed; such errors, like those of a server without details, have reason None.
"""

from __future__ import annotations

import grpc

from ._details import ErrorDetails


class RewardError(Exception):
    """A failed reward-server call: `code` is the grpc.StatusCode, `message` the server's text
    and `rpc` the call's name; the rest is read from the status's google.rpc details only
    (None or empty when it has none: an older server, or an error raised by the client):

    - `reason`: ErrorInfo.reason, a stable UPPER_SNAKE string (e.g. "QUEUE_FULL"); compare it
      as a string, a newer server may add reasons;
    - `domain`: ErrorInfo.domain ("reward-server");
    - `metadata`: ErrorInfo.metadata, dict[str, str], e.g. {"limit": "16", "flag": "--max-texts"};
    - `retry_delay`: RetryInfo.retry_delay in seconds (float), when the server says when to retry;
    - `field_violations`: BadRequest's [(field, description)], e.g. [("texts", "...")];
    - `quota_violations`: QuotaFailure's [(subject, description)], e.g. [("tenant:a", "...")].
    """

    default_code: grpc.StatusCode = grpc.StatusCode.UNKNOWN

    def __init__(
        self,
        message: str,
        code: grpc.StatusCode | None = None,
        rpc: str = "",
        details: ErrorDetails | None = None,
    ) -> None:
        self.code: grpc.StatusCode = code if code is not None else self.default_code
        self.message = message
        self.rpc = rpc
        details = details if details is not None else ErrorDetails()
        self.details = details
        """Everything the status's google.rpc details say, as one ErrorDetails."""
        self.reason: str | None = details.reason
        self.domain: str | None = details.domain
        self.metadata: dict[str, str] = dict(details.metadata)
        self.retry_delay: float | None = details.retry_delay
        self.field_violations: list[tuple[str, str]] = list(details.field_violations)
        self.quota_violations: list[tuple[str, str]] = list(details.quota_violations)
        super().__init__(message)

    def __str__(self) -> str:
        reason = f" {self.reason}" if self.reason else ""
        where = f" ({self.rpc})" if self.rpc else ""
        return f"{self.code.name}{reason}{where}: {self.message}"


class InvalidArgument(RewardError, ValueError):
    """The request is wrong (INVALID_ARGUMENT); the message names the item and the problem."""

    default_code = grpc.StatusCode.INVALID_ARGUMENT


class MessageTooLarge(InvalidArgument):
    """A message over a size limit (code INVALID_ARGUMENT, never retried): a request over the
    client's `max_message_bytes` (checked before sending), a request the server refused as over
    its `--max-message-bytes`, or a response over the client's `max_message_bytes`.

    `size` and `limit` are the bytes of the message and of the limit (None where they are not
    known; the server's come from its details' metadata "size" and "limit"), `side` is
    "client" or "server" (whose limit it is) and `direction` "request" or "response". The
    message says what to change: send fewer or smaller frames per call, or raise
    `max_message_bytes=` and the server's `--max-message-bytes`. Unlike ResourceExhausted
    ("full now") it is no reason to back off and retry: the same call fails the same way again.
    """

    def __init__(
        self,
        message: str,
        code: grpc.StatusCode | None = None,
        rpc: str = "",
        details: ErrorDetails | None = None,
        size: int | None = None,
        limit: int | None = None,
        side: str = "client",
        direction: str = "request",
    ) -> None:
        super().__init__(message, code=code, rpc=rpc, details=details)
        self.size = size
        """The message's size in bytes (serialized, uncompressed), if known."""
        self.limit = limit
        """The limit it is over, in bytes, if known."""
        self.side = side
        """Whose limit: "client" (`max_message_bytes`) or "server" (`--max-message-bytes`)."""
        self.direction = direction
        """Which message: "request" or "response"."""


FEWER_FRAMES = (
    "send fewer or smaller frames per call (split the batch, downscale frames towards the "
    "model's info().image_size, or send PNG/JPEG bytes)"
)
"""How to make a request smaller, for MessageTooLarge's messages."""


def request_too_large(rpc: str, size: int, limit: int) -> MessageTooLarge:
    """The MessageTooLarge of a request of `size` bytes over the client's `max_message_bytes`
    of `limit`, raised before anything is sent."""
    return MessageTooLarge(
        f"the {rpc} request is {size} bytes, over this client's max_message_bytes of {limit}: "
        f"{FEWER_FRAMES}, or raise the limit: max_message_bytes= on the client and "
        "--max-message-bytes on the server (both default to 64 MiB)",
        rpc=rpc,
        size=size,
        limit=limit,
    )


MESSAGE_TOO_LARGE = "MESSAGE_TOO_LARGE"
"""The reason of the server's refusal of a request over its --max-message-bytes."""

_SERVER_TOO_LARGE = ("decoded message length too large", "Error decompressing: size limit")
"""tonic's texts for a request over the server's limit, from servers without details."""


def _metadata_int(details: ErrorDetails, key: str) -> int | None:
    """The integer value of `key` in the details' metadata, or None."""
    value = details.metadata.get(key, "")
    return int(value) if value.isascii() and value.isdigit() else None


def _too_large(
    code: grpc.StatusCode,
    message: str,
    rpc: str,
    details: ErrorDetails,
    client_limit: int | None = None,
) -> MessageTooLarge | None:
    """The MessageTooLarge that a failed call shows, else None.

    The server's refusal has the reason MESSAGE_TOO_LARGE, with the request's "size" and the
    "limit" in its metadata (a server without details answers INVALID_ARGUMENT, or
    RESOURCE_EXHAUSTED before it rewrote tonic's codes, with tonic's "decoded message length
    too large" or "Error decompressing: size limit", or a text naming --max-message-bytes:
    still a MessageTooLarge, of unknown size and limit). gRPC's own client limits answer
    RESOURCE_EXHAUSTED "Sent (Received, Decompressed) message larger than max"; their limit
    is `client_limit`, the client's max_message_bytes.
    """
    if code not in (grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.RESOURCE_EXHAUSTED):
        return None
    if details.reason == MESSAGE_TOO_LARGE or (
        details.reason is None
        and (
            any(text in message for text in _SERVER_TOO_LARGE)
            or (code == grpc.StatusCode.INVALID_ARGUMENT and "--max-message-bytes" in message)
        )
    ):
        size, limit = _metadata_int(details, "size"), _metadata_int(details, "limit")
        what = f"the {rpc or 'request'} request" + (f" of {size} bytes" if size is not None else "")
        over = "its --max-message-bytes" + (f" of {limit}" if limit is not None else "")
        return MessageTooLarge(
            f"the server refused {what} as over {over} (uncompressed): {FEWER_FRAMES}, or "
            "start the server with a larger --max-message-bytes (and raise this client's "
            f"max_message_bytes= to match) (server: {message})",
            code=grpc.StatusCode.INVALID_ARGUMENT,
            rpc=rpc,
            details=details,
            size=size,
            limit=limit,
            side="server",
        )
    if code == grpc.StatusCode.RESOURCE_EXHAUSTED and "message larger than max" in message:
        over = f" of {client_limit}" if client_limit is not None else ""
        if "Sent message larger" in message:
            return MessageTooLarge(
                f"the {rpc or 'request'} request is over this client's "
                f"max_message_bytes{over}: {FEWER_FRAMES}, or raise max_message_bytes= (and "
                f"the server's --max-message-bytes) (gRPC: {message})",
                code=grpc.StatusCode.INVALID_ARGUMENT,
                rpc=rpc,
                details=details,
                limit=client_limit,
            )
        return MessageTooLarge(
            f"the {rpc or 'call'} response is over this client's max_message_bytes{over}: "
            "ask for less per call (fewer images or texts), or raise max_message_bytes= "
            f"(gRPC: {message})",
            code=grpc.StatusCode.INVALID_ARGUMENT,
            rpc=rpc,
            details=details,
            limit=client_limit,
            direction="response",
        )
    return None


class NotFound(RewardError, LookupError):
    """Something the request names does not exist on the server (NOT_FOUND), e.g. a reward head."""

    default_code = grpc.StatusCode.NOT_FOUND


class ResourceExhausted(RewardError):
    """The server is full now (RESOURCE_EXHAUSTED): a tower's queue, its limit of requests or of
    request bytes, this tenant's share or quota; `reason` says which (SERVER_BUSY, QUEUE_FULL,
    INFLIGHT_BYTES_FULL, TENANT_OVER_SHARE, QUOTA_EXCEEDED) and `retry_delay` when to come
    back. The client retries it itself when the server gives a retry delay (see `Retry`); it
    is raised when it has none, or the wait would not fit the call's timeout. A message over a
    size limit is MessageTooLarge instead."""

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
    error: grpc.RpcError,
    rpc: str = "",
    tls: bool = False,
    mutual: bool = False,
    target: str = "",
    max_message_bytes: int | None = None,
) -> RewardError:
    """The typed error for a grpc.RpcError (sync or asyncio); unknown codes give a RewardError.

    The error's reason, metadata, retry delay and field violations are the call's google.rpc
    details (`ErrorDetails.from_call`), never read from its message. `tls`, `mutual` (a client
    certificate is presented) and `target` describe the channel: a TLS channel's UNAVAILABLE
    that gRPC blames on TLS becomes a TlsError saying what to change, and a plaintext channel's
    closed socket says that the server may want TLS. A message over a size limit, the server's
    or gRPC's, becomes a MessageTooLarge (never ResourceExhausted, which means "full now");
    `max_message_bytes` is the client's limit, for its message.
    """
    code = error.code() if callable(getattr(error, "code", None)) else grpc.StatusCode.UNKNOWN
    message = error.details() if callable(getattr(error, "details", None)) else str(error)
    message = message or ""
    details = ErrorDetails.from_call(error)
    if code == grpc.StatusCode.UNAVAILABLE:
        where = target or "the target"
        if tls:
            hint = _tls_hint(message, where, mutual)
            if hint is not None:
                return TlsError(f"{hint} (gRPC: {message})", code=code, rpc=rpc, details=details)
        elif "Socket closed" in message:
            message += (
                f" (if the server at {where} serves TLS, connect with tls=True or an "
                "https:// target)"
            )
    too_large = _too_large(code, message, rpc, details, max_message_bytes)
    if too_large is not None:
        return too_large
    cls = _BY_CODE.get(code, RewardError)
    return cls(message, code=code, rpc=rpc, details=details)
