"""The asyncio client gives the blocking client's results, errors and retries."""

from __future__ import annotations

import asyncio
import inspect
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

import grpc
import numpy as np
import pytest

from helpers import frames
from reward_client import (
    Embeddings,
    InvalidArgument,
    NotFound,
    Retry,
    RewardClient,
    ServerInfo,
    Similarities,
    Unavailable,
)
from reward_client.aio import AsyncRewardClient
from reward_client.testing import LocalServer, free_port

T = TypeVar("T")


def run(coroutine: Coroutine[Any, Any, T]) -> T:
    """Runs a coroutine on a fresh event loop."""
    return asyncio.run(coroutine)


def test_async_calls_match_the_blocking_client(server: LocalServer, client: RewardClient) -> None:
    batch = frames(3, seed=11)

    async def calls() -> tuple[ServerInfo, Embeddings, Similarities]:
        async with AsyncRewardClient(server.address) as c:
            return (
                await c.info(),
                await c.embed(batch, ["a pole"]),
                await c.similarity(batch, "a pole", templates="photo"),
            )

    info, embedded, similar = run(calls())
    assert info.model_fingerprint == client.info().model_fingerprint
    np.testing.assert_allclose(embedded.images, client.embed(batch).images, atol=1e-5)
    expected = client.similarity(batch, "a pole", templates="photo")
    np.testing.assert_allclose(similar.similarities, expected.similarities, atol=1e-5)
    np.testing.assert_allclose(similar.rewards, expected.rewards, atol=1e-4)


def test_concurrent_async_calls_each_get_their_own_rows(
    server: LocalServer, client: RewardClient
) -> None:
    batch = frames(12, seed=12)

    async def calls() -> list[Similarities]:
        async with AsyncRewardClient(server.address) as c:
            return await asyncio.gather(*(c.similarity(batch[i], "a cart") for i in range(12)))

    results = run(calls())
    got = np.concatenate([r.similarities for r in results])
    np.testing.assert_allclose(got, client.similarity(batch, "a cart").similarities, atol=1e-5)


def test_async_per_frame_texts_match_the_blocking_client(
    server: LocalServer, client: RewardClient
) -> None:
    batch = frames(4, seed=13)
    texts = ["a pole", "a cart", "a cart", "a pole"]

    async def calls() -> Similarities:
        async with AsyncRewardClient(server.address) as c:
            with pytest.raises(InvalidArgument, match="texts has 3 items but frames has 4"):
                await c.similarity(batch, texts=texts[:3])
            with pytest.raises(InvalidArgument, match="text and texts are both given"):
                await c.similarity(batch, "a pole", texts=texts)
            return await c.similarity(batch, texts=texts, templates="photo")

    got = run(calls())
    expected = client.similarity(batch, texts=texts, templates="photo")
    np.testing.assert_allclose(got.similarities, expected.similarities, atol=1e-5)
    np.testing.assert_allclose(got.rewards, expected.rewards, atol=1e-4)
    pole = client.similarity(batch[[0, 3]], "a pole", templates="photo").similarities
    np.testing.assert_allclose(got.similarities[[0, 3]], pole, atol=1e-5)


def test_async_errors_are_typed(server: LocalServer) -> None:
    async def calls() -> InvalidArgument:
        async with AsyncRewardClient(server.address) as c:
            with pytest.raises(InvalidArgument) as bad:
                await c.similarity(frames(1), "")
            with pytest.raises(NotFound, match="--head NAME=PATH"):
                await c.score_trajectory([(frames(2), "x")])  # tiny-clip is served without heads
            return bad.value

    error = run(calls())
    assert error.code == grpc.StatusCode.INVALID_ARGUMENT and "text is empty" in error.message


def test_async_unavailable_after_retries() -> None:
    async def call() -> None:
        retry = Retry(attempts=3, initial_backoff=0.1, jitter=0.0)
        async with AsyncRewardClient(f"127.0.0.1:{free_port()}", timeout=5, retry=retry) as c:
            await c.info()

    with pytest.raises(Unavailable) as caught:
        run(call())
    assert caught.value.code == grpc.StatusCode.UNAVAILABLE


def test_the_asyncio_client_has_the_blocking_clients_methods_and_arguments() -> None:
    public = {n for n in dir(RewardClient) if not n.startswith("_")}
    assert public == {n for n in dir(AsyncRewardClient) if not n.startswith("_")}
    assert inspect.signature(AsyncRewardClient) == inspect.signature(RewardClient)
    for name in sorted(public):
        blocking, twin = getattr(RewardClient, name), getattr(AsyncRewardClient, name)
        if not callable(blocking):
            continue
        assert twin.__doc__, f"AsyncRewardClient.{name} has a docstring"
        params: Callable[[Any], list[inspect.Parameter]] = lambda f: list(  # noqa: E731
            inspect.signature(f).parameters.values()
        )
        assert params(twin) == params(blocking), name
        # Calls that wait are coroutines; the rest (supports) are plain methods in both.
        assert inspect.iscoroutinefunction(twin) == (name != "supports"), name
