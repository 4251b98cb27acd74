"""deploy/healthcheck.py, the image's HEALTHCHECK, against a real server and an empty port."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from reward_client.testing import free_port
from stack import REPO, start_server

SCRIPT = REPO / "deploy" / "healthcheck.py"


def check(target: str) -> subprocess.CompletedProcess[str]:
    """Runs the health check script as the container would."""
    return subprocess.run(
        [sys.executable, str(SCRIPT), target, "--timeout", "5"],
        capture_output=True,
        text=True,
        timeout=30,
    )


def test_serving_server_is_healthy(binary: Path) -> None:
    server = start_server()
    try:
        result = check(server.address)
        assert result.returncode == 0, result.stdout + result.stderr
        assert result.stdout.strip() == "SERVING"
    finally:
        server.stop()
    # The same port after the server stopped: unhealthy.
    result = check(server.address)
    assert result.returncode == 1
    assert result.stdout.strip() == "UNAVAILABLE"


def test_nothing_listening_is_unhealthy() -> None:
    result = check(f"127.0.0.1:{free_port()}")
    assert result.returncode == 1 and result.stdout.strip() == "UNAVAILABLE"
