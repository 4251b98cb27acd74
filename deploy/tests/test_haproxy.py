"""deploy/haproxy/haproxy.cfg with the real HAProxy in front of three real replicas.

A quick version of `make chaos --via haproxy` (tools/chaos.py, whose HAProxy and Replica
helpers it uses): the shipped configuration loads, HTTP/2 calls are balanced one by one over the
replicas, a replica that gets SIGTERM is taken out by its gRPC health before it drains (no call
fails, even without client retries), and one killed with SIGKILL costs no call. Skipped, with a
message, where Debian's haproxy package is not installed (apt-get install haproxy).
"""

from __future__ import annotations

import importlib
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any, Self

import numpy as np
import pytest
from stack import MODEL, REPO

from reward_client import NO_RETRY, RewardClient, RewardError
from reward_client.testing import wait_for

sys.path.insert(0, str(REPO / "tools"))
chaos = importlib.import_module("chaos")

pytestmark = pytest.mark.skipif(
    shutil.which("haproxy") is None,
    reason="Debian's haproxy package is not installed: the HAProxy tests are SKIPPED "
    "(apt-get install haproxy)",
)

FRAME = np.zeros((1, 32, 32, 3), dtype=np.uint8)


def test_the_shipped_configuration_is_valid() -> None:
    env = dict(
        os.environ,
        REWARD_HAPROXY_LISTEN="127.0.0.1:50051",
        REWARD_REPLICA_1="10.0.0.1:50051",
        REWARD_REPLICA_2="10.0.0.2:50051",
        REWARD_REPLICA_3="10.0.0.3:50051",
    )
    done = subprocess.run(
        ["haproxy", "-c", "-f", str(chaos.HAPROXY_CFG)],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "WARNING" not in done.stdout + done.stderr, done.stdout + done.stderr


@pytest.fixture()
def stack(binary: Any) -> Iterator[tuple[list[Any], Any]]:
    """Three tiny-clip replicas (--drain-delay 2s) behind HAProxy, all UP."""
    args = ["--threads", "1", "--drain-delay", "2s"]
    replicas = [
        chaos.Replica(str(binary), str(MODEL), args, f"r{i}") for i in range(1, 4)
    ]
    proxy = None
    try:
        for r in replicas:
            r.start()
        proxy = chaos.HAProxy(replicas)
        for r in replicas:
            proxy.wait_state(r.name, "UP", timeout=15)
        yield replicas, proxy
    finally:
        if proxy is not None:
            proxy.stop()
        for r in replicas:
            if r.server is not None:
                r.kill()  # no need to wait out each one's drain delay


def _served(replicas: list[Any]) -> list[float]:
    return [
        r.server.metric("reward_requests_total", rpc="Similarity") for r in replicas
    ]


def test_calls_are_balanced_one_by_one_over_the_replicas(
    stack: tuple[list[Any], Any],
) -> None:
    replicas, proxy = stack
    # One client, so one HTTP/2 connection to HAProxy: spreading its calls takes an L7 balancer.
    with RewardClient(proxy.address, timeout=30, retry=NO_RETRY) as client:
        for _ in range(30):
            client.similarity(FRAME, "a red snake")
    served = _served(replicas)
    assert sum(served) == 30
    assert min(served) >= 8, served


class _Load:
    """Four callers through HAProxy until the block ends: the calls made and the failures seen."""

    def __init__(self, proxy: Any, retry: Any) -> None:
        self.failures: list[str] = []
        self.calls = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._threads = [
            threading.Thread(target=self._call, args=(proxy.address, retry))
            for _ in range(4)
        ]

    def _call(self, address: str, retry: Any) -> None:
        kwargs = {} if retry is None else {"retry": retry}
        with RewardClient(address, timeout=30, **kwargs) as client:
            while not self._stop.is_set():
                try:
                    client.similarity(FRAME, "a red snake")
                except RewardError as e:
                    self.failures.append(str(e))
                with self._lock:
                    self.calls += 1

    def more_calls(self, n: int, timeout: float = 20) -> None:
        """Waits until `n` more calls have ended than now."""
        with self._lock:
            goal = self.calls + n
        assert wait_for(lambda: self.calls >= goal, timeout, 0.05), (
            f"{self.calls} of {goal} calls in {timeout} s"
        )

    def __enter__(self) -> Self:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for t in self._threads:
            t.join()


def _wait_served(replica: Any, timeout: float = 20) -> None:
    """Waits until `replica` has answered a Similarity call since it (re)started."""

    def served() -> bool:
        return bool(
            replica.server.metric("reward_requests_total", rpc="Similarity") > 0
        )

    assert wait_for(served, timeout, 0.05), f"{replica.name} got no call in {timeout} s"


def test_sigterm_takes_a_replica_out_before_it_drains_and_no_call_fails(
    stack: tuple[list[Any], Any],
) -> None:
    replicas, proxy = stack
    with _Load(proxy, NO_RETRY) as load:
        load.more_calls(20)
        watcher = proxy.watch_down("r2")
        started = time.monotonic()
        replicas[1].terminate()
        exited = time.monotonic() - started
        watcher.join(5)
        # Health said NOT_SERVING at once; HAProxy saw it well within the 2 s drain delay.
        assert 0 <= watcher.seconds < 1.5, watcher.seconds
        assert exited >= 2.0, exited
        replicas[1].start()
        proxy.wait_state("r2", "UP", timeout=15)
        _wait_served(replicas[1])
    # Without client retries: HAProxy alone kept every call away from the draining replica.
    assert load.failures == []
    assert load.calls > 50


def test_a_killed_replica_costs_no_call(stack: tuple[list[Any], Any]) -> None:
    replicas, proxy = stack
    with _Load(proxy, None) as load:
        load.more_calls(20)
        replicas[0].kill()
        proxy.wait_state("r1", "DOWN", timeout=5)
        # Calls go on over the two replicas left.
        load.more_calls(20)
        replicas[0].start()
        proxy.wait_state("r1", "UP", timeout=15)
        _wait_served(replicas[0])
    assert load.failures == []
    assert load.calls > 50
