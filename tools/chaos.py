#!/usr/bin/env python3
"""Failover and drain under load: three replicas, 64 callers, kill -9, SIGTERM, rolling restart.

Three reward-server replicas on loopback ports (each restarted on its own port), 64 callers
(threads in several processes, one RewardClient per process) calling `Similarity` on one frame
in a loop, and every answer compared with the answer of a calm call. Meanwhile:

1. `kill -9` of replica 1; restarted 2 s later;
2. SIGTERM of replica 2 (health NOT_SERVING at once, serving on for --drain-delay, then the
   drain), restarted once it has exited;
3. a rolling restart: SIGTERM, wait for the exit, restart, wait until it serves, for each.

`--via client`: the Python client balances over the three addresses itself (gRPC round robin
over a static list, retrying UNAVAILABLE). `--via haproxy`: the callers go through a real
HAProxy running deploy/haproxy/haproxy.cfg (HTTP/2 on both sides, gRPC health checks).

    python tools/chaos.py --via client
    python tools/chaos.py --via haproxy --json chaos-haproxy.json

It prints one JSON summary, with calls, failures and latency (p50, p99, max of the successful
calls, retries included) for the calm start and for each event, and exits 1 unless every call
succeeded with the right answer. Run from the repository root with the project's virtualenv
(`make python-venv`); `make chaos` runs both. deploy/tests/test_haproxy.py is a quick version.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from reward_client import RewardClient
from reward_client.testing import LocalServer, free_port, repo_root, wait_for

ROOT = repo_root(__file__)
HAPROXY_CFG = ROOT / "deploy" / "haproxy" / "haproxy.cfg"
TEXT = "a red snake"
TOLERANCE = 1e-4
"""How far an answer may be from the calm one (batching changes the float sums a little)."""


def frame() -> np.ndarray:
    """The one frame every caller sends (fixed pixels)."""
    return np.random.default_rng(7).integers(0, 256, (1, 64, 64, 3), dtype=np.uint8)


class Replica:
    """One reward-server on a fixed loopback port, restartable on the same port."""

    def __init__(self, binary: str, model: str, args: Sequence[str], name: str) -> None:
        self.name = name
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.binary, self.model, self.args = binary, model, list(args)
        self.server: LocalServer | None = None

    def start(self) -> None:
        """Starts it; returns once it listens (it only listens once its model has run)."""
        for attempt in range(20):
            self.server = LocalServer(
                self.binary, self.model, args=self.args, listen=self.address, cwd=ROOT
            )
            try:
                self.server.start()
                return
            except RuntimeError:
                if attempt == 19:
                    raise
                time.sleep(0.25)  # the old process may still hold the port for a moment

    def kill(self) -> None:
        """kill -9: no drain, connections reset."""
        assert self.server is not None
        os.kill(self.server.pid, signal.SIGKILL)
        self.server.stop()
        self.server = None

    def terminate(self) -> float:
        """SIGTERM, then waits for the exit; returns how long the exit took."""
        assert self.server is not None
        started = time.monotonic()
        self.server.stop(timeout=60)
        self.server = None
        return time.monotonic() - started

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None


class HAProxy:
    """Debian's haproxy in the foreground with deploy/haproxy/haproxy.cfg and a stats socket."""

    def __init__(self, replicas: Sequence[Replica], binary: str = "haproxy") -> None:
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.dir = Path(tempfile.mkdtemp(prefix="reward-haproxy-"))
        self.socket = self.dir / "stats.sock"
        extra = self.dir / "stats.cfg"
        # A second global section: the admin socket the harness reads server states from.
        extra.write_text(f"global\n    stats socket {self.socket} mode 600 level admin\n")
        env = dict(os.environ, REWARD_HAPROXY_LISTEN=self.address)
        for i, r in enumerate(replicas, 1):
            env[f"REWARD_REPLICA_{i}"] = r.address
        self.log = (self.dir / "haproxy.log").open("w+")
        self.process = subprocess.Popen(
            [binary, "-db", "-f", str(HAPROXY_CFG), "-f", str(extra)],
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )
        if not wait_for(lambda: self.socket.exists() or self.process.poll() is not None, 10):
            raise RuntimeError("haproxy did not start")
        if self.process.poll() is not None:
            raise RuntimeError(f"haproxy exited: {self.log_text()}")

    def log_text(self) -> str:
        self.log.flush()
        self.log.seek(0)
        return self.log.read()

    def command(self, line: str) -> str:
        with socket.socket(socket.AF_UNIX) as s:
            s.settimeout(5)
            s.connect(str(self.socket))
            s.sendall(line.encode() + b"\n")
            out = b""
            while chunk := s.recv(65536):
                out += chunk
        return out.decode()

    def states(self) -> dict[str, str]:
        """Each server's status ("UP", "DOWN", ...) by name (r1, r2, r3)."""
        lines = self.command("show stat").splitlines()
        header = lines[0].lstrip("# ").split(",")
        rows = [dict(zip(header, line.split(","), strict=False)) for line in lines[1:] if line]
        return {
            r["svname"]: r["status"]
            for r in rows
            if r.get("pxname") == "reward" and r["svname"] not in ("FRONTEND", "BACKEND")
        }

    def backend_counters(self) -> dict[str, int]:
        """The backend's request counters: sessions, 5xx answers, retries and redispatches."""
        lines = self.command("show stat").splitlines()
        header = lines[0].lstrip("# ").split(",")
        for line in lines[1:]:
            row = dict(zip(header, line.split(","), strict=False))
            if row.get("pxname") == "reward" and row.get("svname") == "BACKEND":
                names = {
                    "stot": "requests",
                    "hrsp_5xx": "http_5xx",
                    "wretr": "retries",
                    "wredis": "redispatches",
                    "eresp": "response_errors",
                }
                return {v: int(row.get(k) or 0) for k, v in names.items()}
        return {}

    def watch_down(self, server: str) -> _Watch:
        """A started thread that waits until `server` is DOWN (its `seconds`: how long)."""
        watch = _Watch(self, server)
        watch.start()
        return watch

    def wait_state(self, server: str, state: str, timeout: float = 30) -> float:
        """Waits until `server` is in `state`; returns how long that took."""
        started = time.monotonic()
        if not wait_for(lambda: self.states().get(server, "").startswith(state), timeout, 0.05):
            raise RuntimeError(f"haproxy: {server} not {state} after {timeout} s: {self.states()}")
        return time.monotonic() - started

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.log.close()
        shutil.rmtree(self.dir, ignore_errors=True)


class _Watch(threading.Thread):
    def __init__(self, proxy: HAProxy, server: str) -> None:
        super().__init__(daemon=True)
        self.proxy, self.server, self.seconds = proxy, server, -1.0

    def run(self) -> None:
        self.seconds = self.proxy.wait_state(self.server, "DOWN")


def _load(target: str, threads: int, expected: float, stop: Any, out: Any) -> None:
    """One load process: `threads` callers sharing one RewardClient until `stop` is set; puts
    [(wall-clock start, seconds, outcome)] on `out`."""
    pixels = frame()
    records: list[tuple[float, float, str]] = []
    lock = threading.Lock()
    with RewardClient(target, timeout=30) as client:

        def caller() -> None:
            mine = []
            while not stop.is_set():
                began, t0 = time.time(), time.perf_counter()
                try:
                    got = client.similarity(pixels, TEXT).similarities[0]
                    outcome = "ok" if abs(float(got) - expected) <= TOLERANCE else "wrong_answer"
                except Exception as e:  # every failure is counted, by its code
                    code = getattr(e, "code", None)
                    code = code() if callable(code) else code
                    outcome = getattr(code, "name", None) or type(e).__name__
                mine.append((began, time.perf_counter() - t0, outcome))
            with lock:
                records.extend(mine)

        pool = [threading.Thread(target=caller) for _ in range(threads)]
        for t in pool:
            t.start()
        for t in pool:
            t.join()
    out.put(records)


def _window(
    records: Sequence[tuple[float, float, str]], begin: float, end: float
) -> dict[str, Any]:
    inside = [r for r in records if begin <= r[0] < end]
    outcomes = Counter(r[2] for r in inside)
    latencies = sorted(r[1] for r in inside if r[2] == "ok")

    def pct(q: float) -> float | None:
        if not latencies:
            return None
        return round(1000 * latencies[min(len(latencies) - 1, int(q * len(latencies)))], 1)

    return {
        "seconds": round(end - begin, 1),
        "calls": len(inside),
        "failed": len(inside) - outcomes["ok"],
        "outcomes": dict(outcomes),
        "ok_ms": {"p50": pct(0.5), "p99": pct(0.99), "max": pct(1.0)},
    }


def chaos(
    via: str,
    binary: str,
    model: str,
    callers: int = 64,
    processes: int = 4,
    drain_delay: str = "2s",
    settle: float = 3.0,
    haproxy: str = "haproxy",
    events: Sequence[str] = ("kill", "sigterm", "rolling"),
) -> dict[str, Any]:
    """Runs the load and the events; returns the summary (see the module docstring)."""
    args = ["--threads", "1", "--drain-delay", drain_delay]
    replicas = [Replica(binary, model, args, f"r{i}") for i in range(1, 4)]
    proxy: HAProxy | None = None
    timeline: list[dict[str, Any]] = []
    records: list[tuple[float, float, str]] = []
    balancer: dict[str, int] = {}
    try:
        for r in replicas:
            r.start()
        if via == "haproxy":
            proxy = HAProxy(replicas, haproxy)
            for r in replicas:
                proxy.wait_state(r.name, "UP")
            target: str | list[str] = proxy.address
        else:
            target = [r.address for r in replicas]
        with RewardClient(target, timeout=30) as calm:
            calm.wait_ready(30)
            expected = float(calm.similarity(frame(), TEXT).similarities[0])

        def back_up(r: Replica) -> dict[str, float]:
            """Restarts `r`; returns how long until it serves (and, via HAProxy, until UP)."""
            t0 = time.monotonic()
            r.start()
            times = {"listening_s": round(time.monotonic() - t0, 2)}
            if proxy is not None:
                times["haproxy_up_s"] = round(
                    proxy.wait_state(r.name, "UP") + times["listening_s"], 2
                )
            return times

        ctx = mp.get_context("spawn")
        stop = ctx.Event()
        queue = ctx.Queue()
        processes = max(1, min(processes, callers))
        per = [
            callers // processes + (1 if i < callers % processes else 0) for i in range(processes)
        ]
        workers = [ctx.Process(target=_load, args=(target, n, expected, stop, queue)) for n in per]
        for w in workers:
            w.start()
        time.sleep(3)  # the workers connect
        calm_begin = time.time()
        time.sleep(5)
        timeline.append({"event": "calm", "begin": calm_begin, "end": time.time()})

        for event in events:
            begin = time.time()
            detail: dict[str, Any] = {}
            if event == "kill":
                replicas[0].kill()
                if proxy is not None:
                    detail["haproxy_down_s"] = round(proxy.wait_state("r1", "DOWN"), 2)
                time.sleep(2)
                detail.update(back_up(replicas[0]))
                name = "kill -9 r1, restart"
            elif event == "sigterm":
                r = replicas[1]
                # HAProxy should take r2 out on its NOT_SERVING, long before it exits.
                watcher = proxy.watch_down("r2") if proxy is not None else None
                detail["exit_s"] = round(r.terminate(), 2)
                if watcher is not None:
                    watcher.join(10)
                    detail["haproxy_down_s"] = round(watcher.seconds, 2)
                detail.update(back_up(r))
                name = f"SIGTERM r2 (--drain-delay {drain_delay}), restart"
            elif event == "rolling":
                steps = []
                for r in replicas:
                    step = {"replica": r.name, "exit_s": round(r.terminate(), 2)}
                    step.update(back_up(r))
                    steps.append(step)
                detail["steps"] = steps
                name = "rolling restart r1, r2, r3"
            else:
                raise ValueError(f"unknown event {event!r}")
            time.sleep(settle)
            timeline.append({"event": name, "begin": begin, "end": time.time(), **detail})

        stop.set()
        for _ in workers:
            records.extend(queue.get(timeout=120))
        for w in workers:
            w.join(30)
        if proxy is not None:
            balancer = proxy.backend_counters()
    finally:
        if proxy is not None:
            proxy.stop()
        for r in replicas:
            r.stop()

    windows = []
    for t in timeline:
        window = {"event": t["event"], **_window(records, t["begin"], t["end"])}
        window.update({k: v for k, v in t.items() if k not in ("event", "begin", "end")})
        windows.append(window)
    total = Counter(r[2] for r in records)
    return {
        "via": via,
        "callers": callers,
        "replicas": 3,
        "server_flags": args,
        "calls": len(records),
        "failed": len(records) - total["ok"],
        "outcomes": dict(total),
        "all": _window(records, min((r[0] for r in records), default=0), float("inf"))["ok_ms"],
        "windows": windows,
        **({"haproxy": balancer} if via == "haproxy" else {}),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--via", choices=("client", "haproxy"), default="client")
    p.add_argument("--server", default=str(ROOT / "target" / "release" / "reward-server"))
    p.add_argument("--model", default="models/snake-clip")
    p.add_argument("--callers", type=int, default=64)
    p.add_argument("--processes", type=int, default=4)
    p.add_argument("--drain-delay", default="2s")
    p.add_argument("--haproxy", default="haproxy", help="the haproxy binary")
    p.add_argument("--json", type=Path, help="also write the summary here")
    a = p.parse_args()
    if a.via == "haproxy" and shutil.which(a.haproxy) is None:
        print(f"{a.haproxy} is not installed (Debian: apt-get install haproxy)", file=sys.stderr)
        return 2
    summary = chaos(
        a.via, a.server, a.model, a.callers, a.processes, a.drain_delay, haproxy=a.haproxy
    )
    text = json.dumps(summary, indent=2)
    print(text)
    if a.json:
        a.json.write_text(text + "\n")
    return 1 if summary["failed"] or not summary["calls"] else 0


if __name__ == "__main__":
    sys.exit(main())
