"""Refusals a program can act on: the google.rpc details of a failed call become the error's
`reason`, `metadata`, `retry_delay` and `field_violations`, read from the details only.

The statuses are real serialized google.rpc.Status messages built with the googleapis protos,
parsed as bytes and received over gRPC from a scripted server (tests/scripted.py); a status
without details (an older server) gives reason None and empty fields.
"""

from __future__ import annotations

import asyncio

import grpc
import pytest
from google.rpc import error_details_pb2

from reward_client import (
    NO_RETRY,
    AsyncRewardClient,
    ErrorDetails,
    InvalidArgument,
    MessageTooLarge,
    NotFound,
    ResourceExhausted,
    RewardClient,
    RewardError,
)
from scripted import (
    INVALID_ARGUMENT,
    NOT_FOUND,
    RESOURCE_EXHAUSTED,
    rich_status,
    scripted_server,
    with_rewritten_message,
    with_status,
    without_details,
)


def test_every_detail_of_the_contract_is_read_from_status_bytes() -> None:
    status = rich_status(
        RESOURCE_EXHAUSTED,
        'tenant "team-a" is over its quota of 100 images-per-second',
        reason="QUOTA_EXCEEDED",
        metadata={"tenant": "team-a", "quota": "images-per-second", "limit": "100"},
        retry_delay=1.25,
        quota_violations=[("tenant:team-a", "over its quota of 100 images-per-second")],
    )
    details = ErrorDetails.from_bytes(status.SerializeToString())
    assert details.reason == "QUOTA_EXCEEDED" and details.domain == "reward-server"
    assert details.metadata == {"tenant": "team-a", "quota": "images-per-second", "limit": "100"}
    assert details.retry_delay == pytest.approx(1.25)
    assert details.quota_violations == [
        ("tenant:team-a", "over its quota of 100 images-per-second")
    ]
    assert details.field_violations == []


def test_bad_request_field_violations_are_read_in_order() -> None:
    status = rich_status(
        INVALID_ARGUMENT,
        "images[3]: not a PNG or JPEG",
        reason="INVALID_IMAGE",
        metadata={"field": "images[3]"},
        field_violations=[("images[3]", "not a PNG or JPEG"), ("texts", "too many")],
    )
    details = ErrorDetails.from_bytes(status.SerializeToString())
    assert details.reason == "INVALID_IMAGE"
    assert details.field_violations == [("images[3]", "not a PNG or JPEG"), ("texts", "too many")]
    assert details.retry_delay is None and details.quota_violations == []


def test_a_reason_the_client_has_never_heard_of_is_passed_on_as_it_is() -> None:
    # Not an enum: a newer server's reason must not break an older client.
    status = rich_status(
        NOT_FOUND,
        "something new",
        reason="A_REASON_FROM_THE_FUTURE",
        extra=[error_details_pb2.DebugInfo(detail="x"), error_details_pb2.Help()],
    )
    details = ErrorDetails.from_bytes(status.SerializeToString())
    assert details.reason == "A_REASON_FROM_THE_FUTURE" and details.metadata == {}


def test_sub_second_and_zero_retry_delays_are_seconds() -> None:
    for delay in (0.0, 0.05, 2.5, 61.0):
        status = rich_status(RESOURCE_EXHAUSTED, "busy", reason="SERVER_BUSY", retry_delay=delay)
        assert ErrorDetails.from_bytes(status.SerializeToString()).retry_delay == pytest.approx(
            delay
        )


def test_no_details_and_unreadable_details_give_empty_fields() -> None:
    empty = ErrorDetails()
    assert ErrorDetails.from_bytes(b"") == empty
    assert ErrorDetails.from_bytes(b"\xff\xff\xff not a status") == empty
    bare = rich_status(RESOURCE_EXHAUSTED, "full")
    assert ErrorDetails.from_bytes(bare.SerializeToString()) == empty
    assert (empty.reason, empty.domain, empty.retry_delay) == (None, None, None)
    assert (empty.metadata, empty.field_violations, empty.quota_violations) == ({}, [], [])


def test_client_side_errors_have_no_details() -> None:
    with RewardClient("127.0.0.1:1", retry=NO_RETRY) as c:
        with pytest.raises(InvalidArgument) as caught:
            c.similarity([b""], "x")  # an empty encoded image, refused before sending
    error = caught.value
    assert error.reason is None and error.metadata == {} and error.field_violations == []
    assert error.retry_delay is None


BUSY = rich_status(
    RESOURCE_EXHAUSTED,
    "the server's request slots are full (4 in use, --max-concurrent-requests); retry later",
    reason="SERVER_BUSY",
    metadata={"flag": "--max-concurrent-requests", "limit": "4"},
    retry_delay=0.02,
)
TOO_MANY_TEXTS = rich_status(
    INVALID_ARGUMENT,
    "texts has 3 items, more than --max-texts-per-request (2)",
    reason="TOO_MANY_TEXTS",
    metadata={"field": "texts", "flag": "--max-texts-per-request", "limit": "2"},
    field_violations=[("texts", "has 3 items, more than --max-texts-per-request (2)")],
)


def test_a_refusal_over_the_wire_carries_its_details() -> None:
    with scripted_server(with_status(BUSY), with_status(TOO_MANY_TEXTS)) as (address, _):
        with RewardClient(address, retry=NO_RETRY) as c:
            with pytest.raises(ResourceExhausted) as busy:
                c.info()
            with pytest.raises(InvalidArgument) as texts:
                c.info()
    assert busy.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert busy.value.message == BUSY.message
    assert busy.value.reason == "SERVER_BUSY" and busy.value.domain == "reward-server"
    assert busy.value.metadata == {"flag": "--max-concurrent-requests", "limit": "4"}
    assert busy.value.retry_delay == pytest.approx(0.02)
    assert texts.value.reason == "TOO_MANY_TEXTS" and texts.value.metadata["limit"] == "2"
    assert texts.value.field_violations == [
        ("texts", "has 3 items, more than --max-texts-per-request (2)")
    ]
    assert "TOO_MANY_TEXTS" in str(texts.value)


def test_the_asyncio_client_reads_the_same_details() -> None:
    async def calls() -> tuple[RewardError, RewardError]:
        async with AsyncRewardClient(address, retry=NO_RETRY) as c:
            with pytest.raises(ResourceExhausted) as busy:
                await c.info()
            with pytest.raises(InvalidArgument) as texts:
                await c.info()
        return busy.value, texts.value

    with scripted_server(with_status(BUSY), with_status(TOO_MANY_TEXTS)) as (address, _):
        busy, texts = asyncio.run(calls())
    assert busy.reason == "SERVER_BUSY" and busy.retry_delay == pytest.approx(0.02)
    assert busy.metadata == {"flag": "--max-concurrent-requests", "limit": "4"}
    assert texts.field_violations == [
        ("texts", "has 3 items, more than --max-texts-per-request (2)")
    ]


def test_a_status_without_details_gives_reason_none_not_a_crash() -> None:
    refusals = [without_details(grpc.StatusCode.RESOURCE_EXHAUSTED, "vision queue is full")] * 2

    async def call() -> RewardError:
        async with AsyncRewardClient(address, retry=NO_RETRY) as c:
            with pytest.raises(ResourceExhausted) as caught:
                await c.info()
        return caught.value

    with scripted_server(*refusals) as (address, script):
        with RewardClient(address) as c:  # the default retry policy
            with pytest.raises(ResourceExhausted) as caught:
                c.info()
        async_error = asyncio.run(call())
        assert len(script.seen) == 2, "without a RetryInfo, RESOURCE_EXHAUSTED is not retried"
    for error in (caught.value, async_error):
        assert error.message == "vision queue is full"
        assert error.reason is None and error.domain is None and error.metadata == {}
        assert error.retry_delay is None and error.field_violations == []


def test_details_survive_a_rewritten_message() -> None:
    # grpcio-status refuses a Status whose message differs from grpc-message; the details still
    # describe this failure.
    unknown_head = rich_status(NOT_FOUND, "no head named 'x'", reason="UNKNOWN_HEAD")
    with scripted_server(with_rewritten_message(unknown_head, "rewritten by a proxy")) as (
        address,
        _,
    ):
        with RewardClient(address, retry=NO_RETRY) as c:
            with pytest.raises(NotFound) as caught:
                c.info()
    assert caught.value.message == "rewritten by a proxy"
    assert caught.value.reason == "UNKNOWN_HEAD"


def test_message_too_large_takes_its_size_and_limit_from_the_details() -> None:
    status = rich_status(
        INVALID_ARGUMENT,
        "decoded message length too large: found 49207 bytes, the limit is: 20000 bytes",
        reason="MESSAGE_TOO_LARGE",
        metadata={"flag": "--max-message-bytes", "limit": "20000", "size": "49207"},
    )
    with scripted_server(with_status(status)) as (address, script):
        with RewardClient(address) as c:
            with pytest.raises(MessageTooLarge) as caught:
                c.info()
        assert len(script.seen) == 1, "never retried"
    error = caught.value
    assert (error.size, error.limit, error.side) == (49207, 20000, "server")
    assert error.reason == "MESSAGE_TOO_LARGE" and error.metadata["flag"] == "--max-message-bytes"
    assert "--max-message-bytes of 20000" in error.message


def test_message_too_large_from_a_server_without_details_has_no_numbers() -> None:
    # The numbers come from the details only; the text still tells the kind of refusal.
    refusal = without_details(
        grpc.StatusCode.INVALID_ARGUMENT,
        "decoded message length too large: found 49207 bytes, the limit is: 20000 bytes",
    )
    with scripted_server(refusal) as (address, _):
        with RewardClient(address) as c:
            with pytest.raises(MessageTooLarge) as caught:
                c.info()
    assert (caught.value.size, caught.value.limit, caught.value.side) == (None, None, "server")
    assert caught.value.reason is None
