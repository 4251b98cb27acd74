"""The real server's refusals carry google.rpc details a program can act on: a stable `reason`,
`metadata`, the fields at fault and, when the server is full now, when to retry.

Every test here is marked `server_details`: it needs a server built after the google.rpc
details contract (docs/sharing.md lists the reasons) and fails against an older one.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from helpers import frames, png, start_server
from reward_client import (
    NO_RETRY,
    InvalidArgument,
    NotFound,
    ResourceExhausted,
    Retry,
    RewardClient,
    RewardError,
    Unauthenticated,
)
from reward_client.testing import LocalServer

pytestmark = pytest.mark.server_details


@pytest.fixture(scope="module")
def two_texts_server() -> Iterator[LocalServer]:
    """A server that takes at most two texts per Embed request."""
    s = start_server("--max-texts-per-request", "2")
    yield s
    s.stop()


def test_too_many_texts_names_the_reason_and_the_field(two_texts_server: LocalServer) -> None:
    with RewardClient(two_texts_server.address) as c:
        with pytest.raises(InvalidArgument) as caught:
            c.embed(texts=["a", "b", "c"])
    error = caught.value
    assert error.reason == "TOO_MANY_TEXTS" and error.domain == "reward-server"
    assert [field for field, _ in error.field_violations] == ["texts"], error.field_violations
    assert all(description for _, description in error.field_violations)
    assert error.retry_delay is None


def test_a_bad_image_names_its_index(client: RewardClient) -> None:
    good = png(frames(1, 16, 16)[0])
    with pytest.raises(InvalidArgument) as caught:
        client.similarity([good, good, good, b"not an image"], "a pole")
    error = caught.value
    assert error.reason == "INVALID_IMAGE"
    assert [field for field, _ in error.field_violations] == ["images[3]"]


def test_unknown_heads_and_prompts_have_their_reasons(client: RewardClient) -> None:
    with pytest.raises(NotFound) as head:
        client.score_trajectory([(frames(2), "x")], head="nope")
    with pytest.raises(NotFound) as prompt:
        client.similarity(frames(1), prompt="nope")
    assert head.value.reason == "UNKNOWN_HEAD" and prompt.value.reason == "UNKNOWN_PROMPT"


def test_api_key_refusals_say_which(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    keys.write_text("secret-key-9\n")
    server = start_server("--api-key-file", str(keys))
    try:
        with RewardClient(server.address, retry=NO_RETRY) as anonymous:
            with pytest.raises(Unauthenticated) as missing:
                anonymous.info()
        with RewardClient(server.address, api_key="wrong", retry=NO_RETRY) as wrong:
            with pytest.raises(Unauthenticated) as invalid:
                wrong.info()
    finally:
        server.stop()
    assert missing.value.reason == "MISSING_API_KEY"
    assert invalid.value.reason == "INVALID_API_KEY"


def concurrent_calls(
    address: str, retry: Retry, callers: int = 8, calls: int = 3
) -> tuple[int, list[RewardError]]:
    """`callers` threads making `calls` Similarity calls each with `retry`: the successes and
    the errors raised."""
    ok, errors, lock = [0], [], threading.Lock()

    def caller() -> None:
        with RewardClient(address, timeout=60, retry=retry) as c:
            for _ in range(calls):
                try:
                    c.similarity(frames(4, 64, 64), "x")
                    with lock:
                        ok[0] += 1
                except RewardError as e:
                    with lock:
                        errors.append(e)

    threads = [threading.Thread(target=caller) for _ in range(callers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return ok[0], errors


def refused(server: LocalServer) -> float:
    """The Similarity calls the server refused as full (RESOURCE_EXHAUSTED)."""
    return server.metric("reward_requests_total", rpc="Similarity", status="resource_exhausted")


@pytest.mark.parametrize(
    ("flags", "reason", "flag", "check"),
    [
        (
            ("--max-concurrent-requests", "1", "--max-waiting-requests", "0"),
            "SERVER_BUSY",
            "--max-concurrent-requests",
            lambda e: e.metadata.get("limit") == "1",
        ),
        (
            ("--queue-size", "4", "--max-batch", "1", "--max-delay", "0ms"),
            "QUEUE_FULL",
            "--queue-size",
            # Either tower's queue may be the full one: the calls' goal text is embedded too.
            lambda e: (
                e.metadata.get("tower") in ("vision", "text") and e.metadata.get("limit") == "4"
            ),
        ),
    ],
    ids=["server-busy", "queue-full"],
)
def test_a_full_server_says_when_to_retry_and_the_client_waits_it_out(
    flags: tuple[str, ...], reason: str, flag: str, check: Callable[[RewardError], bool]
) -> None:
    server = start_server(*flags)
    try:
        # Without retries: the refusals themselves.
        ok, errors = concurrent_calls(server.address, NO_RETRY)
        full = [e for e in errors if isinstance(e, ResourceExhausted)]
        assert full and ok, (ok, [str(e) for e in errors])
        assert {e.reason for e in full} == {reason}, [str(e) for e in full]
        for e in full:
            assert e.domain == "reward-server" and e.metadata.get("flag") == flag, e.metadata
            assert check(e), e.metadata
            assert e.retry_delay is not None and 0 < e.retry_delay < 60, e.retry_delay
        # With the default policy's RetryInfo handling (and room for many attempts), every
        # call ends well: the client waited out each refusal's delay and tried again.
        before = refused(server)
        ok, errors = concurrent_calls(server.address, Retry(attempts=100, max_backoff=0.5))
        assert (ok, [str(e) for e in errors]) == (8 * 3, [])
        assert refused(server) > before, "the server refused some attempts, which were retried"
    finally:
        server.stop()
