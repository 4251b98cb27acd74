"""Messages over a size limit raise MessageTooLarge: the client's limit before anything is sent,
the server's (--max-message-bytes) from its refusal, never ResourceExhausted and never retried."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator

import grpc
import numpy as np
import pytest

from helpers import frames, start_server
from reward_client import (
    InvalidArgument,
    MessageTooLarge,
    ResourceExhausted,
    Retry,
    RewardClient,
)
from reward_client._messages import similarity_request
from reward_client.aio import AsyncRewardClient
from reward_client.testing import LocalServer

SERVER_LIMIT = 20_000
"""The --max-message-bytes of the server that refuses: 4 frames of 64x64 (49 KB) are over it."""


@pytest.fixture(scope="module")
def small_server() -> Iterator[LocalServer]:
    """A server started with --max-message-bytes SERVER_LIMIT."""
    s = start_server("--max-message-bytes", str(SERVER_LIMIT))
    yield s
    s.stop()


def requests_seen(server: LocalServer) -> float:
    """Every reward RPC the server has counted, whatever its status."""
    return server.metric("reward_requests_total")


def assert_explains_the_fix(error: MessageTooLarge) -> None:
    """The error is an InvalidArgument (a ValueError) with code INVALID_ARGUMENT, not a
    ResourceExhausted, and says how to fix it: fewer or smaller frames, or both limits."""
    assert isinstance(error, InvalidArgument) and isinstance(error, ValueError)
    assert not isinstance(error, ResourceExhausted)
    assert error.code == grpc.StatusCode.INVALID_ARGUMENT
    assert "fewer or smaller frames" in error.message
    assert "max_message_bytes" in error.message and "--max-message-bytes" in error.message


def test_a_request_over_the_clients_limit_raises_before_sending(fresh_server: LocalServer) -> None:
    batch = frames(4, 64, 48)
    size = similarity_request(batch, "a pole").ByteSize()
    with RewardClient(fresh_server.address, max_message_bytes=10_000, retry=Retry(5)) as c:
        with pytest.raises(MessageTooLarge) as caught:
            c.similarity(batch, "a pole")
        # Small calls still go through on the same client.
        assert c.similarity(frames(1, 16, 16), "a pole").similarities.shape == (1,)
    error = caught.value
    assert_explains_the_fix(error)
    assert (error.size, error.limit) == (size, 10_000)
    assert (error.side, error.direction, error.rpc) == ("client", "request", "Similarity")
    assert f"{size} bytes" in error.message and "10000" in error.message
    # Only the small call reached the server: the large one was refused before sending.
    assert requests_seen(fresh_server) == 1


def test_a_request_of_exactly_the_limit_is_sent(server: LocalServer) -> None:
    batch = frames(2, 40, 40, seed=3)
    size = similarity_request(batch, "x").ByteSize()
    with RewardClient(server.address, max_message_bytes=size) as c:
        assert c.similarity(batch, "x").similarities.shape == (2,)
    with RewardClient(server.address, max_message_bytes=size - 1) as c:
        with pytest.raises(MessageTooLarge, match=f"{size} bytes"):
            c.similarity(batch, "x")


def test_every_rpc_checks_the_size_before_sending() -> None:
    # Nothing listens: an attempt would be UNAVAILABLE, so MessageTooLarge proves no attempt.
    with RewardClient("127.0.0.1:1", max_message_bytes=1_000) as c:
        big = frames(1, 32, 32)
        with pytest.raises(MessageTooLarge, match="the Embed request"):
            c.embed(big)
        with pytest.raises(MessageTooLarge, match="the Embed request"):
            c.image_goal(big)
        with pytest.raises(MessageTooLarge, match="the ScoreTrajectory request"):
            c.score_trajectory([(big, "x")])
        with pytest.raises(MessageTooLarge, match="the Similarity request"):
            c.similarity(big, goal_embedding=np.ones(512))


def refused(server: LocalServer) -> float:
    """The Similarity calls the server has answered INVALID_ARGUMENT."""
    return server.metric("reward_requests_total", rpc="Similarity", status="invalid_argument")


def test_the_servers_refusal_is_message_too_large_and_not_retried(
    small_server: LocalServer,
) -> None:
    batch = frames(4, 64, 64)
    before = refused(small_server)
    with RewardClient(small_server.address, retry=Retry(attempts=5)) as c:
        with pytest.raises(MessageTooLarge) as caught:
            c.similarity(batch, "x")
    error = caught.value
    assert_explains_the_fix(error)
    assert (error.side, error.direction, error.rpc) == ("server", "request", "Similarity")
    assert refused(small_server) - before == 1, "refused once, never retried"


@pytest.mark.server_details
def test_the_servers_refusal_says_its_limit_in_the_details(small_server: LocalServer) -> None:
    # The numbers come from the refusal's google.rpc details only (ErrorInfo.metadata "limit",
    # and "size" where the server knows it), never from its message text.
    batch = frames(4, 64, 64)
    size = similarity_request(batch, "x").ByteSize()
    with RewardClient(small_server.address) as c:
        with pytest.raises(MessageTooLarge) as caught:
            c.similarity(batch, "x")
    error = caught.value
    assert error.reason == "MESSAGE_TOO_LARGE" and error.domain == "reward-server"
    assert error.metadata.get("flag") == "--max-message-bytes"
    assert error.limit == SERVER_LIMIT, error.metadata
    assert error.size in (size, None), error.metadata
    assert f"--max-message-bytes of {SERVER_LIMIT}" in error.message


def test_a_compressed_request_over_the_servers_limit_is_message_too_large(
    small_server: LocalServer,
) -> None:
    # Zeros compress to almost nothing: the server's limit is on the decompressed message.
    batch = np.zeros((4, 64, 64, 3), dtype=np.uint8)
    with RewardClient(small_server.address, compression="gzip") as c:
        with pytest.raises(MessageTooLarge) as caught:
            c.similarity(batch, "x")
        assert c.similarity(batch[:1], "x").similarities.shape == (1,)
    assert_explains_the_fix(caught.value)
    assert caught.value.side == "server"


def test_a_response_over_the_clients_limit_is_message_too_large(server: LocalServer) -> None:
    # 100 texts are a request of a few hundred bytes and a response of about 15 KB.
    with RewardClient(server.address, max_message_bytes=2_000, retry=Retry(5)) as c:
        with pytest.raises(MessageTooLarge) as caught:
            c.embed(texts=["a pole"] * 100)
    error = caught.value
    assert (error.direction, error.side, error.limit) == ("response", "client", 2_000)
    assert "the Embed response" in error.message and "max_message_bytes" in error.message
    assert not isinstance(error, ResourceExhausted)


def test_async_client_raises_message_too_large_on_both_sides(small_server: LocalServer) -> None:
    batch = frames(4, 64, 64)

    async def calls() -> tuple[MessageTooLarge, MessageTooLarge]:
        async with AsyncRewardClient(small_server.address, max_message_bytes=10_000) as c:
            with pytest.raises(MessageTooLarge) as client_side:
                await c.similarity(batch, "x")
        async with AsyncRewardClient(small_server.address) as c:
            with pytest.raises(MessageTooLarge) as server_side:
                await c.similarity(batch, "x")
        return client_side.value, server_side.value

    client_side, server_side = asyncio.run(calls())
    assert (client_side.side, client_side.limit) == ("client", 10_000)
    assert server_side.side == "server"
