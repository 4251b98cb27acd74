"""What the blocking and the asyncio client share: construction, and what to do with a failure.

The two clients differ only in how they wait (a blocking call and `time.sleep`, or `await` and
`asyncio.sleep`). Everything else is here, once: checking the arguments and making the channel
(`channel.Connection`), the API key metadata, the stub, and, for a failed attempt, the typed
error and whether to retry it. Requests and responses are `messages.Call`s.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from typing import Any, Callable, ClassVar, Union

import grpc

from ._proto import reward_pb2_grpc as pb_grpc
from .channel import DEFAULT_MAX_MESSAGE_BYTES, DEFAULT_RETRY, Connection, Pem, Retry, Target
from .errors import NotSupportedByServer, TlsError, Unavailable, Unimplemented, from_rpc_error
from .messages import Call

Compression = Union[str, grpc.Compression, None]
"""None (no compression), "gzip", "deflate" or a grpc.Compression."""

READY_POLL = 0.5
"""Seconds `wait_ready` waits for a TLS channel between probes that would reveal a TLS failure."""

_HEALTH_CHECK = "/grpc.health.v1.Health/Check"


class ClientCore:
    """The state and the decisions of a reward-server client; `RewardClient` and
    `AsyncRewardClient` add the waiting.

    `target` is "host:port", "https://host:port" (TLS), "http://host:port" (plaintext), a gRPC
    target such as "dns:///name:port", or several host:port or URL items (a list, or comma
    separated) balanced round robin. `tls=True` (implied by https:// and by any certificate)
    verifies the server against `root_certificates` (PEM bytes or a file path; gRPC's public
    roots when None); `client_certificate` and `client_key` add a client certificate for mutual
    TLS. `api_key` (default: the REWARD_API_KEY environment variable) is sent as
    `authorization: Bearer <key>`. `timeout` is each call's deadline in seconds. Only UNAVAILABLE
    is retried, per `retry`; a failed TLS handshake raises TlsError at once. Bad arguments raise
    ValueError before anything connects.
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
    ) -> None:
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
        api_key = api_key or os.environ.get("REWARD_API_KEY") or None
        self._metadata = (("authorization", f"Bearer {api_key}"),) if api_key else None
        self.timeout = timeout
        self.retry = retry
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
        """The stub's callable for `call`, or NotSupportedByServer when these stubs lack it."""
        method: Callable[..., Any] | None = getattr(self._stub, call.rpc, None)
        if method is None:
            raise NotSupportedByServer(f"these stubs have no {call.rpc} RPC", rpc=call.rpc)
        return method

    def _probe(self) -> Callable[..., Any]:
        """grpc.health.v1 Check as raw bytes (b"" is an empty HealthCheckRequest): a call that
        needs no key and no stubs, made only to learn why a TLS channel does not connect."""
        return self._channel.unary_unary(_HEALTH_CHECK)

    def _raise_tls_failure(self, failure: grpc.RpcError) -> None:
        """Raises the TlsError that `failure` shows, if it shows one."""
        tls = self._connection.tls
        error = from_rpc_error(
            failure, "wait_ready", tls=tls is not None, mutual=bool(tls and tls.mutual), target=self.target
        )
        if isinstance(error, TlsError):
            raise error from None

    def _backoff(self, failure: grpc.RpcError, call: Call[Any], delays: Iterator[float]) -> float:
        """The sleep before retrying a failed attempt of `call`; raises its typed error instead
        when it is not retried (anything but UNAVAILABLE, a TLS failure, or no attempts left)."""
        tls = self._connection.tls
        error = from_rpc_error(
            failure,
            call.rpc,
            tls=tls is not None,
            mutual=bool(tls and tls.mutual),
            target=self.target,
        )
        if type(error) is Unavailable:
            delay = next(delays, None)
            if delay is not None:
                return delay
        if call.newer_rpc and type(error) is Unimplemented:
            raise NotSupportedByServer(error.message, rpc=call.rpc) from error
        raise error from None
