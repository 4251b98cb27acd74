"""Retries: UNAVAILABLE is retried with backoff until a server answers, and a refusal that says
when to retry (a google.rpc.RetryInfo) after at least its delay; nothing else is retried."""

from __future__ import annotations

import asyncio
import threading
import time

import grpc
import pytest

from helpers import frames, start_server
from reward_client import (
    NO_RETRY,
    AsyncRewardClient,
    InvalidArgument,
    ResourceExhausted,
    Retry,
    RewardClient,
    Unavailable,
)
from reward_client.testing import LocalServer, free_port
from scripted import (
    RESOURCE_EXHAUSTED,
    UNAVAILABLE,
    Refusal,
    rich_status,
    scripted_server,
    with_status,
)


def test_no_server_raises_unavailable_after_every_attempt() -> None:
    retry = Retry(attempts=4, initial_backoff=0.2, max_backoff=0.4, jitter=0.0)
    with RewardClient(f"127.0.0.1:{free_port()}", timeout=5, retry=retry) as c:
        started = time.monotonic()
        with pytest.raises(Unavailable) as caught:
            c.info()
        elapsed = time.monotonic() - started
    assert caught.value.code == grpc.StatusCode.UNAVAILABLE
    assert isinstance(caught.value, ConnectionError)
    # Three sleeps between four attempts: 0.2 + 0.4 + 0.4.
    assert 1.0 <= elapsed < 5.0


def test_backoff_schedule_doubles_and_is_capped() -> None:
    retry = Retry(attempts=6, initial_backoff=0.1, max_backoff=0.5, multiplier=2.0, jitter=0.0)
    assert list(retry.delays()) == pytest.approx([0.1, 0.2, 0.4, 0.5, 0.5])
    assert list(Retry(attempts=1).delays()) == []


def test_a_call_made_before_the_server_is_up_succeeds_once_it_is() -> None:
    port = free_port()
    retry = Retry(attempts=30, initial_backoff=0.1, max_backoff=0.5)
    started: list[LocalServer] = []
    # The server comes up a second after the call starts; the call must wait it out by retrying.
    timer = threading.Timer(1.0, lambda: started.append(start_server(listen=f"127.0.0.1:{port}")))
    timer.start()
    try:
        with RewardClient(f"127.0.0.1:{port}", timeout=10, retry=retry) as c:
            result = c.similarity(frames(1), "a pole")
        assert result.similarities.shape == (1,)
    finally:
        timer.join()
        for s in started:
            s.stop()


def test_invalid_argument_is_not_retried(fresh_server: LocalServer) -> None:
    with RewardClient(fresh_server.address, retry=Retry(attempts=5)) as c:
        with pytest.raises(InvalidArgument):
            c.similarity(frames(1), "")
    calls = fresh_server.metric(
        "reward_requests_total", rpc="Similarity", status="invalid_argument"
    )
    assert calls == 1


def test_a_full_queue_raises_resource_exhausted_without_retrying() -> None:
    server = start_server("--queue-size", "4", "--max-batch", "1", "--max-delay", "0ms")
    try:
        outcomes: list[str] = []
        lock = threading.Lock()

        def caller() -> None:
            # retry_info=False: a server that says when to retry (RetryInfo) would be retried.
            retry = Retry(attempts=5, retry_info=False)
            with RewardClient(server.address, timeout=60, retry=retry) as c:
                for _ in range(3):
                    try:
                        # Four images fill the queue of four: concurrent callers find it full.
                        c.similarity(frames(4, 64, 64), "x")
                        outcome = "ok"
                    except ResourceExhausted as e:
                        assert e.code == grpc.StatusCode.RESOURCE_EXHAUSTED
                        assert "queue is full" in e.message
                        outcome = "rejected"
                    with lock:
                        outcomes.append(outcome)

        threads = [threading.Thread(target=caller) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        rejected = outcomes.count("rejected")
        assert rejected >= 1 and "ok" in outcomes, outcomes
        # One request on the server per call that raised: none was retried.
        counted = server.metric(
            "reward_requests_total", rpc="Similarity", status="resource_exhausted"
        )
        assert counted == rejected
    finally:
        server.stop()


def test_more_images_than_the_queue_holds_are_invalid_and_not_retried() -> None:
    server = start_server("--queue-size", "4")
    try:
        with RewardClient(server.address, retry=Retry(attempts=5)) as c:
            with pytest.raises(InvalidArgument, match="--queue-size"):
                c.similarity(frames(8, 16, 16), "x")
        assert (
            server.metric("reward_requests_total", rpc="Similarity", status="invalid_argument") == 1
        )
    finally:
        server.stop()


def test_stopping_server_is_retried_onto_a_running_one() -> None:
    first, second = start_server(), start_server()
    try:
        targets = [first.address, second.address]
        with RewardClient(targets, timeout=10, retry=Retry(attempts=20, max_backoff=0.3)) as c:
            for _ in range(4):
                c.info()
            assert first.stop() == 0
            # Every call still succeeds: the balancer drops the stopped replica.
            for _ in range(10):
                assert c.info().embedding_dim == 32
    finally:
        first.stop()
        second.stop()


# RetryInfo: a refusal that says when to come back is retried after at least that long.


def retry_info_refusal(delay: float, reason: str = "SERVER_BUSY") -> Refusal:
    """A RESOURCE_EXHAUSTED refusal with a RetryInfo of `delay` seconds."""
    return with_status(
        rich_status(
            RESOURCE_EXHAUSTED,
            "the server's request slots are full; retry later",
            reason=reason,
            metadata={"flag": "--max-concurrent-requests", "limit": "1"},
            retry_delay=delay,
        )
    )


def test_a_refusal_with_retry_info_is_retried_after_at_least_its_delay() -> None:
    delay = 0.3
    # The backoff alone would wait 0.1 then 0.2 s: the server's delay must win.
    retry = Retry(attempts=5, initial_backoff=0.1, jitter=0.2)
    with scripted_server(retry_info_refusal(delay), retry_info_refusal(delay)) as (address, script):
        with RewardClient(address, timeout=10, retry=retry) as c:
            assert c.info().embedding_dim == 32
    assert [s.rpc for s in script.seen] == ["Info"] * 3
    gaps = script.gaps()
    assert all(gap >= delay for gap in gaps), gaps
    # At most the jitter (20 %) above the delay, plus the round trips.
    assert all(gap < delay * 1.2 + 0.5 for gap in gaps), gaps


def test_the_asyncio_client_honours_retry_info_too() -> None:
    delay = 0.25

    async def call() -> int:
        async with AsyncRewardClient(address, timeout=10) as c:
            return (await c.info()).embedding_dim

    with scripted_server(retry_info_refusal(delay)) as (address, script):
        assert asyncio.run(call()) == 32
    assert len(script.seen) == 2 and script.gaps()[0] >= delay, script.gaps()


def test_a_retry_delay_past_the_deadline_raises_at_once() -> None:
    # The server says "in 5 s" but the call's timeout is 1 s: waiting could only fail later.
    with scripted_server(retry_info_refusal(5.0, "QUOTA_EXCEEDED")) as (address, script):
        with RewardClient(address, timeout=1.0) as c:
            started = time.monotonic()
            with pytest.raises(ResourceExhausted) as caught:
                c.info()
            elapsed = time.monotonic() - started
    assert len(script.seen) == 1 and elapsed < 0.9, elapsed
    assert caught.value.reason == "QUOTA_EXCEEDED"
    assert caught.value.retry_delay == pytest.approx(5.0)


def test_retry_info_false_raises_at_once() -> None:
    with scripted_server(retry_info_refusal(0.05)) as (address, script):
        with RewardClient(address, retry=Retry(attempts=5, retry_info=False)) as c:
            with pytest.raises(ResourceExhausted) as caught:
                c.info()
        with RewardClient(address, retry=NO_RETRY) as c:
            assert c.info().embedding_dim == 32  # the script's only refusal was spent
    assert len(script.seen) == 2 and caught.value.retry_delay == pytest.approx(0.05)


def test_retries_after_retry_info_stop_after_the_attempts() -> None:
    refusals = [retry_info_refusal(0.01)] * 5
    with scripted_server(*refusals) as (address, script):
        with RewardClient(address, retry=Retry(attempts=3, initial_backoff=0.01)) as c:
            with pytest.raises(ResourceExhausted) as caught:
                c.info()
    assert len(script.seen) == 3 and caught.value.reason == "SERVER_BUSY"


def test_unavailable_with_retry_info_waits_its_delay() -> None:
    shutting_down = with_status(
        rich_status(
            UNAVAILABLE, "the server is shutting down", reason="SHUTTING_DOWN", retry_delay=0.3
        )
    )
    with scripted_server(shutting_down) as (address, script):
        with RewardClient(address, retry=Retry(attempts=3, initial_backoff=0.01)) as c:
            assert c.info().embedding_dim == 32
    assert len(script.seen) == 2 and script.gaps()[0] >= 0.3, script.gaps()


def test_retry_sleeps_are_at_least_the_delay_and_spread_above_it() -> None:
    retry = Retry(jitter=0.2)
    sleeps = [retry.after(0.1, 1.0) for _ in range(200)]
    assert all(1.0 <= s <= 1.2 for s in sleeps)
    assert max(sleeps) - min(sleeps) > 0.05, "callers refused together come back spread out"
    assert retry.after(3.0, 1.0) == 3.0, "a longer backoff wins"
    assert retry.after(0.4, None) == 0.4, "without RetryInfo: the backoff"
