"""Retries: UNAVAILABLE is retried with backoff until a server answers; nothing else is retried."""

from __future__ import annotations

import threading
import time

import grpc
import pytest
from helpers import frames, start_server
from reward_client import InvalidArgument, ResourceExhausted, Retry, RewardClient, Unavailable
from reward_client.testing import LocalServer, free_port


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
            with RewardClient(server.address, timeout=60, retry=Retry(attempts=5)) as c:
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
        assert server.metric(
            "reward_requests_total", rpc="Similarity", status="invalid_argument"
        ) == 1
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
