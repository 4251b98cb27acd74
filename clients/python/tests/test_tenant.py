"""Tenants: `tenant=` (or REWARD_TENANT) is sent as the `x-reward-tenant` header on every reward
RPC, and a name the server would refuse is a ValueError before anything connects."""

from __future__ import annotations

import asyncio

import pytest

from helpers import frames
from reward_client import AsyncRewardClient, RewardClient
from reward_client.testing import LocalServer
from scripted import scripted_server

HEADER = "x-reward-tenant"

GOOD_NAMES = ["team-a", "a", "A.b_c:d@e-f", "user@example.com", "x" * 64, "0123456789"]
BAD_NAMES = [
    ("", "0 characters"),
    ("x" * 65, "65 characters"),
    ("team a", "' '"),
    ("team/a", "'/'"),
    ("équipe", "'é'"),
    ("a\nb", "'\\n'"),
    ("tenant,other", "','"),
]


@pytest.mark.parametrize("name", GOOD_NAMES)
def test_names_the_server_accepts_are_taken(name: str) -> None:
    with RewardClient("127.0.0.1:1", tenant=name) as c:
        assert c.tenant == name


@pytest.mark.parametrize(("name", "why"), BAD_NAMES, ids=[repr(n[:8]) for n, _ in BAD_NAMES])
def test_names_the_server_would_refuse_are_value_errors_naming_them(name: str, why: str) -> None:
    for client in (RewardClient, AsyncRewardClient):
        with pytest.raises(ValueError) as caught:
            client("127.0.0.1:1", tenant=name)
        assert repr(name) in str(caught.value) and why in str(caught.value)
        assert "tenant" in str(caught.value)


def test_a_tenant_that_is_not_a_string_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="tenant must be a str"):
        RewardClient("127.0.0.1:1", tenant=7)  # type: ignore[arg-type]


def test_the_tenant_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("REWARD_TENANT", "from-env")
    with RewardClient("127.0.0.1:1") as c:
        assert c.tenant == "from-env"
    with RewardClient("127.0.0.1:1", tenant="given") as c:
        assert c.tenant == "given", "the argument wins"
    monkeypatch.setenv("REWARD_TENANT", "bad name")
    with pytest.raises(ValueError, match="REWARD_TENANT 'bad name'"):
        RewardClient("127.0.0.1:1")
    monkeypatch.setenv("REWARD_TENANT", "")
    with RewardClient("127.0.0.1:1") as c:
        assert c.tenant is None, "an empty variable is no tenant"


def test_the_header_is_on_every_reward_rpc(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("REWARD_TENANT", raising=False)

    async def calls(address: str) -> None:
        async with AsyncRewardClient(address, tenant="async-team") as c:
            await c.info()
            await c.similarity(frames(2), "x")

    with scripted_server() as (address, script):
        with RewardClient(address, tenant="team-a", api_key="k") as c:
            c.info()
            c.similarity(frames(1), "x")
        asyncio.run(calls(address))
        with RewardClient(address) as c:
            c.info()
    seen = [(s.rpc, s.metadata.get(HEADER)) for s in script.seen]
    assert seen == [
        ("Info", "team-a"),
        ("Similarity", "team-a"),
        ("Info", "async-team"),
        ("Similarity", "async-team"),
        ("Info", None),
    ]
    assert script.seen[0].metadata["authorization"] == "Bearer k", "beside the API key"


def test_the_real_server_takes_calls_with_a_tenant(server: LocalServer) -> None:
    with RewardClient(server.address, tenant="team-a") as c:
        assert c.similarity(frames(2), "a pole").similarities.shape == (2,)
        assert c.info().embedding_dim == 32


@pytest.mark.server_details
def test_the_real_server_counts_the_calls_under_the_tenant(fresh_server: LocalServer) -> None:
    # Needs the server's tenancy (reward_tenant_requests_total by tenant, rpc and status).
    with RewardClient(fresh_server.address, tenant="team-metrics") as c:
        c.similarity(frames(1), "a pole")
        c.similarity(frames(1), "a pole")
    with RewardClient(fresh_server.address, tenant="team-other") as c:
        c.info()
    counted = fresh_server.metric(
        "reward_tenant_requests_total", tenant="team-metrics", rpc="Similarity", status="ok"
    )
    assert counted == 2
    assert fresh_server.metric("reward_tenant_requests_total", tenant="team-other") == 1
