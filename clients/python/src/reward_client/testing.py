"""Run a real reward-server for tests: a child process on free loopback ports, and its metrics.

The client's and the deployment's tests talk to the real binary, never to a mock, so they need
to start it, learn the ports it picked (it prints them), read its Prometheus metrics, and stop it
with SIGTERM like an orchestrator would. Useful in a project's own tests too.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import tempfile
import threading
import time
import urllib.request
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

_GRPC_LINE = re.compile(r"reward-server listening on (\S+)")
_METRICS_LINE = re.compile(r"metrics listening on (http://\S+)")
_SAMPLE = re.compile(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(?:\{(.*)\})?\s+(\S+)")
_LABEL = re.compile(r'([a-zA-Z_][a-zA-Z0-9_]*)="((?:[^"\\]|\\.)*)"')


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class Sample:
    """One Prometheus sample: metric name, labels and value."""

    name: str
    labels: dict[str, str]
    value: float


def parse_metrics(text: str) -> list[Sample]:
    """The samples of a Prometheus text exposition."""
    samples = []
    for line in text.splitlines():
        if not line or line.startswith("#"):
            continue
        m = _SAMPLE.match(line)
        if m:
            labels = dict(_LABEL.findall(m.group(2) or ""))
            samples.append(Sample(m.group(1), labels, float(m.group(3))))
    return samples


def metric_sum(samples: Sequence[Sample], name: str, **labels: str) -> float:
    """The sum of the samples called `name` whose labels include `labels` (0 when none)."""
    return sum(
        s.value
        for s in samples
        if s.name == name and all(s.labels.get(k) == v for k, v in labels.items())
    )


class LocalServer:
    """A reward-server child process on loopback; `address` is gRPC, `metrics_url` is /metrics."""

    def __init__(
        self,
        binary: str | os.PathLike[str],
        model: str | os.PathLike[str],
        args: Sequence[str] = (),
        listen: str = "127.0.0.1:0",
        cwd: str | os.PathLike[str] | None = None,
        startup_timeout: float = 60.0,
    ) -> None:
        self.command = [
            str(binary),
            "--model",
            str(model),
            "--listen",
            listen,
            "--metrics-listen",
            "127.0.0.1:0",
            *args,
        ]
        self.cwd = cwd
        self.startup_timeout = startup_timeout
        self.address = ""
        self.metrics_url = ""
        self._process: subprocess.Popen[str] | None = None
        # Open as long as the server object: stderr() reads it after the process is gone.
        self._stderr = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115

    def start(self) -> LocalServer:
        """Starts the process and waits until it prints both listening addresses.

        Starting a server that is already running does nothing (so `with server.start() as s`
        runs one process, not two).
        """
        if self._process is not None and self._process.poll() is None:
            return self
        env = dict(os.environ, RUST_LOG=os.environ.get("RUST_LOG", "warn"))
        self._process = subprocess.Popen(
            self.command,
            cwd=self.cwd,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
        )
        found: dict[str, str] = {}
        ready = threading.Event()

        def read_stdout() -> None:
            assert self._process is not None and self._process.stdout is not None
            for line in self._process.stdout:
                if m := _GRPC_LINE.search(line):
                    found["grpc"] = m.group(1)
                if m := _METRICS_LINE.search(line):
                    found["metrics"] = m.group(1)
                if "grpc" in found and ("metrics" in found or "--no-metrics" in self.command):
                    ready.set()
            ready.set()

        threading.Thread(target=read_stdout, daemon=True).start()
        ready.wait(self.startup_timeout)
        if "grpc" not in found:
            self.stop()
            raise RuntimeError(
                f"reward-server did not start ({' '.join(self.command)}):\n{self.stderr()[-4000:]}"
            )
        self.address = found["grpc"]
        self.metrics_url = found.get("metrics", "")
        return self

    @property
    def pid(self) -> int:
        """The server's process id."""
        assert self._process is not None
        return self._process.pid

    def stderr(self) -> str:
        """Everything the server wrote to stderr so far."""
        self._stderr.flush()
        self._stderr.seek(0)
        text = self._stderr.read()
        self._stderr.seek(0, os.SEEK_END)
        return text

    def metrics_text(self) -> str:
        """The current /metrics exposition."""
        with urllib.request.urlopen(self.metrics_url, timeout=10) as response:
            body: bytes = response.read()
        return body.decode()

    def metrics(self) -> list[Sample]:
        """The current /metrics samples."""
        return parse_metrics(self.metrics_text())

    def metric(self, name: str, **labels: str) -> float:
        """The sum of the current samples of `name` with `labels`."""
        return metric_sum(self.metrics(), name, **labels)

    def stop(self, timeout: float = 15.0) -> int | None:
        """Sends SIGTERM, waits for a graceful exit (kills after `timeout`); returns the exit
        code."""
        process, self._process = self._process, None
        if process is None:
            return None
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        return process.returncode

    def __enter__(self) -> LocalServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def wait_for(predicate: Callable[[], bool], timeout: float, interval: float = 0.1) -> bool:
    """Polls `predicate` until it is true or `timeout` seconds pass; returns its last value."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval)


def repo_root(start: str | os.PathLike[str]) -> Path:
    """The nearest ancestor of `start` that holds Cargo.toml and proto/ (the server's
    repository)."""
    path = Path(start).resolve()
    for candidate in (path, *path.parents):
        if (candidate / "Cargo.toml").is_file() and (candidate / "proto").is_dir():
            return candidate
    raise FileNotFoundError(f"no reward-server repository above {path}")
