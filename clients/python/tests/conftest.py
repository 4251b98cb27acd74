"""Fixtures: the real reward-server on free loopback ports (see helpers.py for which binary).

Tests that read metrics or need special flags start their own server; the rest share one (and
the trajectory tests share one on snake-clip with its reward head, the learned-prompt tests one
on tiny-clip with learned prompts written by the test).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from helpers import PromptServer, start_head_server, start_prompt_server, start_server
from reward_client import RewardClient
from reward_client.testing import LocalServer


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "server_details: needs a server that sends google.rpc details (ErrorInfo, RetryInfo, "
        "BadRequest) on its refusals and counts tenants; fails against an older server",
    )


@pytest.fixture(scope="session")
def server() -> Iterator[LocalServer]:
    """One server shared by the tests that only make calls."""
    s = start_server()
    yield s
    s.stop()


@pytest.fixture(scope="session")
def head_server() -> Iterator[LocalServer]:
    """One snake-clip server with its reward head, shared by the trajectory tests."""
    s = start_head_server()
    yield s
    s.stop()


@pytest.fixture()
def head_client(head_server: LocalServer) -> Iterator[RewardClient]:
    """A client of the shared snake-clip server with a reward head."""
    with RewardClient(head_server.address, timeout=60) as c:
        yield c


@pytest.fixture(scope="session")
def prompt_server(
    server: LocalServer, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[PromptServer]:
    """One tiny-clip server serving the learned prompts of helpers.LEARNED_PROMPTS, written for
    the model's fingerprint as the shared server reports it."""
    with RewardClient(server.address, timeout=60) as c:
        fingerprint = c.info().model_fingerprint
    s = start_prompt_server(tmp_path_factory.mktemp("prompts"), fingerprint)
    yield s
    s.server.stop()


@pytest.fixture()
def prompt_client(prompt_server: PromptServer) -> Iterator[RewardClient]:
    """A client of the shared server with learned prompts."""
    with RewardClient(prompt_server.server.address, timeout=60) as c:
        yield c


@pytest.fixture()
def fresh_server() -> Iterator[LocalServer]:
    """A server of the test's own, for tests that read its metrics."""
    s = start_server()
    yield s
    s.stop()


@pytest.fixture()
def client(server: LocalServer) -> Iterator[RewardClient]:
    """A client of the shared server."""
    with RewardClient(server.address, timeout=60) as c:
        yield c
