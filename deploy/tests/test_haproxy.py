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
from typing import Any

import numpy as np
import pytest
from stack import MODEL, REPO

from reward_client import NO_RETRY, RewardClient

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
    replicas = [chaos.Replica(str(binary), str(MODEL), args, f"r{i}") for i in range(1, 4)]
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
    return [r.server.metric("reward_requests_total", rpc="Similarity") for r in replicas]


def test_calls_are_balanced_one_by_one_over_the_replicas(stack: tuple[list[Any], Any]) -> None:
    replicas, proxy = stack
    # One client, so one HTTP/2 connection to HAProxy: spreading its calls takes an L7 balancer.
    with RewardClient(proxy.address, timeout=30, retry=NO_RETRY) as client:
        for _ in range(30):
            client.similarity(FRAME, "a red snake")
    served = _served(replicas)
    assert sum(served) == 30
    assert min(served) >= 8, served


def test_sigterm_takes_a_replica_out_before_it_drains_and_no_call_fails(
    stack: tuple[list[Any], Any],
) -> None:
    replicas, proxy = stack
    failures: list[str] = []
    calls = 0
    stop = threading.Event()

    def load() -> None:
        nonlocal calls
        with RewardClient(proxy.address, timeout=30, retry=NO_RETRY) as client:
            while not stop.is_set():
                try:
                    client.similarity(FRAME, "a red snake")
                except Exception as e:
                    failures.append(str(e))
                calls += 1

    threads = [threading.Thread(target=load) for _ in range(4)]
    for t in threads:
        t.start()
    try:
        time.sleep(1)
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
        time.sleep(1)
    finally:
        stop.set()
        for t in threads:
            t.join()
    # Without client retries: HAProxy alone kept every call away from the draining replica.
    assert failures == []
    assert calls > 50
    assert replicas[1].server.metric("reward_requests_total", rpc="Similarity") > 0


def test_a_killed_replica_costs_no_call(stack: tuple[list[Any], Any]) -> None:
    replicas, proxy = stack
    failures: list[str] = []
    calls = 0
    stop = threading.Event()

    def load() -> None:
        nonlocal calls
        with RewardClient(proxy.address, timeout=30) as client:
            while not stop.is_set():
                try:
                    client.similarity(FRAME, "a red snake")
                except Exception as e:
                    failures.append(str(e))
                calls += 1

    threads = [threading.Thread(target=load) for _ in range(4)]
    for t in threads:
        t.start()
    try:
        time.sleep(1)
        replicas[0].kill()
        proxy.wait_state("r1", "DOWN", timeout=5)
        time.sleep(1)
        replicas[0].start()
        proxy.wait_state("r1", "UP", timeout=15)
        time.sleep(1)
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert failures == []
    assert calls > 50
