"""Channel settings: targets, client-side round-robin load balancing, and the retry policy.

Scaling out means several server replicas behind one name (a Kubernetes headless Service gives
one DNS A record per ready pod). gRPC balances across them on the client: the channel resolves
every address and spreads calls round robin. A list of host:port targets becomes one
`ipv4:`/`ipv6:` target with all of them; a `dns:///` name is resolved (and re-resolved when a
connection drops) by gRPC itself.

Retries are ours, not gRPC's, so they are visible and bounded: only UNAVAILABLE (no server
reachable, or one shutting down) is retried, with capped exponential backoff and jitter. Every
other code is the caller's to handle. The channel's reconnect backoff is set to the same schedule,
or a retry would find the channel still waiting out gRPC's own 1 s+ reconnect delay.
"""

from __future__ import annotations

import ipaddress
import json
import random
import re
import socket
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Union

import grpc

Target = Union[str, Sequence[str]]
"""A gRPC target ("host:port", "dns:///name:port", ...), a comma-separated list, or a list."""

SERVICE_CONFIG = json.dumps({"loadBalancingConfig": [{"round_robin": {}}]})
"""Round robin over every resolved address (gRPC's default, pick_first, uses one)."""

DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
"""The server's default --max-message-bytes."""


@dataclass(frozen=True)
class Retry:
    """Retry policy for UNAVAILABLE: `attempts` calls in all, backoff doubling from `initial_backoff`."""

    attempts: int = 5
    initial_backoff: float = 0.1
    max_backoff: float = 2.0
    multiplier: float = 2.0
    jitter: float = 0.2

    def delays(self) -> Iterator[float]:
        """The sleeps between attempts (attempts - 1 of them), with +/- jitter."""
        backoff = self.initial_backoff
        for _ in range(max(self.attempts, 1) - 1):
            spread = backoff * self.jitter
            yield max(0.0, backoff + random.uniform(-spread, spread))
            backoff = min(backoff * self.multiplier, self.max_backoff)


DEFAULT_RETRY = Retry()
"""Five attempts, 0.1 s doubling to at most 2 s between them."""

NO_RETRY = Retry(attempts=1)
"""Fail on the first UNAVAILABLE."""


_SCHEME = re.compile(r"^(dns|ipv4|ipv6|unix|unix-abstract|vsock|xds):(?!\d)")


def _split_host_port(item: str) -> tuple[str, int]:
    host, sep, port = item.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"target {item!r} is not host:port")
    return host.strip("[]"), int(port)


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
    """One gRPC target string for `target`; several host:port items become an ipv4:/ipv6: list."""
    if isinstance(target, str):
        if _SCHEME.match(target):
            return target
        items = [t.strip() for t in target.split(",") if t.strip()]
    else:
        items = [str(t).strip() for t in target]
    if not items:
        raise ValueError("no target given")
    if len(items) == 1:
        return items[0]
    # Host names are resolved once, here; use a dns:/// name to follow DNS changes instead.
    resolved = []
    for item in items:
        host, port = _split_host_port(item)
        resolved.append([(family, ip, port) for family, ip in _resolve(host, port)])
    for family, scheme in ((socket.AF_INET, "ipv4"), (socket.AF_INET6, "ipv6")):
        if all(any(f == family for f, _, _ in addrs) for addrs in resolved):
            picked = [next(a for a in addrs if a[0] == family) for addrs in resolved]
            if scheme == "ipv4":
                return "ipv4:" + ",".join(f"{ip}:{port}" for _, ip, port in picked)
            return "ipv6:" + ",".join(f"[{ip}]:{port}" for _, ip, port in picked)
    raise ValueError(f"targets {items} do not share an address family; use a dns:/// name")


def default_authority(target: str) -> str | None:
    """The :authority for an ipv4:/ipv6: address list (its first address), else None (gRPC's own).

    gRPC would send the whole list, commas included, which is no valid HTTP/2 authority: the
    server resets every stream with PROTOCOL_ERROR.
    """
    for scheme in ("ipv4:", "ipv6:"):
        if target.startswith(scheme) and "," in target:
            return target[len(scheme) :].split(",", 1)[0]
    return None


def channel_options(
    retry: Retry, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, target: str = ""
) -> list[tuple[str, object]]:
    """gRPC channel options: round robin, message limits, reconnect backoff matched to `retry`."""
    initial_ms = max(int(retry.initial_backoff * 1000), 1)
    max_ms = max(int(retry.max_backoff * 1000), initial_ms)
    authority = default_authority(target)
    extra: list[tuple[str, object]] = [("grpc.default_authority", authority)] if authority else []
    return extra + [
        ("grpc.service_config", SERVICE_CONFIG),
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.initial_reconnect_backoff_ms", initial_ms),
        ("grpc.min_reconnect_backoff_ms", initial_ms),
        ("grpc.max_reconnect_backoff_ms", max_ms),
    ]


_COMPRESSION = {
    None: grpc.Compression.NoCompression,
    "none": grpc.Compression.NoCompression,
    "identity": grpc.Compression.NoCompression,
    "gzip": grpc.Compression.Gzip,
    "deflate": grpc.Compression.Deflate,
}


def to_compression(value: Union[str, grpc.Compression, None]) -> grpc.Compression:
    """A grpc.Compression from None, "gzip", "deflate", "none" or a grpc.Compression."""
    if isinstance(value, grpc.Compression):
        return value
    key = value.lower() if isinstance(value, str) else value
    if key not in _COMPRESSION:
        raise ValueError(f"unknown compression {value!r}: use None, 'gzip' or 'deflate'")
    return _COMPRESSION[key]
