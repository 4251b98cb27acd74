"""API keys: a server started with --api-key-file refuses calls without the key."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from helpers import frames, start_server
from reward_client import RewardClient, Unauthenticated
from reward_client.aio import AsyncRewardClient


def test_calls_carry_the_api_key(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    keys.write_text("# trainers\nsecret-key-1\n")
    server = start_server("--api-key-file", str(keys))
    try:
        with RewardClient(server.address) as anonymous:
            with pytest.raises(Unauthenticated) as refused:
                anonymous.info()
            assert "secret" not in refused.value.message
        with RewardClient(server.address, api_key="wrong-key") as wrong:
            with pytest.raises(Unauthenticated):
                wrong.similarity(frames(1), "a red snake")
        with RewardClient(server.address, api_key="secret-key-1") as client:
            assert client.info().embedding_dim == 32
            assert client.similarity(frames(2), "a red snake").similarities.shape == (2,)
        # Unauthenticated is final: not retried like UNAVAILABLE.
        calls = server.metric("reward_requests_total", rpc="Info", status="unauthenticated")
        assert calls == 1
    finally:
        server.stop()


def test_the_key_comes_from_the_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    keys = tmp_path / "keys"
    keys.write_text("secret-key-3\n")
    server = start_server("--api-key-file", str(keys))
    try:
        monkeypatch.setenv("REWARD_API_KEY", "secret-key-3")
        with RewardClient(server.address) as client:
            assert client.info().embedding_dim == 32
    finally:
        server.stop()


def test_the_asyncio_client_carries_it_too(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    keys.write_text("secret-key-2\n")
    server = start_server("--api-key-file", str(keys))

    async def calls() -> None:
        async with AsyncRewardClient(server.address, api_key="secret-key-2") as client:
            assert (await client.info()).embedding_dim == 32
        async with AsyncRewardClient(server.address) as anonymous:
            with pytest.raises(Unauthenticated):
                await anonymous.info()

    try:
        asyncio.run(calls())
    finally:
        server.stop()
