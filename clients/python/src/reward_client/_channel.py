"""Channel settings: targets, client-side round-robin load balancing, and the retry policy.

Scaling out means several server replicas behind one name (a Kubernetes headless Service gives
one DNS A record per ready pod). gRPC balances across them on the client: the channel resolves
every address and spreads calls round robin. A list of host:port targets becomes one
`ipv4:`/`ipv6:` target with all of them; a `dns:///` name is resolved (and re-resolved when a
connection drops) by gRPC itself.

Targets may also be URLs, as the Rust tools take them: `https://host:port` means TLS and
`http://host:port` plaintext (gRPC itself knows neither scheme). With TLS the channel verifies the
server against `root_certificates` (gRPC's bundled public roots when None) and, for mutual TLS,
presents `client_certificate` and `client_key`.

Retries are ours, not gRPC's, so they are visible and bounded: UNAVAILABLE (no server
reachable, or one shutting down) is retried with capped exponential backoff and jitter, and so
is a refusal whose google.rpc details carry a RetryInfo (RESOURCE_EXHAUSTED: the server is full
now and says when to come back), after at least its delay. Every other code is the caller's to
handle, and so is a failed TLS handshake (`TlsError`), which no retry can mend. No retry starts
after the call's deadline. The channel's reconnect backoff is set to the same schedule, or a
retry would find the channel still waiting out gRPC's own 1 s+ reconnect delay.
"""

from __future__ import annotations

import ipaddress
import json
import os
import random
import re
import socket
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc

Target = str | Sequence[str]
"""A target ("host:port", "http://host:port", "https://host:port", "dns:///name:port", ...), a
comma-separated list of host:port or URL items, or a list of them."""

Pem = bytes | bytearray | str | os.PathLike[str]
"""PEM data (bytes, or a str that starts with "-----BEGIN") or the path of a PEM file."""

SERVICE_CONFIG = json.dumps({"loadBalancingConfig": [{"round_robin": {}}]})
"""Round robin over every resolved address (gRPC's default, pick_first, uses one)."""

DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
"""The server's default --max-message-bytes."""


@dataclass(frozen=True)
class Retry:
    """Retry policy: `attempts` calls in all, the backoff between them doubling (`multiplier`)
    from `initial_backoff` to at most `max_backoff`, each sleep +/- `jitter` (a fraction).

    Retried are UNAVAILABLE (no server reachable, or one shutting down) and, with `retry_info`
    (the default), every refusal whose details carry a google.rpc.RetryInfo (RESOURCE_EXHAUSTED:
    SERVER_BUSY, QUEUE_FULL, ... say when to come back). After a RetryInfo the sleep is at least
    its delay: max(backoff, retry_delay * (1 + U(0, jitter))), so that callers refused together
    do not all come back at once. A sleep that would end past the call's deadline (the client's
    `timeout`, which covers every attempt) is not taken: the error is raised instead.
    `retry_info=False` raises every RESOURCE_EXHAUSTED at once, as clients before RetryInfo did.
    """

    attempts: int = 5
    initial_backoff: float = 0.1
    max_backoff: float = 2.0
    multiplier: float = 2.0
    jitter: float = 0.2
    retry_info: bool = True

    def delays(self) -> Iterator[float]:
        """The backoff sleeps between attempts (attempts - 1 of them), with +/- jitter."""
        backoff = self.initial_backoff
        for _ in range(max(self.attempts, 1) - 1):
            spread = backoff * self.jitter
            yield max(0.0, backoff + random.uniform(-spread, spread))
            backoff = min(backoff * self.multiplier, self.max_backoff)

    def after(self, backoff: float, retry_delay: float | None) -> float:
        """The sleep before a retry: `backoff` (one of `delays()`), or, when the server gave a
        `retry_delay` (seconds), at least that delay, plus up to `jitter` of it."""
        if retry_delay is None:
            return backoff
        return max(backoff, retry_delay * (1.0 + random.uniform(0.0, self.jitter)))


DEFAULT_RETRY = Retry()
"""Five attempts, 0.1 s doubling to at most 2 s between them."""

NO_RETRY = Retry(attempts=1)
"""Fail on the first failure: UNAVAILABLE, and a refusal with a RetryInfo, are raised at once."""


_SCHEME = re.compile(r"^(dns|ipv4|ipv6|unix|unix-abstract|vsock|xds):(?!\d)")
_URL = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://(.*)$")
_URL_PORTS = {"http": 80, "https": 443}
FORMS = "host:port, http://host:port, https://host:port, or a gRPC target such as dns:///host:port"
"""The target forms the clients take, for error messages."""


def _split_host_port(item: str) -> tuple[str, int]:
    host, sep, port = item.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"target {item!r} is not host:port")
    return host.strip("[]"), int(port)


def _url_address(item: str, scheme: str, rest: str) -> str:
    """host:port of the URL `item` (scheme://rest), with the scheme's default port."""
    rest = rest[:-1] if rest.endswith("/") else rest
    if not rest or any(c in rest for c in "/?#@"):
        raise ValueError(
            f"target {item!r}: expected {scheme}://host:port, with no path, query or user"
        )
    if rest.startswith("["):
        close = rest.find("]")
        host, tail = rest[: close + 1], rest[close + 1 :]
        if close < 0 or (tail and not tail.startswith(":")):
            raise ValueError(f"target {item!r}: an IPv6 address goes in brackets, [::1]:50051")
        port = tail[1:]
    elif rest.count(":") > 1:
        raise ValueError(
            f"target {item!r}: put an IPv6 address in brackets, {scheme}://[::1]:50051"
        )
    else:
        host, _, port = rest.partition(":")
    if not host or host == "[]":
        raise ValueError(f"target {item!r} has no host")
    if not port:
        return f"{host}:{_URL_PORTS[scheme]}"
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"target {item!r}: port {port!r} is not a number from 1 to 65535")
    return f"{host}:{int(port)}"


def _split_url(item: str) -> tuple[bool | None, str]:
    """The TLS an item asks for (https: True, http: False, else None) and its gRPC address."""
    if _SCHEME.match(item):
        return None, item
    m = _URL.match(item)
    if m is None:
        return None, item
    scheme = m.group(1).lower()
    if scheme not in _URL_PORTS:
        raise ValueError(f"target {item!r}: unknown scheme {scheme}://; use {FORMS}")
    return scheme == "https", _url_address(item, scheme, m.group(2))


@dataclass(frozen=True)
class Endpoint:
    """Where a channel goes: the gRPC `target`, the `:authority` to send (None: gRPC's own),
    and the TLS its URLs ask for (`tls`: True for https://, False for http://, None when silent)."""

    target: str
    authority: str | None = None
    tls: bool | None = None


def parse_target(target: Target) -> Endpoint:
    """The Endpoint of `target`; several host:port items become one ipv4:/ipv6: list.

    Raises ValueError naming the item for anything else, e.g. an unknown scheme, a path, a list
    mixing http:// and https://, or a gRPC target (dns:///...) inside a list.
    """
    if isinstance(target, str):
        if _SCHEME.match(target):
            return Endpoint(target)
        items = [t.strip() for t in target.split(",") if t.strip()]
    else:
        items = [str(t).strip() for t in target]
    if not items:
        raise ValueError("no target given")
    split = [_split_url(item) for item in items]
    implied = {tls for tls, _ in split if tls is not None}
    if len(implied) > 1:
        raise ValueError(f"targets {items} mix http:// and https://: use one scheme for all")
    tls = implied.pop() if implied else None
    addresses = [address for _, address in split]
    if len(addresses) == 1:
        return Endpoint(addresses[0], tls=tls)
    for item, address in zip(items, addresses, strict=True):
        if _SCHEME.match(address):
            raise ValueError(f"target {item!r}: a gRPC target cannot be one item of a list")
    # Host names are resolved once, here; use a dns:/// name to follow DNS changes instead.
    resolved = []
    for item in addresses:
        host, port = _split_host_port(item)
        resolved.append([(family, ip, port) for family, ip in _resolve(host, port)])
    # gRPC would send the whole list, commas included, as :authority, which is no valid HTTP/2
    # authority (the server resets every stream). The first item as given is, and with TLS its
    # host name is what the server's certificate is checked against.
    authority = addresses[0]
    for family, scheme in ((socket.AF_INET, "ipv4"), (socket.AF_INET6, "ipv6")):
        if all(any(f == family for f, _, _ in addrs) for addrs in resolved):
            picked = [next(a for a in addrs if a[0] == family) for addrs in resolved]
            if scheme == "ipv4":
                listed = ",".join(f"{ip}:{port}" for _, ip, port in picked)
            else:
                listed = ",".join(f"[{ip}]:{port}" for _, ip, port in picked)
            return Endpoint(f"{scheme}:{listed}", authority, tls)
    raise ValueError(f"targets {items} do not share an address family; use a dns:/// name")


def _resolve(host: str, port: int) -> list[tuple[int, str]]:
    try:
        ip = ipaddress.ip_address(host)
        family = socket.AF_INET if ip.version == 4 else socket.AF_INET6
        return [(family, str(ip))]
    except ValueError:
        pass
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    return [(info[0], str(info[4][0])) for info in infos]


def channel_target(target: Target) -> str:
    """One gRPC target string for `target` (see parse_target)."""
    return parse_target(target).target


def default_authority(target: str) -> str | None:
    """The :authority for an ipv4:/ipv6: address list (its first address), else None (gRPC's own).

    gRPC would send the whole list, commas included, which is no valid HTTP/2 authority: the
    server resets every stream with PROTOCOL_ERROR.
    """
    for scheme in ("ipv4:", "ipv6:"):
        if target.startswith(scheme) and "," in target:
            return target[len(scheme) :].split(",", 1)[0]
    return None


_PEM_LABEL = re.compile(rb"-----BEGIN ([A-Z0-9 ]+)-----")


def read_pem(value: Pem, what: str, kind: str) -> bytes:
    """PEM bytes from `value` (bytes, PEM text or a file path) holding a `kind` block
    ("CERTIFICATE" or "PRIVATE KEY"); ValueError naming `what` otherwise."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        data, source = bytes(value), "the bytes given"
    elif isinstance(value, str) and value.lstrip().startswith("-----BEGIN"):
        data, source = value.encode(), "the text given"
    elif isinstance(value, (str, os.PathLike)):
        path = Path(value)
        try:
            data = path.read_bytes()
        except OSError as e:
            raise ValueError(f"{what}: cannot read {str(path)!r}: {e.strerror or e}") from None
        source = repr(str(path))
    else:
        raise TypeError(f"{what} must be PEM bytes or a file path, got {type(value).__name__}")
    labels = [label.decode() for label in _PEM_LABEL.findall(data)]
    if not labels:
        raise ValueError(f"{what}: {source} is not PEM (no '-----BEGIN ...-----' line)")
    if not any(kind in label for label in labels):
        raise ValueError(f"{what}: {source} holds {', '.join(labels)}, not a {kind}")
    if kind == "PRIVATE KEY" and any("ENCRYPTED" in label for label in labels):
        raise ValueError(
            f"{what}: {source} is encrypted, which gRPC cannot use; "
            "write it unencrypted (openssl pkey -in KEY -out PLAIN_KEY)"
        )
    return data


@dataclass(frozen=True)
class Tls:
    """A channel's TLS settings as PEM bytes: the roots that verify the server (None: gRPC's
    bundled public roots) and, for mutual TLS, the client's certificate chain and key."""

    root_certificates: bytes | None = None
    client_certificate: bytes | None = None
    client_key: bytes | None = None

    @property
    def mutual(self) -> bool:
        """Whether the channel presents a client certificate."""
        return self.client_certificate is not None

    def credentials(self) -> grpc.ChannelCredentials:
        """gRPC channel credentials for these settings."""
        return grpc.ssl_channel_credentials(
            root_certificates=self.root_certificates,
            private_key=self.client_key,
            certificate_chain=self.client_certificate,
        )


def tls_settings(
    endpoint: Endpoint,
    tls: bool | None = None,
    root_certificates: Pem | None = None,
    client_certificate: Pem | None = None,
    client_key: Pem | None = None,
) -> Tls | None:
    """The Tls of a channel to `endpoint`, or None for plaintext.

    `tls=None` follows the target: https:// is TLS, http:// plaintext, and any other form is
    plaintext unless certificates are given. A contradiction (http:// with tls=True or with
    certificates, https:// with tls=False) raises ValueError, as do unreadable or non-PEM files.
    """
    given = [
        name
        for name, value in (
            ("root_certificates", root_certificates),
            ("client_certificate", client_certificate),
            ("client_key", client_key),
        )
        if value is not None
    ]
    if (client_certificate is None) != (client_key is None):
        missing = "client_key" if client_key is None else "client_certificate"
        raise ValueError(
            f"mutual TLS needs client_certificate and client_key; {missing} is missing"
        )
    if endpoint.tls is False:
        if tls:
            raise ValueError(
                f"target {endpoint.target!r} was given as http:// (plaintext) but tls=True: "
                "use an https:// target, or drop tls=True"
            )
        if given:
            raise ValueError(
                f"target {endpoint.target!r} was given as http:// (plaintext) but "
                f"{' and '.join(given)} need TLS: use an https:// target"
            )
        return None
    if endpoint.tls is True and tls is False:
        raise ValueError(
            f"target {endpoint.target!r} was given as https:// (TLS) but tls=False: "
            "use http:// or host:port for plaintext, or drop tls=False"
        )
    if tls is False and given:
        raise ValueError(f"tls=False but {' and '.join(given)} given: they need TLS")
    if not (tls or endpoint.tls or given):
        return None
    return Tls(
        root_certificates=None
        if root_certificates is None
        else read_pem(root_certificates, "root_certificates", "CERTIFICATE"),
        client_certificate=None
        if client_certificate is None
        else read_pem(client_certificate, "client_certificate", "CERTIFICATE"),
        client_key=None
        if client_key is None
        else read_pem(client_key, "client_key", "PRIVATE KEY"),
    )


def channel_options(
    retry: Retry,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    target: str = "",
    authority: str | None = None,
) -> list[tuple[str, object]]:
    """gRPC channel options: round robin, message limits, reconnect backoff matched to `retry`,
    and `authority` (default: default_authority(target)) as the :authority."""
    initial_ms = max(int(retry.initial_backoff * 1000), 1)
    max_ms = max(int(retry.max_backoff * 1000), initial_ms)
    authority = authority or default_authority(target)
    extra: list[tuple[str, object]] = [("grpc.default_authority", authority)] if authority else []
    return [
        *extra,
        ("grpc.service_config", SERVICE_CONFIG),
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.initial_reconnect_backoff_ms", initial_ms),
        ("grpc.min_reconnect_backoff_ms", initial_ms),
        ("grpc.max_reconnect_backoff_ms", max_ms),
    ]


@dataclass(frozen=True)
class Connection:
    """How a client's channel is made: where to (`endpoint`), with which TLS (None: plaintext),
    gRPC options and compression. Both clients build one and open it with their grpc module."""

    endpoint: Endpoint
    tls: Tls | None
    options: list[tuple[str, object]]
    compression: grpc.Compression

    @classmethod
    def create(
        cls,
        target: Target,
        retry: Retry = DEFAULT_RETRY,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        options: Sequence[tuple[str, object]] = (),
        compression: str | grpc.Compression | None = None,
        tls: bool | None = None,
        root_certificates: Pem | None = None,
        client_certificate: Pem | None = None,
        client_key: Pem | None = None,
    ) -> Connection:
        """Parses and checks everything (ValueError on bad input) before any channel exists."""
        endpoint = parse_target(target)
        settings = tls_settings(endpoint, tls, root_certificates, client_certificate, client_key)
        base = channel_options(retry, max_message_bytes, endpoint.target, endpoint.authority)
        return cls(endpoint, settings, base + list(options), to_compression(compression))

    @property
    def target(self) -> str:
        """The gRPC target string."""
        return self.endpoint.target

    def open(self, module: Any) -> Any:
        """A channel from `module` (grpc or grpc.aio): secure with TLS, insecure without."""
        if self.tls is None:
            return module.insecure_channel(
                self.target, options=self.options, compression=self.compression
            )
        return module.secure_channel(
            self.target, self.tls.credentials(), options=self.options, compression=self.compression
        )


_COMPRESSION = {
    None: grpc.Compression.NoCompression,
    "none": grpc.Compression.NoCompression,
    "identity": grpc.Compression.NoCompression,
    "gzip": grpc.Compression.Gzip,
    "deflate": grpc.Compression.Deflate,
}


def to_compression(value: str | grpc.Compression | None) -> grpc.Compression:
    """A grpc.Compression from None, "gzip", "deflate", "none" or a grpc.Compression."""
    if isinstance(value, grpc.Compression):
        return value
    key = value.lower() if isinstance(value, str) else value
    if key not in _COMPRESSION:
        raise ValueError(f"unknown compression {value!r}: use None, 'gzip' or 'deflate'")
    return _COMPRESSION[key]
