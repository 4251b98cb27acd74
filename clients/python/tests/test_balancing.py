"""Several targets are balanced round robin across replicas; dns:/// names and lists parse."""

from __future__ import annotations

import pytest

from helpers import frames, start_server
from reward_client import RewardClient, Target
from reward_client._channel import channel_target
from reward_client.testing import LocalServer


def test_calls_spread_round_robin_over_replicas() -> None:
    replicas = [start_server(), start_server()]
    try:
        with RewardClient([r.address for r in replicas], timeout=30) as c:
            c.wait_ready(10)
            for _ in range(20):
                c.similarity(frames(1), "a pole")
        counts = [
            r.metric("reward_requests_total", rpc="Similarity", status="ok") for r in replicas
        ]
        assert sum(counts) == 20
        # Round robin, not pick-first: both replicas serve a fair share.
        assert min(counts) >= 5, counts
    finally:
        for r in replicas:
            r.stop()


def test_comma_separated_targets_balance_too(
    server: LocalServer, fresh_server: LocalServer
) -> None:
    with RewardClient(f"{server.address},{fresh_server.address}") as c:
        c.wait_ready(10)
        for _ in range(8):
            c.info()
    assert fresh_server.metric("reward_requests_total", rpc="Info") >= 1


def test_dns_name_target_reaches_the_server(fresh_server: LocalServer) -> None:
    port = fresh_server.address.rsplit(":", 1)[1]
    with RewardClient(f"dns:///localhost:{port}", timeout=30) as c:
        assert c.info().embedding_dim == 32


@pytest.mark.parametrize(
    ("target", "expected"),
    [
        ("127.0.0.1:1", "127.0.0.1:1"),
        (
            "dns:///reward-server.ml.svc.cluster.local:50051",
            "dns:///reward-server.ml.svc.cluster.local:50051",
        ),
        (["127.0.0.1:1", "127.0.0.2:2"], "ipv4:127.0.0.1:1,127.0.0.2:2"),
        ("127.0.0.1:1, 127.0.0.2:2", "ipv4:127.0.0.1:1,127.0.0.2:2"),
        (["[::1]:1", "[::1]:2"], "ipv6:[::1]:1,[::1]:2"),
        ("dnsbox:50051", "dnsbox:50051"),
    ],
)
def test_channel_target(target: Target, expected: str) -> None:
    assert channel_target(target) == expected


def test_channel_target_rejects_garbage() -> None:
    with pytest.raises(ValueError):
        channel_target([])
    with pytest.raises(ValueError):
        channel_target(["127.0.0.1", "127.0.0.2:1"])
