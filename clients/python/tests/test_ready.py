"""wait_ready() waits for the server's grpc.health.v1 check to answer SERVING, not merely for a
connection, and says what it saw when it gives up."""

from __future__ import annotations

import asyncio
import threading
import time
from concurrent import futures
from typing import Any

import grpc
import pytest

from helpers import start_server
from reward_client import NO_RETRY, RewardClient, TlsError, Unavailable, Unimplemented
from reward_client._core import HEALTH_CHECK, SERVING, ReadyWait, health_status
from reward_client.aio import AsyncRewardClient
from reward_client.testing import LocalServer, free_port


def serving(address: str) -> bool:
    """Whether the server at `address` answers SERVING to a health check of its own channel."""
    with grpc.insecure_channel(address) as channel:
        check: Any = channel.unary_unary(HEALTH_CHECK)
        return health_status(check(b"", timeout=5)) == SERVING


@pytest.mark.parametrize("flavour", ["sync", "async"])
def test_wait_ready_waits_for_a_server_still_starting(flavour: str) -> None:
    port = free_port()
    target = f"127.0.0.1:{port}"
    started: list[LocalServer] = []
    # The server process starts half a second after wait_ready does, then loads its model.
    timer = threading.Timer(0.5, lambda: started.append(start_server(listen=target)))
    begun = time.monotonic()
    timer.start()
    try:
        if flavour == "sync":
            with RewardClient(target, retry=NO_RETRY) as c:
                c.wait_ready(60)
                waited = time.monotonic() - begun
                # Ready means ready: a call without retries succeeds at once.
                assert c.info().embedding_dim == 32
        else:

            async def wait() -> float:
                async with AsyncRewardClient(target, retry=NO_RETRY) as c:
                    await c.wait_ready(60)
                    waited = time.monotonic() - begun
                    assert (await c.info()).embedding_dim == 32
                    return waited

            waited = asyncio.run(wait())
        assert waited >= 0.5, "returned before the server existed"
        assert serving(target)
    finally:
        timer.join()
        for s in started:
            s.stop()


def test_wait_ready_with_nothing_listening_times_out_saying_so() -> None:
    target = f"127.0.0.1:{free_port()}"
    begun = time.monotonic()
    with RewardClient(target) as c:
        with pytest.raises(Unavailable) as caught:
            c.wait_ready(1.0)
    elapsed = time.monotonic() - begun
    assert 0.9 < elapsed < 5
    error = caught.value
    assert not isinstance(error, TlsError) and error.code == grpc.StatusCode.UNAVAILABLE
    assert target in error.message and "SERVING" in error.message
    assert "within 1.0 s" in error.message

    async def wait() -> None:
        async with AsyncRewardClient(target) as c:
            await c.wait_ready(1.0)

    with pytest.raises(Unavailable, match=r"reported SERVING .* within 1\.0 s"):
        asyncio.run(wait())


def test_wait_ready_refuses_a_grpc_server_without_health_at_once() -> None:
    # Some other gRPC server on the port (it serves nothing, health included): connecting
    # succeeds, so waiting for the connection alone would report it ready.
    other = grpc.server(futures.ThreadPoolExecutor(max_workers=1))
    port = other.add_insecure_port("127.0.0.1:0")
    other.start()
    try:
        begun = time.monotonic()
        with RewardClient(f"127.0.0.1:{port}") as c:
            with pytest.raises(Unimplemented, match=r"grpc\.health\.v1"):
                c.wait_ready(30)
        assert time.monotonic() - begun < 10, "not the 30 s timeout"
    finally:
        other.stop(None)


def test_wait_ready_on_a_running_server_returns_at_once(server: LocalServer) -> None:
    with RewardClient(server.address) as c:
        begun = time.monotonic()
        c.wait_ready(10)
        assert time.monotonic() - begun < 2


def test_health_status_decodes_health_check_responses() -> None:
    assert health_status(b"") == 0  # UNKNOWN: the default is not on the wire
    assert health_status(b"\x08\x01") == SERVING
    assert health_status(b"\x08\x02") == 2  # NOT_SERVING
    # Unknown fields (a length-delimited 2, a fixed32 3) are skipped.
    assert health_status(b"\x12\x03abc\x1d\x00\x00\x00\x00\x08\x01") == SERVING
    for garbage in (b"\x08", b"\x12\x05ab", b"\x0f"):
        with pytest.raises(ValueError):
            health_status(garbage)


def test_a_server_that_is_not_serving_is_waited_for() -> None:
    with RewardClient("127.0.0.1:1") as c:
        wait = ReadyWait(c, timeout=1.0, now=0.0)
        assert wait.attempt_timeout(0.0) == pytest.approx(1.0)
        assert not wait.answered(b"\x08\x02")
        assert not wait.answered(b"")
        assert wait.answered(b"\x08\x01")
        wait.answered(b"\x08\x02")
        with pytest.raises(Unavailable, match="answers NOT_SERVING"):
            wait.attempt_timeout(1.5)


def test_starting_a_running_server_again_starts_no_second_process() -> None:
    """`with LocalServer(...).start() as s` runs one server, and stopping it leaves none."""
    with start_server() as server:
        first = server._process
        assert server.start() is server
        assert server._process is first, "a second process was started"
        assert first is not None and first.poll() is None
    assert first.poll() is not None, "stop() ended the one process"
