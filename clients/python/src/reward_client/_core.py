"""What the blocking and the asyncio client share: construction, and what to do with a failure.

The two clients differ only in how they wait (a blocking call and `time.sleep`, or `await` and
`asyncio.sleep`). Everything else is here, once: checking the arguments and making the channel
(`_channel.Connection`), the API key and tenant metadata, the stub, the request size check
against `max_message_bytes` (MessageTooLarge before sending), what each grpc.health.v1 answer
means to `wait_ready` (`ReadyWait`), and, for a failed attempt of a call, the typed error and
whether and how long to wait before retrying it (`Attempts`). Requests and responses are
`_messages.Call`s.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any, ClassVar

import grpc

from ._channel import DEFAULT_MAX_MESSAGE_BYTES, DEFAULT_RETRY, Connection, Pem, Retry, Target
from ._errors import (
    DeadlineExceeded,
    NotSupportedByServer,
    RewardError,
    Unavailable,
    Unimplemented,
    from_rpc_error,
    request_too_large,
)
from ._messages import Call
from ._proto import reward_pb2_grpc as pb_grpc

Compression = str | grpc.Compression | None
"""None (no compression), "gzip", "deflate" or a grpc.Compression."""

READY_POLL = 0.1
"""Seconds `wait_ready` waits between grpc.health.v1 checks that found no SERVING server."""

HEALTH_CHECK = "/grpc.health.v1.Health/Check"
"""The standard gRPC health check's method path; every reward-server serves it, without a key."""

TENANT_HEADER = "x-reward-tenant"
"""The request header that names the caller's tenant, sent on every reward RPC."""

TENANT_ENV = "REWARD_TENANT"
"""The environment variable a client's tenant defaults to."""

_TENANT_CHARACTERS = frozenset(
    "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789._:@-"
)
TENANT_MAX_CHARS = 64
"""The longest tenant name the server accepts."""


def check_tenant(tenant: Any, source: str = "tenant") -> str:
    """`tenant` checked as the server checks it: 1 to 64 characters from A-Z, a-z, 0-9 and
    `._:@-`. Raises ValueError naming the bad name (and `source`, where it came from)."""
    if not isinstance(tenant, str):
        raise ValueError(f"{source} must be a str, got {type(tenant).__name__}: {tenant!r}")
    if not 1 <= len(tenant) <= TENANT_MAX_CHARS:
        raise ValueError(
            f"{source} {tenant!r} has {len(tenant)} characters: a tenant name has 1 to "
            f"{TENANT_MAX_CHARS}"
        )
    bad = sorted(set(tenant) - _TENANT_CHARACTERS)
    if bad:
        raise ValueError(
            f"{source} {tenant!r} has characters a tenant name cannot hold ({''.join(bad)!r}): "
            "use letters, digits and . _ : @ -"
        )
    return tenant


HEALTH_STATUSES = {0: "UNKNOWN", 1: "SERVING", 2: "NOT_SERVING", 3: "SERVICE_UNKNOWN"}
"""grpc.health.v1 HealthCheckResponse.ServingStatus, by number."""

SERVING = 1
"""The HealthCheckResponse status of a server ready for calls."""


def health_status(response: bytes) -> int:
    """The `status` (field 1, a varint) of a serialized grpc.health.v1 HealthCheckResponse;
    0 (UNKNOWN) when absent, as protobuf reads it. Decoded by hand, so that the client needs
    neither grpcio-health-checking nor generated health stubs. Raises ValueError for bytes that
    are no protobuf message."""
    data, i, status = bytes(response), 0, 0

    def varint() -> int:
        nonlocal i
        value, shift = 0, 0
        while True:
            if i >= len(data) or shift > 63:
                raise ValueError("truncated varint in HealthCheckResponse")
            byte = data[i]
            i += 1
            value |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                return value

    while i < len(data):
        key = varint()
        number, wire = key >> 3, key & 7
        if wire == 0:
            value = varint()
            if number == 1:
                status = value
        elif wire == 1:
            i += 8
        elif wire == 2:
            length = varint()
            i += length
        elif wire == 5:
            i += 4
        else:
            raise ValueError(f"unexpected wire type {wire} in HealthCheckResponse")
        if i > len(data):
            raise ValueError("truncated HealthCheckResponse")
    return status


class ReadyWait:
    """One `wait_ready(timeout)`: its deadline, and what each health check's outcome means.

    Both clients loop the same way, each waiting in its own manner: make the check with
    `attempt_timeout()`, hand the answer to `answered` (True: SERVING, done) or the failure to
    `failed` (raises what waiting cannot mend), sleep `pause()`, and repeat; `attempt_timeout`
    raises Unavailable, naming the last thing seen, once the deadline has passed.
    """

    def __init__(self, core: ClientCore, timeout: float, now: float) -> None:
        self.core = core
        self.timeout = timeout
        self.deadline = now + timeout
        self.attempts = 0
        self.last = "nothing answered"

    def attempt_timeout(self, now: float) -> float:
        """The next check's deadline in seconds; raises Unavailable when the wait is over
        (after at least one check)."""
        remaining = self.deadline - now
        if self.attempts and remaining <= 0:
            raise Unavailable(
                f"no server at {self.core.target} reported SERVING (grpc.health.v1) within "
                f"{self.timeout} s: {self.last}",
                rpc="wait_ready",
            )
        self.attempts += 1
        return max(remaining, 0.05)

    def answered(self, response: bytes) -> bool:
        """Whether the health check's answer is SERVING; otherwise notes what the server said."""
        try:
            status = health_status(response)
        except ValueError as e:
            self.last = f"its health answer is not a HealthCheckResponse ({e})"
            return False
        if status == SERVING:
            return True
        name = HEALTH_STATUSES.get(status, str(status))
        self.last = f"the server answers {name} (it is starting, draining or unhealthy)"
        return False

    def failed(self, failure: grpc.RpcError) -> None:
        """Notes a failed health check that waiting may mend (UNAVAILABLE: nothing listening
        yet; DEADLINE_EXCEEDED); raises the typed error of any other failure: TlsError for a
        TLS handshake that failed, Unimplemented for a server without grpc.health.v1."""
        tls = self.core._connection.tls
        error = from_rpc_error(
            failure,
            "wait_ready",
            tls=tls is not None,
            mutual=bool(tls and tls.mutual),
            target=self.core.target,
        )
        if type(error) in (Unavailable, DeadlineExceeded):
            self.last = f"{error.code.name}: {error.message}"
            return
        if type(error) is Unimplemented:
            raise Unimplemented(
                f"the server at {self.core.target} does not serve grpc.health.v1, which every "
                f"reward-server does: is it one? ({error.message})",
                rpc="wait_ready",
            ) from None
        raise error from None

    def pause(self, now: float) -> float:
        """The sleep before the next check: READY_POLL, or what is left of the wait."""
        return max(min(READY_POLL, self.deadline - now), 0.0)


class ClientCore:
    """The state and the decisions of a reward-server client; `RewardClient` and
    `AsyncRewardClient` add the waiting.

    Its constructor is both clients' (see `__init__` for the arguments).
    """

    _grpc: ClassVar[Any] = grpc
    """The module whose channels the client opens: grpc, or grpc.aio."""

    def __init__(
        self,
        target: Target,
        timeout: float | None = 30.0,
        compression: Compression = None,
        retry: Retry = DEFAULT_RETRY,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        options: Sequence[tuple[str, Any]] = (),
        api_key: str | None = None,
        tls: bool | None = None,
        root_certificates: Pem | None = None,
        client_certificate: Pem | None = None,
        client_key: Pem | None = None,
        tenant: str | None = None,
    ) -> None:
        """A client of the reward server at `target`; nothing connects before the first call.

        - `target`: "host:port", "https://host:port" (TLS), "http://host:port" (plaintext), a
          gRPC target such as "dns:///name:port", or several host:port or URL items (a list, or
          comma separated) balanced round robin.
        - `timeout`: each call's deadline in seconds, every attempt and every wait between
          them included (None: none).
        - `compression`: None, "gzip", "deflate" or a grpc.Compression.
        - `retry`: the `Retry` policy. UNAVAILABLE, and a refusal whose details carry a
          RetryInfo (after at least its delay), are retried; a failed TLS handshake raises
          TlsError at once; nothing else is retried.
        - `max_message_bytes`: the largest message sent or received (64 MiB, the server's
          default --max-message-bytes): a larger request raises MessageTooLarge before it is
          sent, and so does one the server refuses as over its own limit.
        - `options`: more gRPC channel options.
        - `api_key` (default: the REWARD_API_KEY environment variable): sent as
          `authorization: Bearer <key>`.
        - `tls`, `root_certificates`, `client_certificate`, `client_key`: `tls=True` (implied
          by https:// and by any certificate) verifies the server against
          `root_certificates` (PEM bytes or a file path; gRPC's public roots when None);
          `client_certificate` and `client_key` add a client certificate for mutual TLS.
        - `tenant` (default: the REWARD_TENANT environment variable): the caller's tenant on
          a shared server, sent as the `x-reward-tenant` header on every reward RPC; 1 to 64
          characters from A-Z, a-z, 0-9 and `._:@-`.

        Bad arguments raise ValueError before anything connects.
        """
        if tenant is None:
            from_env = os.environ.get(TENANT_ENV) or None
            tenant = None if from_env is None else check_tenant(from_env, TENANT_ENV)
        else:
            tenant = check_tenant(tenant)
        self._connection = Connection.create(
            target,
            retry=retry,
            max_message_bytes=max_message_bytes,
            options=options,
            compression=compression,
            tls=tls,
            root_certificates=root_certificates,
            client_certificate=client_certificate,
            client_key=client_key,
        )
        self.target = self._connection.target
        """The gRPC target the channel connects to."""
        self.tls = self._connection.tls is not None
        """Whether the channel uses TLS."""
        self.tenant = tenant
        """The tenant sent as `x-reward-tenant` on every reward RPC, or None (no header)."""
        api_key = api_key or os.environ.get("REWARD_API_KEY") or None
        auth = (("authorization", f"Bearer {api_key}"),) if api_key else ()
        self._health_metadata: tuple[tuple[str, str], ...] | None = auth or None
        """The metadata of the grpc.health.v1 check: the API key only."""
        calls = auth + (((TENANT_HEADER, tenant),) if tenant is not None else ())
        self._metadata: tuple[tuple[str, str], ...] | None = calls or None
        """The metadata of every reward RPC: the API key and the tenant."""
        self.timeout = timeout
        self.retry = retry
        self.max_message_bytes = max_message_bytes
        """The largest message this client sends or receives, in bytes: requests over it raise
        MessageTooLarge before anything is sent (the server's own limit is --max-message-bytes)."""
        self._channel = self._connection.open(self._grpc)
        self._stub = pb_grpc.RewardServiceStub(self._channel)

    def supports(self, rpc: str) -> bool:
        """Whether these stubs have `rpc` (e.g. "ScoreTrajectory"); the server may still lack it."""
        return callable(getattr(self._stub, rpc, None))

    def __copy__(self) -> Any:
        """The client itself: a client is a handle on its channel, and copies share it."""
        return self

    def __deepcopy__(self, memo: dict[int, Any]) -> Any:
        """The client itself, so that gymnasium can deep-copy a wrapper's recorded arguments
        (RecordConstructorArgs, `env.spec`) without opening or duplicating a channel."""
        return self

    def _method(self, call: Call[Any]) -> Callable[..., Any]:
        """The stub's callable for `call`, after checking its request's size: NotSupportedByServer
        when these stubs lack the RPC, MessageTooLarge (before anything is sent) when the
        serialized request is over `max_message_bytes`."""
        method: Callable[..., Any] | None = getattr(self._stub, call.rpc, None)
        if method is None:
            raise NotSupportedByServer(f"these stubs have no {call.rpc} RPC", rpc=call.rpc)
        limit = self.max_message_bytes
        if limit is not None and limit >= 0:
            size = call.request.ByteSize()
            if size > limit:
                raise request_too_large(call.rpc, size, limit)
        return method

    def _health_check(self) -> Callable[..., Any]:
        """grpc.health.v1 Check over the client's channel, bytes in and out (b"" is a
        HealthCheckRequest for the whole server): no stubs, no extra dependency."""
        check: Callable[..., Any] = self._channel.unary_unary(HEALTH_CHECK)
        return check

    def _attempts(self, call: Call[Any], now: float) -> Attempts:
        """The retry state of one `call` started at `now` (a monotonic clock's seconds)."""
        return Attempts(self, call, now)


class Attempts:
    """One call's attempts: its deadline, the timeout of each attempt, and for each failure
    the typed error and whether and how long to sleep before the next attempt.

    Both clients loop the same way, each waiting in its own manner: make an attempt with
    `timeout(now)`, hand its failure to `failed(failure, now)`, which returns the sleep before
    the next attempt or raises the typed error, and sleep.
    """

    def __init__(self, core: ClientCore, call: Call[Any], now: float) -> None:
        self.core = core
        self.call = call
        self.delays: Iterator[float] = core.retry.delays()
        self.deadline = None if core.timeout is None else now + core.timeout
        """When the call's `timeout` runs out (monotonic seconds), or None."""

    def timeout(self, now: float) -> float | None:
        """The next attempt's timeout: what is left of the call's deadline (None: no deadline)."""
        if self.deadline is None:
            return None
        return max(self.deadline - now, 0.001)

    def retried(self, error: RewardError) -> bool:
        """Whether `error` is one to retry: UNAVAILABLE (not a TLS failure), or, per the
        policy's `retry_info`, a refusal that says when to retry (RetryInfo)."""
        if type(error) is Unavailable:
            return True
        return (
            self.core.retry.retry_info
            and error.retry_delay is not None
            and error.code == grpc.StatusCode.RESOURCE_EXHAUSTED
        )

    def failed(self, failure: grpc.RpcError, now: float) -> float:
        """The sleep before retrying a failed attempt; raises its typed error instead when it
        is not retried (see `retried`), no attempts are left, or the sleep would end past the
        call's deadline."""
        core = self.core
        tls = core._connection.tls
        error = from_rpc_error(
            failure,
            self.call.rpc,
            tls=tls is not None,
            mutual=bool(tls and tls.mutual),
            target=core.target,
            max_message_bytes=core.max_message_bytes,
        )
        if self.retried(error):
            backoff = next(self.delays, None)
            if backoff is not None:
                sleep = core.retry.after(backoff, error.retry_delay)
                if self.deadline is None or now + sleep < self.deadline:
                    return sleep
        if self.call.newer_rpc and type(error) is Unimplemented:
            raise NotSupportedByServer(
                error.message, rpc=self.call.rpc, details=error.details
            ) from error
        raise error from None
