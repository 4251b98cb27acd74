"""Fixtures of the deployment tests: the reward-server binary under test (see stack.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from stack import server_binary


@pytest.fixture(scope="session")
def binary() -> Path:
    """The reward-server binary; fails the test when it was not built."""
    path = server_binary()
    if not path.is_file():
        pytest.fail(f"{path} is missing: build it with `cargo build --bin reward-server`")
    return path
